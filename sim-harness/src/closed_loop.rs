//! The closed loop: real SUMO, every decision through `rsu-runtime` exactly as an RSU makes it.
//!
//! Each 100 ms step: SUMO's state (one junction context subscription) → one `VehicleReport` per vehicle,
//! encoded as a COBS/postcard frame tagged with the vehicle's own key, decoded and authenticated by the RSU's
//! own decoder and checks (keys derived from the run seed at the start of the run, never stored) → graph → policy (native or tract)
//! → liveness fallback → shield → accelerations applied with speed mode 32 and `setSpeed(v + a·dt)`. Vehicles advised to plan
//! locally, or beyond the RSU's capacity, get SUMO's own safe driving back (speed mode 31, speed released).
//! The step's reward terms and every trip's travel time and CO₂ are recorded through [`crate::metrics`].
//!
//! The loop is an [`Env`] stepped in two phases, *advance* (SUMO steps, reports reach the RSU, the step's reward
//! is computed) and *decide* (the RSU builds its graph, infers, shields and the advisories become TraCI
//! commands). [`run`] alternates them with a built-in policy; a learner drives the same `Env` through
//! [`Env::reset`] and [`Env::step`] with its accelerations in an [`ExternalActions`] policy, so training sees
//! exactly the graph, shield, reward and metrics code of deployment (`sim-harness serve`, `PROTOCOL.md`).

use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap, HashSet, VecDeque};
use std::path::{Path, PathBuf};
use std::rc::Rc;

use rsu_runtime::auth::{Key, KeySet};
use rsu_runtime::graph::{E_MAX, Graph, N_MAX};
use rsu_runtime::map::IntersectionMap;
use rsu_runtime::message::{
    AdvisoryKind, Frame, MAX_COBS_FRAME_LEN, Message, Powertrain, Sender, VehicleReport, decode_cobs_frame,
    encode_cobs_frame, heading_from_navigational_deg,
};
use rsu_runtime::model::Policy;
use rsu_runtime::rsu::{Rsu, RsuConfig};
use serde::{Deserialize, Serialize};

use crate::metrics::{Reward, ServedDemand, Trip, VehicleStep, fairness_gap};
use crate::scenario::{self, PlannedVehicle, ScenarioFiles, ScenarioSpec};
use crate::sumo_map::{self, SumoMap};
use sumo_traci::ids::vehicle;
use sumo_traci::{LaunchConfig, SPEED_MODE_ALL_CHECKS_OFF, SPEED_MODE_DEFAULT, StepBatch, StepResult, Sumo};

/// The vehicle variables the loop reads, subscribed for every vehicle near the junction in every step.
///
/// Only these: SUMO serves each subscribed variable per vehicle per step (strings are copied, emission models
/// evaluated again), and on this loop its serving cost more CPU than its simulation. What never changes during
/// a trip (route, type, length) comes from the scenario's plan; the road is part of the lane's id.
pub const REPORTED_VARS: &[u8] = &[
    vehicle::SPEED,
    vehicle::ACCELERATION,
    vehicle::POSITION,
    vehicle::ANGLE,
    vehicle::LANE_POSITION,
    vehicle::LANE_ID,
    vehicle::CO2_EMISSION,
];

/// Vehicles the RSU tracks beyond the `N_MAX` it controls.
const TRACKED: usize = 128;
/// Step length, s.
pub const DT_S: f64 = 0.1;

/// What to run.
#[derive(Clone, Debug)]
pub struct LoopConfig {
    /// Scenario (demand, junction, duration).
    pub spec: ScenarioSpec,
    /// Experiment seed (demand and SUMO's seed derive from it).
    pub seed: u64,
    /// Trade-off weight.
    pub omega: f32,
    /// Run the safety shield.
    pub shield: bool,
    /// Folder for the generated scenario files and SUMO's outputs.
    pub work_dir: PathBuf,
    /// Open sumo-gui instead of sumo.
    pub gui: bool,
    /// How the loop talks to SUMO.
    pub coupling: Coupling,
    /// The RSU's liveness watcher and fallback (`rsu_runtime::liveness`). Off only to measure what a policy
    /// does alone (`run --liveness off`).
    pub liveness: bool,
}

/// Why [`Coupling::Libsumo`] fails while another libsumo simulation is open in this process.
#[cfg(feature = "libsumo")]
const LIBSUMO_BUSY: &str = "libsumo runs one simulation per process and one is open; use the TraCI coupling \
                            (`--sumo traci`) for simulations side by side";

/// Why [`Coupling::Libsumo`] fails in a build without the `libsumo` feature.
pub const LIBSUMO_NOT_BUILT: &str = "this sim-harness was built without libsumo: rebuild it with \
                                     `--features libsumo`, or use the TraCI coupling (`--sumo traci`)";

/// How the loop talks to SUMO. Both run the same SUMO on the same files and give the same traffic.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Coupling {
    /// SUMO as a child process over TraCI (TCP loopback, one round trip per step); any number side by side.
    #[default]
    Traci,
    /// SUMO inside this process through libsumo (feature `libsumo`): no socket, one simulation per process.
    Libsumo,
}

/// Per-step record.
#[derive(Clone, Debug, Serialize)]
pub struct StepRecord {
    /// Simulation time at the end of the step, s.
    pub time_s: f64,
    /// Vehicles in the network.
    pub vehicles: usize,
    /// Vehicles the RSU advised an acceleration.
    pub advised: usize,
    /// Wall time of the RSU's decision for this step (graph, inference, shield, advisories), µs: a
    /// measurement of this machine, not a result of the simulation.
    pub decision_us: f64,
    /// Mean speed, m/s.
    pub mean_speed_mps: f64,
    /// CO₂ of petrol vehicles emitted in this step, mg.
    pub petrol_co2_mg: f64,
    /// Petrol vehicles in the network (petrol vehicle-steps of this step).
    pub petrol_vehicles: usize,
    /// CO₂ of all vehicles emitted in this step, mg (electric ones emit 0).
    pub co2_mg: f64,
    /// Collisions that started in this step.
    pub collisions: usize,
    /// Reward terms.
    pub reward: Reward,
    /// `R_ω` at the run's ω.
    pub reward_omega: f64,
}

/// What the RSU told one vehicle in one decision, and where the vehicle was: the loop keeps the last
/// [`FORENSICS_DECISIONS`] decisions and, when a vehicle collides, files its records with the collision.
#[derive(Clone, Debug, Serialize)]
pub struct ControlRecord {
    /// Simulation time of the reports the decision used, s.
    pub time_s: f64,
    /// SUMO vehicle id.
    pub vehicle: String,
    /// SUMO lane and position on it, m.
    pub lane: String,
    /// Position on `lane`, m.
    pub lane_position_m: f64,
    /// Speed, m/s.
    pub speed_mps: f64,
    /// The advised acceleration, m/s², or `None` when told to plan locally.
    pub accel_mps2: Option<f32>,
    /// Why the vehicle plans locally, if it does (`ShieldRejected`, `OverCapacity`, …).
    pub local_planning: Option<String>,
}

/// Decisions kept for collision forensics (3 s, the shield's horizon).
pub const FORENSICS_DECISIONS: usize = 30;

/// A run is stalled once vehicles have been in the network for this long without one trip finishing, s. A
/// trip of the paper scenario takes 10–20 s and a busy junction finishes one every few seconds, so two
/// minutes without one is a gridlock (or a policy that parks everybody), not a queue.
pub const STALL_AFTER_S: f64 = 120.0;

/// How long before the last finished trip a stall's history starts, s: the gridlock forms in the minute or so
/// before the last vehicle gets out, and its history shows who stopped where under which advice.
pub const STALL_LEAD_S: f64 = 30.0;

/// Decisions the loop keeps: enough for a stall's history ([`STALL_LEAD_S`] + [`STALL_AFTER_S`] at 10 Hz).
const KEPT_DECISIONS: usize = ((STALL_LEAD_S + STALL_AFTER_S) / DT_S) as usize + 1;

/// Everything a run measured.
#[derive(Clone, Debug, Serialize)]
pub struct RunResult {
    /// ω of the run.
    pub omega: f32,
    /// Shield on.
    pub shield: bool,
    /// Steps simulated.
    pub steps: usize,
    /// Collision events.
    pub collisions: usize,
    /// Vehicles the scenario planned (the offered demand; SUMO-drawn demand: 0, unknown).
    pub planned: usize,
    /// Planned vehicles that entered the network.
    pub departed: usize,
    /// Served against offered demand at the end of the run, with the wait of the vehicles still queued to
    /// enter (all zero for a demand SUMO draws itself: the offered demand is unknown).
    pub served: ServedDemand,
    /// Completed trips (collided vehicles excluded).
    pub trips: Vec<Trip>,
    /// Per-step records.
    pub step_records: Vec<StepRecord>,
    /// For every vehicle in a collision, what the RSU told it over the last [`FORENSICS_DECISIONS`]
    /// decisions before the collision (oldest first, vehicles in SUMO's order of the collision).
    pub collision_forensics: Vec<ControlRecord>,
    /// When the run first stalled ([`STALL_AFTER_S`] without a finished trip while vehicles were in the
    /// network), s; `None` if it never did.
    pub stalled_at_s: Option<f64>,
    /// Every vehicle in the network when the run stalled, and what the RSU last told it.
    pub stall_forensics: Vec<ControlRecord>,
    /// Every decision from [`STALL_LEAD_S`] before the last finished trip up to the stall (oldest first): how
    /// the gridlock formed.
    pub stall_history: Vec<ControlRecord>,
    /// The SUMO outputs of the run (tripinfo), for cross-checks.
    pub tripinfo: PathBuf,
    /// Wall time of the loop, s.
    pub wall_s: f64,
    /// Reports the RSU accepted.
    pub reports_accepted: u64,
    /// Authenticated reports the RSU refused as implausible (off the path or map, time going back,
    /// position jumps, not fresh) or for a full table.
    pub reports_implausible: u64,
    /// Frames the RSU refused as unauthenticated, tampered, wrong-key or replayed: 0 in a run without an
    /// attacker, since the harness signs every report with the vehicle's key.
    pub auth_failures: u64,
    /// Acceleration advisories sent.
    pub advised: u64,
    /// Of `advised`: safe alternatives the shield chose instead of a failing proposal.
    pub substituted: u64,
    /// Of `advised`: options only safe for the shield's grace time, none being safe for its horizon.
    pub deferred: u64,
    /// Of `advised`: vehicles inside the junction the shield found no option for that is safe for its grace
    /// time (advised the least unsafe one instead of local planning).
    pub held_in_junction: u64,
    /// Local-planning advisories sent.
    pub local_planning: u64,
    /// The liveness watcher was on.
    pub liveness: bool,
    /// Vehicles the liveness watcher took over from the policy (each entry counted).
    pub liveness_entries: u64,
    /// Junction-wide stalls the watcher detected.
    pub liveness_junction_stalls: u64,
    /// Proposals the liveness fallback wrote instead of the policy's (vehicle-steps).
    pub liveness_vehicle_steps: u64,
    /// Of `liveness_vehicle_steps`: policy-driven vehicles told to stop at the line for a fallback vehicle.
    pub liveness_concerned_steps: u64,
}

impl RunResult {
    /// `Δ_F`, s.
    pub fn fairness_gap_s(&self) -> Option<f64> {
        fairness_gap(&self.trips)
    }

    /// Mean travel time over trips, s.
    pub fn mean_travel_time_s(&self) -> Option<f64> {
        let n = self.trips.len();
        (n > 0).then(|| self.trips.iter().map(Trip::travel_time_s).sum::<f64>() / n as f64)
    }

    /// Mean CO₂ per petrol trip, g.
    pub fn co2_per_petrol_trip_g(&self) -> Option<f64> {
        let petrol: Vec<f64> = self.trips.iter().filter(|t| t.petrol).map(|t| t.co2_mg / 1000.0).collect();
        (!petrol.is_empty()).then(|| petrol.iter().sum::<f64>() / petrol.len() as f64)
    }
}

/// Lane offsets along each path: `(path, lane id) → s of the lane's start`.
struct LaneOffsets(HashMap<String, Vec<(u8, f64)>>);

impl LaneOffsets {
    fn from_net(net: &Path, lanes_per_path: &[Vec<String>]) -> Result<Self, String> {
        let text = std::fs::read_to_string(net).map_err(|e| format!("{}: {e}", net.display()))?;
        let doc = roxmltree::Document::parse(&text).map_err(|e| format!("{}: {e}", net.display()))?;
        let mut lengths: HashMap<&str, f64> = HashMap::new();
        for lane in doc.descendants().filter(|n| n.has_tag_name("lane")) {
            let (Some(id), Some(len)) = (lane.attribute("id"), lane.attribute("length")) else { continue };
            let len: f64 = len.parse().map_err(|_| format!("{}: lane {id} has length {len:?}", net.display()))?;
            lengths.insert(id, len);
        }
        let mut offsets: HashMap<String, Vec<(u8, f64)>> = HashMap::new();
        for (path, lanes) in lanes_per_path.iter().enumerate() {
            let mut s = 0.0;
            for lane in lanes {
                offsets.entry(lane.clone()).or_default().push((path as u8, s));
                s += lengths.get(lane.as_str()).ok_or_else(|| format!("{}: no lane {lane}", net.display()))?;
            }
        }
        Ok(Self(offsets))
    }

    /// Position along `path` of a vehicle at `lane_position` on `lane`.
    fn position(&self, path: u8, lane: &str, lane_position: f64) -> Option<f64> {
        self.0.get(lane)?.iter().find(|(p, _)| *p == path).map(|(_, offset)| offset + lane_position)
    }
}

struct Tracked {
    planned: PlannedVehicle,
    numeric_id: u32,
    co2_mg: f64,
    /// The vehicle's own key, as provisioned from the RSU's master key.
    key: Key,
    /// Sequence number of the vehicle's last report.
    sequence: u64,
    /// The speed mode last sent to SUMO, and whether a `setSpeed` holds the vehicle's speed. Both persist in
    /// SUMO until changed, so each is sent only when it changes (one `setSpeed` per advised vehicle per step,
    /// nothing for a vehicle that stays with local planning), not every step.
    speed_mode: i32,
    speed_held: bool,
}

/// The run's key set: derived from the experiment seed, so a run is reproducible and no key is stored.
/// (Simulation keys only: a 64-bit seed is not a deployment secret.)
pub fn run_keys(seed: u64) -> KeySet {
    let mut secret = [0u8; 32];
    secret[..24].copy_from_slice(b"sim-harness run keys v1 ");
    secret[24..].copy_from_slice(&seed.to_le_bytes());
    KeySet::derive(&secret)
}

/// A scenario written to disk and everything the loop derives from it once (map, lane offsets, plan).
/// An [`Env`] borrows it: the RSU holds a reference to its map.
pub struct Prepared {
    files: ScenarioFiles,
    sumo_map: SumoMap,
    offsets: LaneOffsets,
    plan: HashMap<String, PlannedVehicle>,
    speed_limit: f64,
    ends_at_collision: bool,
    work_dir: PathBuf,
    gui: bool,
    coupling: Coupling,
}

impl Prepared {
    /// Writes `config`'s scenario into its work folder and reads the map back from the network.
    pub fn new(config: &LoopConfig) -> Result<Self, String> {
        std::fs::create_dir_all(&config.work_dir).map_err(|e| format!("{}: {e}", config.work_dir.display()))?;
        let files = scenario::write(&config.spec, config.seed, &config.work_dir)?;
        let sumo_map = sumo_map::map_from_net_file(&files.net).map_err(|e| e.to_string())?;
        let offsets = LaneOffsets::from_net(&files.net, &sumo_map.lanes)?;
        let plan: HashMap<String, PlannedVehicle> = files.vehicles.iter().map(|v| (v.id.clone(), v.clone())).collect();
        let speed_limit = f64::from(sumo_map.map.speed_limit_mps());
        Ok(Self {
            files,
            sumo_map,
            offsets,
            plan,
            speed_limit,
            ends_at_collision: config.spec.ends_at_collision,
            work_dir: config.work_dir.clone(),
            gui: config.gui,
            coupling: config.coupling,
        })
    }

    /// The generated files.
    pub fn files(&self) -> &ScenarioFiles {
        &self.files
    }

    /// The RSU's map of the network.
    pub fn map(&self) -> &IntersectionMap {
        &self.sumo_map.map
    }

    /// Simulation steps of the scenario.
    pub fn steps(&self) -> usize {
        (self.files.end_s / DT_S).round() as usize
    }
}

/// What one SUMO step measured (the *advance* phase).
struct Advanced {
    time_s: f64,
    vehicles: usize,
    mean_speed_mps: f64,
    petrol_co2_mg: f64,
    petrol_vehicles: usize,
    co2_mg: f64,
    collisions: usize,
    arrivals: usize,
    reward: Reward,
}

/// The advisories one decision turned into TraCI commands (the *decide* phase).
#[derive(Default)]
struct Decided {
    advised: usize,
    local_planning: usize,
    wall_us: f64,
}

/// The loop's state between steps: SUMO, the RSU and the bookkeeping of vehicles and trips.
struct Loop<'s, P: Policy<N_MAX, E_MAX>> {
    prepared: &'s Prepared,
    omega: f32,
    link: Option<Link>,
    rsu: Box<Rsu<'s, P, N_MAX, E_MAX, TRACKED>>,
    keys: KeySet,
    tracked: BTreeMap<String, Tracked>,
    next_id: u32,
    /// Planned vehicles that entered the network.
    entered: HashSet<String>,
    frame: [u8; MAX_COBS_FRAME_LEN],
    /// RSU vehicle number → the vehicles reported in the last step.
    by_number: HashMap<u32, Reported>,
    /// The last [`KEPT_DECISIONS`] decisions' control records, newest last.
    recent: VecDeque<Vec<ControlRecord>>,
    /// Simulation time of the last finished trip or empty network, s.
    progress_s: f64,
    now_ms: u64,
    time_s: f64,
    result: RunResult,
    started: std::time::Instant,
}

impl<'s, P: Policy<N_MAX, E_MAX>> Loop<'s, P> {
    fn start(prepared: &'s Prepared, config: &LoopConfig, policy: P) -> Result<Self, String> {
        let link = Link::start(prepared)?;
        let mut rsu_config = RsuConfig { omega: config.omega, shield: config.shield, ..RsuConfig::default() };
        rsu_config.liveness.enabled = config.liveness;
        let keys = run_keys(config.seed);
        let rsu = Box::new(Rsu::new(prepared.map(), policy, rsu_config, &[], keys.clone()));
        Ok(Self {
            prepared,
            omega: config.omega,
            link: Some(link),
            rsu,
            keys,
            tracked: BTreeMap::new(),
            next_id: 1,
            entered: HashSet::new(),
            frame: [0u8; MAX_COBS_FRAME_LEN],
            by_number: HashMap::new(),
            recent: VecDeque::with_capacity(KEPT_DECISIONS + 1),
            progress_s: 0.0,
            now_ms: 0,
            time_s: 0.0,
            result: RunResult {
                omega: config.omega,
                shield: config.shield,
                steps: 0,
                collisions: 0,
                planned: prepared.plan.len(),
                departed: 0,
                served: ServedDemand::default(),
                trips: Vec::new(),
                step_records: Vec::new(),
                collision_forensics: Vec::new(),
                stalled_at_s: None,
                stall_forensics: Vec::new(),
                stall_history: Vec::new(),
                tripinfo: prepared.files.tripinfo.clone(),
                wall_s: 0.0,
                reports_accepted: 0,
                reports_implausible: 0,
                auth_failures: 0,
                advised: 0,
                substituted: 0,
                deferred: 0,
                held_in_junction: 0,
                local_planning: 0,
                liveness: config.liveness,
                liveness_entries: 0,
                liveness_junction_stalls: 0,
                liveness_vehicle_steps: 0,
                liveness_concerned_steps: 0,
            },
            started: std::time::Instant::now(),
        })
    }

    /// SUMO steps (applying the commands of the last decision), the vehicles' reports reach the RSU through the
    /// wire format and its own decoder, and the step's reward is computed.
    fn advance(&mut self) -> Result<Advanced, String> {
        let link = self.link.as_mut().ok_or("the episode is over")?;
        let (time_s, steps) = (self.time_s, self.result.steps);
        let step = link.step(|| format!("t = {time_s:.1} s (step {})", steps + 1))?;
        self.result.steps += 1;
        let now_ms = (step.time * 1000.0).round() as u64;
        self.now_ms = now_ms;
        self.time_s = step.time;
        let collided: HashSet<&str> = step.colliding.iter().map(String::as_str).collect();
        let forensics = self.recent.len().saturating_sub(FORENSICS_DECISIONS)..;
        for id in &step.colliding {
            let records = self.recent.range(forensics.clone()).flatten().filter(|r| &r.vehicle == id);
            self.result.collision_forensics.extend(records.cloned());
        }
        for id in &step.departed {
            if let Some(planned) = self.prepared.plan.get(id) {
                let key = self.keys.vehicle_key(self.next_id);
                let t = Tracked {
                    planned: planned.clone(),
                    numeric_id: self.next_id,
                    co2_mg: 0.0,
                    key,
                    sequence: 0,
                    speed_mode: SPEED_MODE_ALL_CHECKS_OFF,
                    speed_held: false,
                };
                self.tracked.insert(id.clone(), t);
                self.next_id += 1;
                self.entered.insert(id.clone());
            }
            // Speed mode 32: every SUMO check off, the RSU (or the vehicle's own planner) is in charge.
            link.command(id, Command::SpeedMode(SPEED_MODE_ALL_CHECKS_OFF));
            link.command(id, Command::LaneChangeMode(0));
        }
        let mut arrivals = 0;
        for id in &step.arrived {
            if let Some(t) = self.tracked.remove(id)
                && !collided.contains(id.as_str())
            {
                arrivals += 1;
                self.result.trips.push(Trip {
                    vehicle: id.clone(),
                    petrol: t.planned.powertrain == scenario::Powertrain::Petrol,
                    path: t.planned.path,
                    planned_depart_s: t.planned.depart_s(),
                    // SUMO stamps an arrival with the time at which the step began (tripinfo agrees).
                    arrival_s: step.time - DT_S,
                    co2_mg: t.co2_mg,
                });
            }
        }
        if arrivals > 0 || step.vehicles.is_empty() {
            self.progress_s = step.time;
        } else if self.result.stalled_at_s.is_none() && step.time - self.progress_s >= STALL_AFTER_S {
            // The last decision's records hold every vehicle the RSU saw, and what it told each.
            self.result.stalled_at_s = Some(step.time);
            self.result.stall_forensics = self.recent.back().cloned().unwrap_or_default();
            let since = self.progress_s - STALL_LEAD_S;
            let history = self.recent.iter().flatten().filter(|r| r.time_s >= since);
            self.result.stall_history = history.cloned().collect();
        }
        // Reports, through the wire format and the RSU's own decoder.
        self.by_number.clear();
        let mut vehicle_steps = Vec::with_capacity(step.vehicles.len());
        let mut petrol_co2_mg = 0.0;
        let mut co2_mg = 0.0;
        let mut petrol_vehicles = 0;
        // By value: the ids and lanes move into `by_number` (no copies in the hot loop).
        for (id, vars) in step.vehicles {
            let Some(t) = self.tracked.get_mut(&id) else { continue };
            let speed = vars.speed.unwrap_or(0.0);
            let co2 = vars.co2.unwrap_or(0.0);
            let petrol = t.planned.powertrain == scenario::Powertrain::Petrol;
            t.co2_mg += co2 * DT_S;
            co2_mg += co2 * DT_S;
            if petrol {
                petrol_co2_mg += co2 * DT_S;
                petrol_vehicles += 1;
            }
            vehicle_steps.push(VehicleStep { speed_mps: speed, co2_mg_s: co2, petrol });
            let (Some(lane), Some(lane_pos), Some((x, y)), Some(angle)) =
                (vars.lane_id, vars.lane_position, vars.position, vars.angle)
            else {
                let reported = Reported { id, speed_mps: speed, lane: String::new(), lane_position_m: 0.0 };
                self.by_number.insert(t.numeric_id, reported);
                continue;
            };
            let position = self.prepared.offsets.position(t.planned.path, &lane, lane_pos);
            let reported = Reported { id, speed_mps: speed, lane, lane_position_m: lane_pos };
            self.by_number.insert(t.numeric_id, reported);
            let Some(position) = position else { continue };
            let report = VehicleReport {
                vehicle_id: t.numeric_id,
                timestamp_ms: now_ms,
                path: t.planned.path,
                position_m: position as f32,
                x_m: x as f32,
                y_m: y as f32,
                heading_rad: heading_from_navigational_deg(angle as f32),
                speed_mps: speed as f32,
                accel_mps2: vars.acceleration.unwrap_or(0.0) as f32,
                powertrain: if petrol { Powertrain::Petrol } else { Powertrain::Electric },
            };
            t.sequence += 1;
            let frame = Frame::new(Sender::Vehicle(t.numeric_id), t.sequence, Message::Report(report));
            let encoded = encode_cobs_frame(&frame, Some(&t.key), &mut self.frame).map_err(|e| format!("{e:?}"))?;
            let len = encoded.len();
            // Refusals are counted in the RSU's stats; the vehicle is then simply not controlled this step.
            let _ = self.rsu.accept(decode_cobs_frame(&mut self.frame[..len]), now_ms);
        }
        let collisions = step.collisions.len();
        self.result.collisions += collisions;
        let reward = Reward::of_step(&vehicle_steps, self.prepared.speed_limit, collisions > 0);
        let n = vehicle_steps.len();
        Ok(Advanced {
            time_s: step.time,
            vehicles: n,
            mean_speed_mps: if n > 0 { vehicle_steps.iter().map(|v| v.speed_mps).sum::<f64>() / n as f64 } else { 0.0 },
            petrol_co2_mg,
            petrol_vehicles,
            co2_mg,
            collisions,
            arrivals,
            reward,
        })
    }

    /// The RSU decides for the reports it holds; its advisories become the commands of the next SUMO step.
    fn decide(&mut self) -> Result<Decided, String> {
        let observed = self.observe()?;
        let acted = self.act()?;
        Ok(Decided {
            advised: observed.advised + acted.advised,
            local_planning: observed.local_planning + acted.local_planning,
            wall_us: observed.wall_us + acted.wall_us,
        })
    }

    /// The RSU builds its graph ([`Rsu::observe`]); vehicles it cannot control get their commands now.
    fn observe(&mut self) -> Result<Decided, String> {
        if self.recent.len() == KEPT_DECISIONS {
            let mut oldest = self.recent.pop_front().unwrap_or_default();
            oldest.clear();
            self.recent.push_back(oldest); // reuse its allocation
        } else {
            self.recent.push_back(Vec::new());
        }
        self.apply(Phase::Observe)
    }

    /// The RSU infers and shields on that graph ([`Rsu::act`]).
    fn act(&mut self) -> Result<Decided, String> {
        self.apply(Phase::Act)
    }

    fn apply(&mut self, phase: Phase) -> Result<Decided, String> {
        let started = std::time::Instant::now();
        let mut decided = Decided::default();
        let link = self.link.as_mut().ok_or("the episode is over")?;
        let (by_number, tracked) = (&self.by_number, &mut self.tracked);
        let records = self.recent.back_mut().ok_or("no decision open")?;
        let time_s = self.time_s;
        let to_commands = |advisory: &rsu_runtime::message::Advisory| {
            let Some(Reported { id, speed_mps: speed, lane, lane_position_m }) = by_number.get(&advisory.vehicle_id)
            else {
                return Ok(());
            };
            let (accel_mps2, local_planning) = match advisory.kind {
                AdvisoryKind::Accelerate { accel_mps2, .. } => (Some(accel_mps2), None),
                AdvisoryKind::UseLocalPlanning(reason) => (None, Some(format!("{reason:?}"))),
            };
            records.push(ControlRecord {
                time_s,
                vehicle: id.clone(),
                lane: lane.clone(),
                lane_position_m: *lane_position_m,
                speed_mps: *speed,
                accel_mps2,
                local_planning,
            });
            let Some(control) = tracked.get_mut(id) else { return Ok(()) };
            let mode = match advisory.kind {
                AdvisoryKind::Accelerate { .. } => SPEED_MODE_ALL_CHECKS_OFF,
                AdvisoryKind::UseLocalPlanning(_) => SPEED_MODE_DEFAULT,
            };
            if control.speed_mode != mode {
                link.command(id, Command::SpeedMode(mode));
                control.speed_mode = mode;
            }
            match advisory.kind {
                AdvisoryKind::Accelerate { accel_mps2, .. } => {
                    decided.advised += 1;
                    let target = (speed + f64::from(accel_mps2) * DT_S).max(0.0);
                    link.command(id, Command::Speed(target));
                    control.speed_held = true;
                }
                AdvisoryKind::UseLocalPlanning(_) => {
                    decided.local_planning += 1;
                    if control.speed_held {
                        link.command(id, Command::ReleaseSpeed);
                        control.speed_held = false;
                    }
                }
            }
            Ok::<(), String>(())
        };
        match phase {
            Phase::Observe => self.rsu.observe(self.now_ms, to_commands)?,
            Phase::Act => self.rsu.act(self.now_ms, to_commands)?,
        };
        decided.wall_us = started.elapsed().as_secs_f64() * 1e6;
        Ok(decided)
    }

    fn record(&self, step: &Advanced, decided: &Decided) -> StepRecord {
        StepRecord {
            time_s: step.time_s,
            vehicles: step.vehicles,
            advised: decided.advised,
            decision_us: decided.wall_us,
            mean_speed_mps: step.mean_speed_mps,
            petrol_co2_mg: step.petrol_co2_mg,
            petrol_vehicles: step.petrol_vehicles,
            co2_mg: step.co2_mg,
            collisions: step.collisions,
            reward: step.reward,
            reward_omega: step.reward.scalarised(f64::from(self.omega)),
        }
    }

    /// Closes SUMO (if still running) and hands back what the run measured.
    fn finish(mut self) -> Result<RunResult, String> {
        self.result.wall_s = self.started.elapsed().as_secs_f64();
        self.result.departed = self.entered.len();
        let entered = &self.entered;
        self.result.served = ServedDemand::at_end(
            self.time_s,
            self.prepared.plan.iter().map(|(id, v)| (v.depart_s(), entered.contains(id))),
            self.result.trips.len(),
        );
        let stats = self.rsu.stats();
        self.result.reports_accepted = stats.reports;
        self.result.reports_implausible = stats.rejected_not_fresh
            + stats.rejected_unknown_path
            + stats.rejected_implausible
            + stats.rejected_time_backwards
            + stats.rejected_jump
            + stats.rejected_table_full;
        (self.result.advised, self.result.substituted, self.result.local_planning) =
            (stats.advised, stats.substituted, stats.local_planning);
        (self.result.deferred, self.result.held_in_junction) = (stats.deferred, stats.held_in_junction);
        self.result.liveness_entries = stats.liveness_entries;
        self.result.liveness_junction_stalls = stats.liveness_junction_stalls;
        self.result.liveness_vehicle_steps = stats.liveness_vehicle_steps;
        self.result.liveness_concerned_steps = stats.liveness_concerned_steps;
        self.result.auth_failures = stats.rejected_unauthenticated
            + stats.rejected_tampered
            + stats.rejected_wrong_key
            + stats.rejected_replayed;
        if let Some(link) = self.link.take() {
            link.close()?;
        }
        Ok(self.result)
    }
}

/// The loop's connection to SUMO: commands for the next step, the step, its result.
enum Link {
    /// Commands queue in the batch and go with the step in one message.
    Traci { sumo: Box<Sumo>, batch: StepBatch },
    /// Commands run at once (as TraCI runs a message's commands before its step); the first failure is
    /// reported by the step, as TraCI reports a rejected command with the step's answer.
    #[cfg(feature = "libsumo")]
    Libsumo { sumo: sumo_traci::libsumo::Libsumo, failed: Option<sumo_traci::TraciError> },
}

impl Link {
    fn start(prepared: &Prepared) -> Result<Link, String> {
        let log = prepared.work_dir.join("sumo.log");
        match prepared.coupling {
            Coupling::Traci => {
                let mut launch = LaunchConfig { gui: prepared.gui, ..LaunchConfig::new() }
                    .arg("-c")
                    .arg(prepared.files.config.as_os_str())
                    .arg("--log")
                    .arg(log.as_os_str());
                if prepared.gui {
                    // Play at once and close at the end, so an eval sweep of many jobs needs no clicks.
                    launch = launch.args(["--start", "--quit-on-end"]);
                }
                let mut sumo = Sumo::launch(&launch).map_err(|e| format!("starting SUMO: {e}"))?;
                sumo.subscribe_junction_context(sumo_map::CENTRE, 1000.0, REPORTED_VARS).map_err(|e| e.to_string())?;
                use sumo_traci::ids::simulation as sim;
                sumo.subscribe_simulation(&[
                    sim::DEPARTED_IDS,
                    sim::ARRIVED_IDS,
                    sim::COLLIDING_VEHICLES_IDS,
                    sim::COLLISIONS,
                ])
                .map_err(|e| e.to_string())?;
                Ok(Link::Traci { sumo: Box::new(sumo), batch: StepBatch::new() })
            }
            Coupling::Libsumo if prepared.gui => {
                Err("libsumo has no GUI: watch a run with the TraCI coupling (`--sumo traci --gui`)".into())
            }
            #[cfg(feature = "libsumo")]
            Coupling::Libsumo => {
                // The configuration already turns the step log off (scenario::write).
                let options = ["-c".as_ref(), prepared.files.config.as_os_str(), "--log".as_ref(), log.as_os_str()];
                let sumo = sumo_traci::libsumo::Libsumo::start::<&std::ffi::OsStr>(&options).map_err(|e| match e {
                    sumo_traci::TraciError::LibsumoBusy => format!("starting SUMO (libsumo): {LIBSUMO_BUSY}"),
                    e => format!("starting SUMO (libsumo): {e}"),
                })?;
                Ok(Link::Libsumo { sumo, failed: None })
            }
            #[cfg(not(feature = "libsumo"))]
            Coupling::Libsumo => Err(LIBSUMO_NOT_BUILT.into()),
        }
    }

    /// Queues (TraCI) or runs (libsumo) one command for vehicle `id` before the next step.
    fn command(&mut self, id: &str, command: Command) {
        match self {
            Link::Traci { batch, .. } => {
                match command {
                    Command::Speed(speed_mps) => batch.set_speed(id, speed_mps),
                    Command::ReleaseSpeed => batch.release_speed(id),
                    Command::SpeedMode(mode) => batch.set_speed_mode(id, mode),
                    Command::LaneChangeMode(mode) => batch.set_lane_change_mode(id, mode),
                };
            }
            #[cfg(feature = "libsumo")]
            Link::Libsumo { sumo, failed } => {
                let outcome = match command {
                    Command::Speed(speed_mps) => sumo.set_speed(id, speed_mps),
                    // A negative speed hands the speed back, as TraCI's release does.
                    Command::ReleaseSpeed => sumo.set_speed(id, -1.0),
                    Command::SpeedMode(mode) => sumo.set_speed_mode(id, mode),
                    Command::LaneChangeMode(mode) => sumo.set_lane_change_mode(id, mode),
                };
                if let Err(e) = outcome {
                    failed.get_or_insert(e);
                }
            }
        }
    }

    /// Runs one step with the commands given since the last one; `at` names the time the step starts from
    /// in an error.
    fn step(&mut self, at: impl Fn() -> String) -> Result<StepResult, String> {
        match self {
            // `Sumo::step` empties the batch whatever the outcome.
            Link::Traci { sumo, batch } => sumo.step(batch).map_err(|e| match sumo.exit_status() {
                Some(status) => format!("SUMO died during the step after {} ({status}): {e}", at()),
                None => format!("SUMO step after {} failed: {e}", at()),
            }),
            #[cfg(feature = "libsumo")]
            Link::Libsumo { sumo, failed } => {
                if let Some(e) = failed.take() {
                    return Err(format!("a command for the step after {} failed: {e}", at()));
                }
                sumo.step().map_err(|e| format!("SUMO step after {} failed: {e}", at()))
            }
        }
    }

    fn close(self) -> Result<(), String> {
        match self {
            Link::Traci { sumo, .. } => (*sumo).close().map(|_| ()).map_err(|e| format!("closing SUMO: {e}")),
            #[cfg(feature = "libsumo")]
            Link::Libsumo { sumo, .. } => sumo.close().map_err(|e| e.to_string()),
        }
    }
}

/// What the loop tells SUMO about a vehicle.
#[derive(Clone, Copy)]
enum Command {
    /// Hold this speed, m/s.
    Speed(f64),
    /// Speed back to SUMO's car-following model.
    ReleaseSpeed,
    SpeedMode(i32),
    LaneChangeMode(i32),
}

/// A vehicle as SUMO reported it in the last step.
struct Reported {
    /// SUMO id.
    id: String,
    speed_mps: f64,
    /// Lane (empty if SUMO did not say), for the forensics.
    lane: String,
    /// m from the lane's start.
    lane_position_m: f64,
}

/// The two halves of an RSU decision.
#[derive(Clone, Copy)]
enum Phase {
    Observe,
    Act,
}

/// Runs one closed-loop simulation with `policy`.
pub fn run<P: Policy<N_MAX, E_MAX>>(config: &LoopConfig, policy: P) -> Result<RunResult, String> {
    let prepared = Prepared::new(config)?;
    let mut state = Loop::start(&prepared, config, policy)?;
    for _ in 0..prepared.steps() {
        let step = state.advance()?;
        let decided = state.decide()?;
        let record = state.record(&step, &decided);
        state.result.step_records.push(record);
        if step.collisions > 0 && prepared.ends_at_collision {
            break;
        }
    }
    state.finish()
}

/// A policy whose accelerations come from outside (a learner): each node slot gets the acceleration set for
/// its vehicle, NaN (so local planning) when none was. The shield, or clamping with the shield off, then
/// applies exactly as at deployment.
#[derive(Clone, Debug)]
pub struct ExternalActions {
    actions: Rc<RefCell<HashMap<u32, f32>>>,
    bounds: (f32, f32),
}

impl ExternalActions {
    /// Actions clamped by the shield into `[a_min, a_max]`, m/s².
    pub fn new(a_min: f32, a_max: f32) -> Self {
        Self { actions: Rc::default(), bounds: (a_min, a_max) }
    }

    /// Sets the accelerations (RSU vehicle number, m/s²) of the next decision; a repeated vehicle's last wins.
    pub fn set(&self, actions: &[(u32, f32)]) {
        let mut map = self.actions.borrow_mut();
        map.clear();
        map.extend(actions.iter().copied());
    }

    /// Forgets the accelerations set.
    pub fn clear(&self) {
        self.actions.borrow_mut().clear();
    }
}

impl<const N: usize, const E: usize> Policy<N, E> for ExternalActions {
    type Error = core::convert::Infallible;

    fn infer(&mut self, graph: &Graph<N, E>, out: &mut [f32; N]) -> Result<(), Self::Error> {
        *out = [0.0; N];
        let actions = self.actions.borrow();
        for (slot, node) in out.iter_mut().zip(graph.nodes()) {
            *slot = actions.get(&node.vehicle.id).copied().unwrap_or(f32::NAN);
        }
        Ok(())
    }

    fn bounds(&self) -> (f32, f32) {
        self.bounds
    }
}

/// One edge of an observation: `(source slot, target slot, relation, [1/d, χ/π])` (`onnx/README.md`).
pub type ObservedEdge = (u8, u8, u8, [f32; 2]);

/// The graph the RSU built from the reports of a step, in its slot order: what a learner observes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Simulation time, s.
    pub time_s: f64,
    /// RSU vehicle number of each node slot.
    pub vehicles: Vec<u32>,
    /// `[s, v, ã, k]` of each node slot.
    pub node_features: Vec<[f32; 4]>,
    /// Edges, sorted by (target, relation, source).
    pub edges: Vec<ObservedEdge>,
    /// ω in the graph.
    pub omega: f32,
}

impl Observation {
    fn of_graph(time_s: f64, graph: &Graph<N_MAX, E_MAX>) -> Self {
        Self {
            time_s,
            vehicles: graph.nodes().iter().map(|n| n.vehicle.id).collect(),
            node_features: graph.nodes().iter().map(|n| n.features).collect(),
            edges: graph.edges().iter().map(|e| (e.source, e.target, e.relation.0, e.features)).collect(),
            omega: graph.omega(),
        }
    }
}

/// Counters of one step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StepInfo {
    /// Collisions that started in the step.
    pub collisions: u32,
    /// Trips completed in the step (collided vehicles excluded).
    pub arrivals: u32,
    /// Vehicles advised an acceleration by the decision applied in the step.
    pub advised: u32,
    /// Vehicles told to plan locally by that decision.
    pub local_planning: u32,
}

/// What one [`Env::step`] led to.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Transition {
    /// The graph after the step (the next decision's input).
    pub observation: Observation,
    /// `[R_eff, R_env, R_saf]` of the step.
    pub reward: [f64; 3],
    /// The step had a collision (for a learner a crash is absorbing: it ends the episode in every scenario,
    /// so its cost includes the future it forfeits), or every planned vehicle has departed and left.
    pub terminated: bool,
    /// The scenario's duration is over.
    pub truncated: bool,
    /// Counters.
    pub info: StepInfo,
}

/// The closed loop as a learner's environment: the learner's accelerations replace the policy.
///
/// [`Env::reset`] starts SUMO, runs its first step and observes the RSU's graph; [`Env::step`] applies
/// accelerations to that very graph (through the shield), steps SUMO and returns the step's reward and the
/// next graph. Once the episode is over (truncated or terminated) SUMO is closed and `step` fails.
pub struct Env<'s> {
    state: Loop<'s, ExternalActions>,
    actions: ExternalActions,
    /// What the observation half of the current decision advised (vehicles beyond capacity).
    pending: Decided,
    done: bool,
}

impl<'s> Env<'s> {
    /// Starts an episode of `prepared` (made from `config`) with accelerations bounded by `a_min`, `a_max`.
    pub fn reset(
        prepared: &'s Prepared,
        config: &LoopConfig,
        a_min: f32,
        a_max: f32,
    ) -> Result<(Self, Observation), String> {
        if prepared.steps() < 2 {
            return Err(format!("an episode needs at least 2 steps, the scenario has {}", prepared.steps()));
        }
        let actions = ExternalActions::new(a_min, a_max);
        let state = Loop::start(prepared, config, actions.clone())?;
        let mut env = Self { state, actions, pending: Decided::default(), done: false };
        if let Err(e) = env.state.advance() {
            env.done = true;
            return Err(e);
        }
        let observation = env.observe().inspect_err(|_| env.done = true)?;
        Ok((env, observation))
    }

    /// Whether the episode is over.
    pub fn done(&self) -> bool {
        self.done
    }

    /// Steps taken by SUMO so far.
    pub fn steps(&self) -> usize {
        self.state.result.steps
    }

    /// The first half of the RSU's decision: it builds the graph of the current reports (vehicles beyond its
    /// capacity get their local-planning commands now); the learner acts on exactly this graph.
    fn observe(&mut self) -> Result<Observation, String> {
        self.pending = self.state.observe()?;
        Ok(Observation::of_graph(self.state.time_s, self.state.rsu.graph()))
    }

    fn end(&mut self) {
        self.done = true;
        if let Some(link) = self.state.link.take() {
            let _ = link.close();
        }
    }

    /// Applies `actions` (RSU vehicle number, m/s²) to the last observation's vehicles; vehicles without an
    /// action plan locally. Returns the reward of the SUMO step that follows and the next observation.
    pub fn step(&mut self, actions: &[(u32, f32)]) -> Result<Transition, String> {
        if self.done {
            return Err("the episode is over: send Reset".into());
        }
        self.actions.set(actions);
        let acted = self.state.act();
        self.actions.clear();
        let decided = match acted {
            Ok(acted) => Decided {
                advised: self.pending.advised + acted.advised,
                local_planning: self.pending.local_planning + acted.local_planning,
                wall_us: self.pending.wall_us + acted.wall_us,
            },
            Err(e) => {
                self.end();
                return Err(e);
            }
        };
        let step = match self.state.advance() {
            Ok(step) => step,
            Err(e) => {
                self.end();
                return Err(e);
            }
        };
        let observation = match self.observe() {
            Ok(observation) => observation,
            Err(e) => {
                self.end();
                return Err(e);
            }
        };
        let truncated = self.state.result.steps >= self.state.prepared.steps();
        // A crash ends the episode: were it to go on, the crashed vehicles' last reports would stay in the
        // graph for the RSU's staleness bound without a penalty, and a crash would cost only its own step.
        let terminated =
            step.collisions > 0 || (step.vehicles == 0 && self.state.entered.len() == self.state.prepared.plan.len());
        if truncated || terminated {
            self.end();
        }
        let r = step.reward;
        Ok(Transition {
            observation,
            reward: [r.efficiency, r.environment, r.safety],
            terminated,
            truncated,
            info: StepInfo {
                collisions: step.collisions as u32,
                arrivals: step.arrivals as u32,
                advised: decided.advised as u32,
                local_planning: decided.local_planning as u32,
            },
        })
    }
}
