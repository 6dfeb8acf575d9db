//! The closed loop: real SUMO, every decision through `rsu-runtime` exactly as an RSU makes it.
//!
//! Each 100 ms step: SUMO's state (one junction context subscription) → one `VehicleReport` per vehicle,
//! encoded as a COBS/postcard frame and decoded by the RSU's own decoder → graph → policy (native or tract)
//! → shield → accelerations applied with speed mode 32 and `setSpeed(v + a·dt)`. Vehicles advised to plan
//! locally, or beyond the RSU's capacity, get SUMO's own safe driving back (speed mode 31, speed released).
//! The step's reward terms and every trip's travel time and CO₂ are recorded through [`crate::metrics`].

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use rsu_runtime::graph::{E_MAX, N_MAX};
use rsu_runtime::map::IntersectionMap;
use rsu_runtime::message::{
    AdvisoryKind, MAX_COBS_FRAME_LEN, Message, Powertrain, VehicleReport, decode_cobs_frame, encode_cobs_frame,
    heading_from_navigational_deg,
};
use rsu_runtime::model::Policy;
use rsu_runtime::rsu::{Rsu, RsuConfig};
use serde::Serialize;

use crate::metrics::{Reward, Trip, VehicleStep, fairness_gap};
use crate::scenario::{self, PlannedVehicle, ScenarioSpec};
use crate::sumo_map;
use crate::traci::{LaunchConfig, SPEED_MODE_ALL_CHECKS_OFF, SPEED_MODE_DEFAULT, StepBatch, Sumo, VEHICLE_VARS};

/// Vehicles the RSU tracks beyond the `N_MAX` it controls.
const TRACKED: usize = 128;
/// Step length, s.
const DT_S: f64 = 0.1;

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
    /// Completed trips (collided vehicles excluded).
    pub trips: Vec<Trip>,
    /// Per-step records.
    pub step_records: Vec<StepRecord>,
    /// The SUMO outputs of the run (tripinfo), for cross-checks.
    pub tripinfo: PathBuf,
    /// Wall time of the loop, s.
    pub wall_s: f64,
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
}

/// Runs one closed-loop simulation with `policy`.
pub fn run<P: Policy<N_MAX, E_MAX>>(config: &LoopConfig, policy: P) -> Result<RunResult, String> {
    std::fs::create_dir_all(&config.work_dir).map_err(|e| format!("{}: {e}", config.work_dir.display()))?;
    let files = scenario::write(&config.spec, config.seed, &config.work_dir)?;
    let sumo_map = sumo_map::map_from_net_file(&files.net).map_err(|e| e.to_string())?;
    let map: &IntersectionMap = &sumo_map.map;
    let offsets = LaneOffsets::from_net(&files.net, &sumo_map.lanes)?;
    let plan: HashMap<String, PlannedVehicle> = files.vehicles.iter().map(|v| (v.id.clone(), v.clone())).collect();
    let speed_limit = f64::from(map.speed_limit_mps());

    let launch = LaunchConfig { gui: config.gui, ..LaunchConfig::new() }
        .arg("-c")
        .arg(files.config.as_os_str())
        .arg("--log")
        .arg(config.work_dir.join("sumo.log").as_os_str());
    let mut sumo = Sumo::launch(&launch).map_err(|e| format!("starting SUMO: {e}"))?;
    sumo.subscribe_junction_context(sumo_map::CENTRE, 1000.0, VEHICLE_VARS).map_err(|e| e.to_string())?;
    {
        use crate::traci::ids::simulation as sim;
        sumo.subscribe_simulation(&[sim::DEPARTED_IDS, sim::ARRIVED_IDS, sim::COLLIDING_VEHICLES_IDS, sim::COLLISIONS])
            .map_err(|e| e.to_string())?;
    }

    let rsu_config = RsuConfig { omega: config.omega, shield: config.shield, ..RsuConfig::default() };
    let mut rsu: Box<Rsu<'_, P, N_MAX, E_MAX, TRACKED>> = Box::new(Rsu::new(map, policy, rsu_config, &[]));
    let mut tracked: BTreeMap<String, Tracked> = BTreeMap::new();
    let mut next_id = 1u32;
    let mut batch = StepBatch::new();
    let mut result = RunResult {
        omega: config.omega,
        shield: config.shield,
        steps: 0,
        collisions: 0,
        trips: Vec::new(),
        step_records: Vec::new(),
        tripinfo: files.tripinfo.clone(),
        wall_s: 0.0,
    };
    let steps = (files.end_s / DT_S).round() as usize;
    let started = std::time::Instant::now();
    let mut frame = [0u8; MAX_COBS_FRAME_LEN];
    for _ in 0..steps {
        let step = sumo.step(&mut batch).map_err(|e| format!("SUMO step failed: {e}"))?;
        batch.clear();
        result.steps += 1;
        let now_ms = (step.time * 1000.0).round() as u64;
        let collided: std::collections::HashSet<&str> = step.colliding.iter().map(String::as_str).collect();
        for id in &step.departed {
            if let Some(planned) = plan.get(id) {
                tracked.insert(id.clone(), Tracked { planned: planned.clone(), numeric_id: next_id, co2_mg: 0.0 });
                next_id += 1;
            }
            // Speed mode 32: every SUMO check off, the RSU (or the vehicle's own planner) is in charge.
            batch.set_speed_mode(id, SPEED_MODE_ALL_CHECKS_OFF).set_lane_change_mode(id, 0);
        }
        for id in &step.arrived {
            if let Some(t) = tracked.remove(id)
                && !collided.contains(id.as_str())
            {
                result.trips.push(Trip {
                    vehicle: id.clone(),
                    petrol: t.planned.powertrain == scenario::Powertrain::Petrol,
                    planned_depart_s: t.planned.depart_s(),
                    // SUMO stamps an arrival with the time at which the step began (tripinfo agrees).
                    arrival_s: step.time - DT_S,
                    co2_mg: t.co2_mg,
                });
            }
        }
        // Reports, through the wire format and the RSU's own decoder.
        let mut by_number: HashMap<u32, (&str, f64)> = HashMap::new();
        let mut vehicle_steps = Vec::with_capacity(step.vehicles.len());
        let mut petrol_co2_mg = 0.0;
        let mut co2_mg = 0.0;
        let mut petrol_vehicles = 0;
        for (id, vars) in &step.vehicles {
            let Some(t) = tracked.get_mut(id) else { continue };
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
            by_number.insert(t.numeric_id, (id.as_str(), speed));
            let (Some(lane), Some(lane_pos), Some((x, y)), Some(angle)) =
                (&vars.lane_id, vars.lane_position, vars.position, vars.angle)
            else {
                continue;
            };
            let Some(position) = offsets.position(t.planned.path, lane, lane_pos) else { continue };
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
            let encoded = encode_cobs_frame(&Message::Report(report), &mut frame).map_err(|e| format!("{e:?}"))?;
            let len = encoded.len();
            rsu.accept(decode_cobs_frame(&mut frame[..len]), now_ms);
        }
        let mut advised = 0;
        let decided = rsu.decide(now_ms, |advisory| {
            let Some(&(id, speed)) = by_number.get(&advisory.vehicle_id) else { return Ok(()) };
            match advisory.kind {
                AdvisoryKind::Accelerate { accel_mps2, .. } => {
                    advised += 1;
                    let target = (speed + f64::from(accel_mps2) * DT_S).max(0.0);
                    batch.set_speed_mode(id, SPEED_MODE_ALL_CHECKS_OFF).set_speed(id, target);
                }
                AdvisoryKind::UseLocalPlanning(_) => {
                    batch.set_speed_mode(id, SPEED_MODE_DEFAULT).release_speed(id);
                }
            }
            Ok::<(), String>(())
        });
        decided?;
        let collisions = step.collisions.len();
        result.collisions += collisions;
        let reward = Reward::of_step(&vehicle_steps, speed_limit, collisions > 0);
        let n = vehicle_steps.len();
        result.step_records.push(StepRecord {
            time_s: step.time,
            vehicles: n,
            advised,
            mean_speed_mps: if n > 0 { vehicle_steps.iter().map(|v| v.speed_mps).sum::<f64>() / n as f64 } else { 0.0 },
            petrol_co2_mg,
            petrol_vehicles,
            co2_mg,
            collisions,
            reward,
            reward_omega: reward.scalarised(f64::from(config.omega)),
        });
    }
    result.wall_s = started.elapsed().as_secs_f64();
    sumo.close().map_err(|e| format!("closing SUMO: {e}"))?;
    Ok(result)
}
