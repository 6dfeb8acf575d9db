//! Seeded, reproducible SUMO scenarios: the demand (`.rou.xml`), the configuration (`.sumocfg`) and, for the
//! baselines, a network whose centre junction has another type.
//!
//! Two demands (see [`ScenarioSpec::paper`] and [`ScenarioSpec::reference`]):
//!
//! * **paper**: Poisson arrivals, 1200 veh/h in total spread equally over the 12 movements (100 veh/h each),
//!   each vehicle electric with probability 0.5, 3600 s, inserted at the start of the approach with
//!   `departSpeed="max"`.
//! * **reference** (the authors' code, one episode per seed): 4 vehicles at rest (`departPos="0"`,
//!   `departSpeed="0"`) at the start of each approach at t = 0, each with a uniformly random turn, exactly 2 of the 4
//!   electric, 1000 steps.
//!
//! All randomness of the demand is drawn in Rust from ChaCha8 keyed by the experiment seed (one stream per
//! purpose, and one per movement for the Poisson arrivals, so a shorter run is a prefix of a longer one with the
//! same seed); SUMO's own seed is derived from the same experiment seed and written into the `.sumocfg`. The same
//! spec and seed give byte-identical files. The transforms from random words to numbers (uniform, exponential,
//! index) are written out here, so the files depend only on the ChaCha key stream, not on a distribution
//! library's version.
//!
//! Planned departures are whole steps and are written into the route file; SUMO may insert a vehicle later
//! than planned when its approach lane is blocked (its tripinfo `departDelay`), so travel times are measured
//! from the planned departure ([`TripInfo::travel_time_s`]), which keeps a queue outside the network visible.
//!
//! Vehicle types `petrol` and `electric`: the powertrain is read from the type id ([`Powertrain::from_type_id`]).
//! Drivers are deterministic (`sigma` 0, speed factor exactly 1): with all demand randomness drawn here, a
//! baseline run with SUMO's drivers is a function of the seed alone, and a controller's vehicles do not depend on
//! SUMO's driver model anyway.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use chacha20::ChaCha8Rng;
use chacha20::rand_core::{Rng, SeedableRng};

use crate::sumo_map::{self, ARMS, CENTRE, Scenario};
use crate::xml::escape;

/// Simulation step, s.
pub const STEP_LENGTH_S: f64 = 0.1;
/// Steps per simulated second.
pub const STEPS_PER_SECOND: u32 = 10;
/// Emission class of the paper's petrol cars (SUMO's default model since 1.23).
pub const PAPER_PETROL_CLASS: &str = "HBEFA4/PC_petrol_Euro-4";
/// Emission class of the reference code's petrol cars (SUMO's default before 1.23).
pub const REFERENCE_PETROL_CLASS: &str = "HBEFA3/PC_G_EU4";
/// Emission class of the electric cars (SUMO's energy model; reports electricity and CO2 = 0).
pub const ELECTRIC_CLASS: &str = "Energy/unknown";
/// The paper's total demand, veh/h.
pub const PAPER_VEHICLES_PER_HOUR: f64 = 1200.0;
/// Number of movements (3 turns from each of 4 approaches).
pub const MOVEMENTS: u8 = 12;
/// Name of the trip-information output the `.sumocfg` asks for, beside it.
pub const TRIPINFO_FILE: &str = "tripinfo.xml";
/// Name of the collision output the `.sumocfg` asks for, beside it.
pub const COLLISIONS_FILE: &str = "collisions.xml";
/// Name of the statistic output (SUMO's end-of-run counts) the `.sumocfg` asks for, beside it.
pub const STATISTICS_FILE: &str = "statistics.xml";

/// ChaCha stream of the SUMO seed.
const STREAM_SUMO_SEED: u64 = 1;
/// ChaCha stream of the episode demand.
const STREAM_EPISODE: u64 = 2;
/// ChaCha stream of [`episode_seed`].
const STREAM_EPISODE_SEEDS: u64 = 3;
/// First ChaCha stream of the Poisson arrivals; movement `p` uses this plus `p`.
const STREAM_POISSON: u64 = 16;

/// What drives a vehicle, as its SUMO vehicle type says.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Powertrain {
    /// Combustion engine; emission class per scenario.
    Petrol,
    /// Battery electric; [`ELECTRIC_CLASS`] with a battery device.
    Electric,
}

impl Powertrain {
    /// The SUMO vehicle type id.
    pub fn type_id(self) -> &'static str {
        match self {
            Powertrain::Petrol => "petrol",
            Powertrain::Electric => "electric",
        }
    }

    /// The powertrain of a vehicle type id written by this module.
    pub fn from_type_id(id: &str) -> Option<Self> {
        match id {
            "petrol" => Some(Powertrain::Petrol),
            "electric" => Some(Powertrain::Electric),
            _ => None,
        }
    }
}

/// SUMO's `departSpeed` for the Poisson demand.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum DepartSpeed {
    /// `max`: as fast as the vehicle, the lane and the leader allow at insertion. Insertion is delayed only while
    /// the start of the approach is occupied.
    Max,
    /// `desired`: the desired speed (here the speed limit); insertion waits until that speed is safe.
    Desired,
    /// `speedLimit`: the lane's speed limit; insertion waits until that speed is safe.
    SpeedLimit,
    /// A fixed speed, m/s.
    Value(f64),
}

impl DepartSpeed {
    fn attribute(self) -> String {
        match self {
            DepartSpeed::Max => "max".into(),
            DepartSpeed::Desired => "desired".into(),
            DepartSpeed::SpeedLimit => "speedLimit".into(),
            DepartSpeed::Value(v) => num(v),
        }
    }
}

/// How the Poisson arrivals are written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoissonForm {
    /// Every vehicle written out (`<vehicle depart=…>`), arrival times and powertrains drawn here (the default):
    /// the planned departures are in the file and in [`ScenarioFiles::vehicles`].
    Vehicles,
    /// One `<flow period="exp(rate)">` per movement over a `vTypeDistribution`: SUMO draws the arrivals and the
    /// types from its seed (derived from the experiment seed), so only SUMO 1.28.0 reproduces them; planned
    /// departures are then only available from tripinfo (`depart` − `departDelay`).
    SumoFlows,
}

/// Poisson demand over all 12 movements.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoissonDemand {
    /// Total demand before scaling, veh/h, split equally over the 12 movements.
    pub vehicles_per_hour: f64,
    /// Demand factor (1.5, 2 for soak tests).
    pub scale: f64,
    /// Probability that a vehicle is electric.
    pub electric_share: f64,
    /// Insertion speed.
    pub depart_speed: DepartSpeed,
    /// How the arrivals are written.
    pub form: PoissonForm,
}

impl Default for PoissonDemand {
    fn default() -> Self {
        Self {
            vehicles_per_hour: PAPER_VEHICLES_PER_HOUR,
            scale: 1.0,
            electric_share: 0.5,
            depart_speed: DepartSpeed::Max,
            form: PoissonForm::Vehicles,
        }
    }
}

impl PoissonDemand {
    /// Arrival rate of one movement, veh/s.
    pub fn rate_per_movement(&self) -> f64 {
        self.vehicles_per_hour * self.scale / f64::from(MOVEMENTS) / 3600.0
    }
}

/// The reference code's episode: one vehicle at rest at the start of each approach at t = 0, each with a
/// uniformly random turn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EpisodeDemand {
    /// How many of the 4 vehicles are electric, chosen uniformly at random (the reference: 2).
    pub electric: u8,
}

impl Default for EpisodeDemand {
    fn default() -> Self {
        Self { electric: 2 }
    }
}

/// Traffic demand.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Demand {
    /// Continuous Poisson arrivals (the paper).
    Poisson(PoissonDemand),
    /// Four vehicles at rest (the reference code).
    Episode(EpisodeDemand),
}

/// Control of the centre junction. [`JunctionControl::Priority`] is the committed network; every other
/// control is built by `netconvert` from the committed plain XML with only the centre node's type changed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum JunctionControl {
    /// `priority`, N–S major road (the committed network).
    Priority,
    /// `right_before_left`.
    RightBeforeLeft,
    /// `allway_stop`: every vehicle stops at the line.
    AllwayStop,
    /// `unregulated`: no rules, and SUMO registers no junction collisions on it.
    Unregulated,
    /// `traffic_light`, fixed-time programme (`tlType="static"`).
    TrafficLightStatic,
    /// `traffic_light`, gap-actuated programme (`tlType="actuated"`).
    TrafficLightActuated,
}

impl JunctionControl {
    /// Every control.
    pub const ALL: [JunctionControl; 6] = [
        JunctionControl::Priority,
        JunctionControl::RightBeforeLeft,
        JunctionControl::AllwayStop,
        JunctionControl::Unregulated,
        JunctionControl::TrafficLightStatic,
        JunctionControl::TrafficLightActuated,
    ];

    /// Name used in file names and on command lines.
    pub fn name(self) -> &'static str {
        match self {
            JunctionControl::Priority => "priority",
            JunctionControl::RightBeforeLeft => "right_before_left",
            JunctionControl::AllwayStop => "allway_stop",
            JunctionControl::Unregulated => "unregulated",
            JunctionControl::TrafficLightStatic => "traffic_light_static",
            JunctionControl::TrafficLightActuated => "traffic_light_actuated",
        }
    }

    /// The control of a [`name`](Self::name).
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|c| c.name() == name)
    }

    /// The node `type` and `tlType` attributes.
    fn node_attributes(self) -> (&'static str, Option<&'static str>) {
        match self {
            JunctionControl::Priority => ("priority", None),
            JunctionControl::RightBeforeLeft => ("right_before_left", None),
            JunctionControl::AllwayStop => ("allway_stop", None),
            JunctionControl::Unregulated => ("unregulated", None),
            JunctionControl::TrafficLightStatic => ("traffic_light", Some("static")),
            JunctionControl::TrafficLightActuated => ("traffic_light", Some("actuated")),
        }
    }
}

/// SUMO's `collision.action`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CollisionAction {
    /// Both vehicles are removed and each event is reported once (the default, and what the closed loop uses).
    /// Removed vehicles also appear in the arrived list and in tripinfo (`vaporized="collision"`): exclude them
    /// from travel-time statistics.
    Remove,
    /// Vehicles stay; TraCI's collision records repeat every step while they overlap (de-duplicate by pair).
    Warn,
    /// SUMO's default: the collider is teleported on.
    Teleport,
    /// No reaction.
    None,
}

impl CollisionAction {
    fn name(self) -> &'static str {
        match self {
            CollisionAction::Remove => "remove",
            CollisionAction::Warn => "warn",
            CollisionAction::Teleport => "teleport",
            CollisionAction::None => "none",
        }
    }
}

/// Vehicle-type parameters shared by both powertrains (the electric type adds mass and battery).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VehicleParams {
    /// Length, m.
    pub length_m: f64,
    /// Standstill gap to the leader, m.
    pub min_gap_m: f64,
    /// Maximum acceleration, m/s².
    pub accel: f64,
    /// Comfortable deceleration, m/s².
    pub decel: f64,
    /// Emergency deceleration, m/s².
    pub emergency_decel: f64,
    /// Krauss driver imperfection (0 = deterministic).
    pub sigma: f64,
    /// Desired time headway, s.
    pub tau_s: f64,
    /// Maximum speed, m/s.
    pub max_speed: f64,
    /// Mass of the electric type, kg.
    pub electric_mass_kg: f64,
    /// Battery capacity of the electric type, Wh.
    pub battery_capacity_wh: f64,
    /// Battery charge at departure, Wh.
    pub battery_charge_wh: f64,
}

impl Default for VehicleParams {
    fn default() -> Self {
        Self {
            length_m: 5.0,
            min_gap_m: 2.5,
            accel: 2.6,
            decel: 4.5,
            emergency_decel: 9.0,
            sigma: 0.0,
            tau_s: 1.0,
            max_speed: 30.0,
            electric_mass_kg: 1830.0,
            battery_capacity_wh: 35000.0,
            battery_charge_wh: 17500.0,
        }
    }
}

/// Everything a scenario is generated from besides the seed.
#[derive(Clone, Debug, PartialEq)]
pub struct ScenarioSpec {
    /// Which network (and scenario name).
    pub scenario: Scenario,
    /// Traffic demand.
    pub demand: Demand,
    /// Control of the centre junction.
    pub junction: JunctionControl,
    /// Emission class of the `petrol` type.
    pub petrol_emission_class: String,
    /// Simulated steps of [`STEP_LENGTH_S`]; also bounds the planned departures.
    pub horizon_steps: u32,
    /// SUMO's reaction to a collision.
    pub collision_action: CollisionAction,
    /// A run ends at the step with its first collision (the reference's episodes do, so its crash count is
    /// one per crashed episode); otherwise the traffic flows on and collisions are counted to the end.
    pub ends_at_collision: bool,
    /// Vehicle-type parameters.
    pub vehicle: VehicleParams,
    /// Where the committed scenarios live (`scenarios/<name>/<name>.net.xml`, `.nod.xml`, `.edg.xml`).
    pub scenarios_dir: PathBuf,
}

impl Default for ScenarioSpec {
    fn default() -> Self {
        Self::paper()
    }
}

impl ScenarioSpec {
    /// The paper: Poisson 1200 veh/h over the 12 movements, half electric, HBEFA4 petrol class, 3600 s.
    pub fn paper() -> Self {
        Self {
            scenario: Scenario::Paper,
            demand: Demand::Poisson(PoissonDemand::default()),
            junction: JunctionControl::Priority,
            petrol_emission_class: PAPER_PETROL_CLASS.into(),
            horizon_steps: 3600 * STEPS_PER_SECOND,
            collision_action: CollisionAction::Remove,
            ends_at_collision: false,
            vehicle: VehicleParams::default(),
            scenarios_dir: sumo_map::default_scenarios_dir(),
        }
    }

    /// The paper scenario over `duration_s` with a total Poisson demand of `demand_veh_h` (split equally over
    /// the 12 movements, before [`PoissonDemand::scale`]): what `run`, `eval` and `baselines` run for
    /// `--duration` and `--demand`.
    pub fn paper_with(duration_s: f64, demand_veh_h: f64) -> Self {
        Self::paper().with_duration_s(duration_s).with_poisson(|p| p.vehicles_per_hour = demand_veh_h)
    }

    /// Total Poisson demand after scaling, veh/h (`None` for an episode demand).
    pub fn demand_veh_h(&self) -> Option<f64> {
        match &self.demand {
            Demand::Poisson(p) => Some(p.vehicles_per_hour * p.scale),
            Demand::Episode(_) => None,
        }
    }

    /// The reference code's episode: 4 vehicles at rest, random turns, 2 electric, HBEFA3 petrol class,
    /// 1000 steps, on the reference network (50 m arms, 30 m/s).
    pub fn reference() -> Self {
        Self {
            scenario: Scenario::Reference,
            demand: Demand::Episode(EpisodeDemand::default()),
            petrol_emission_class: REFERENCE_PETROL_CLASS.into(),
            horizon_steps: 1000,
            ends_at_collision: true,
            ..Self::paper()
        }
    }

    /// The same spec with another duration, s (rounded to whole steps).
    pub fn with_duration_s(mut self, seconds: f64) -> Self {
        self.horizon_steps = (seconds * f64::from(STEPS_PER_SECOND)).round().max(0.0) as u32;
        self
    }

    /// The same spec with another centre-junction control.
    pub fn with_junction(mut self, junction: JunctionControl) -> Self {
        self.junction = junction;
        self
    }

    /// The same spec with the Poisson demand changed by `f` (no effect on an episode demand).
    pub fn with_poisson(mut self, f: impl FnOnce(&mut PoissonDemand)) -> Self {
        if let Demand::Poisson(p) = &mut self.demand {
            f(p);
        }
        self
    }

    /// Simulated duration, s.
    pub fn duration_s(&self) -> f64 {
        f64::from(self.horizon_steps) * STEP_LENGTH_S
    }

    fn validate(&self) -> Result<(), String> {
        if self.horizon_steps == 0 {
            return Err("horizon_steps is 0".into());
        }
        match &self.demand {
            Demand::Poisson(p) => {
                if !(p.vehicles_per_hour.is_finite() && p.vehicles_per_hour > 0.0) {
                    return Err(format!("vehicles_per_hour must be positive, got {}", p.vehicles_per_hour));
                }
                if !(p.scale.is_finite() && p.scale > 0.0) {
                    return Err(format!("demand scale must be positive, got {}", p.scale));
                }
                if !(0.0..=1.0).contains(&p.electric_share) {
                    return Err(format!("electric_share must lie in [0, 1], got {}", p.electric_share));
                }
                if let DepartSpeed::Value(v) = p.depart_speed
                    && !(v.is_finite() && v >= 0.0)
                {
                    return Err(format!("depart speed must be non-negative, got {v}"));
                }
            }
            Demand::Episode(e) => {
                if e.electric > 4 {
                    return Err(format!("an episode has 4 vehicles, {} cannot be electric", e.electric));
                }
            }
        }
        if self.petrol_emission_class.trim().is_empty() {
            return Err("petrol_emission_class is empty".into());
        }
        Ok(())
    }
}

/// One vehicle of the demand as planned.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PlannedVehicle {
    /// SUMO vehicle id.
    pub id: String,
    /// Map path id, 3·approach + turn (0 = right, 1 = straight, 2 = left).
    pub path: u8,
    /// Vehicle type.
    pub powertrain: Powertrain,
    /// Planned departure, steps from the start (SUMO may insert later: `departDelay`).
    pub depart_step: u32,
}

impl PlannedVehicle {
    /// Arm the vehicle comes from (0 = south, 1 = east, 2 = north, 3 = west).
    pub fn approach(&self) -> u8 {
        self.path / 3
    }

    /// 0 = right, 1 = straight, 2 = left.
    pub fn turn(&self) -> u8 {
        self.path % 3
    }

    /// Planned departure, s.
    pub fn depart_s(&self) -> f64 {
        f64::from(self.depart_step) * STEP_LENGTH_S
    }
}

/// The files [`write()`] made and what they contain.
#[derive(Clone, Debug, PartialEq)]
pub struct ScenarioFiles {
    /// The output directory.
    pub dir: PathBuf,
    /// The `.sumocfg` (run `sumo -c` on it).
    pub config: PathBuf,
    /// The `.rou.xml`.
    pub routes: PathBuf,
    /// The network the configuration uses: the committed one, or one built into `dir` for another junction control.
    pub net: PathBuf,
    /// Where SUMO writes trip information (with emissions) when run on `config`.
    pub tripinfo: PathBuf,
    /// Where SUMO writes collisions when run on `config`.
    pub collisions: PathBuf,
    /// Where SUMO writes its end-of-run statistics (vehicles inserted, still waiting to enter, …).
    pub statistics: PathBuf,
    /// SUMO's seed, written into `config`.
    pub sumo_seed: u32,
    /// Simulation end, s (the begin is 0).
    pub end_s: f64,
    /// The vehicles in departure order (empty for [`PoissonForm::SumoFlows`]).
    pub vehicles: Vec<PlannedVehicle>,
}

/// The ChaCha8 generator of an experiment seed on one stream. The 256-bit key is the seed expanded with
/// SplitMix64, so that nearby seeds give unrelated keys.
fn rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    let mut state = seed;
    for chunk in key.chunks_exact_mut(8) {
        chunk.copy_from_slice(&splitmix64(&mut state).to_le_bytes());
    }
    let mut rng = ChaCha8Rng::from_seed(key);
    rng.set_stream(stream);
    rng
}

fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Uniform in [0, 1) with 53 random bits.
fn uniform(rng: &mut ChaCha8Rng) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Exponential with the given rate (1/s). `libm` keeps the logarithm the same on every platform.
fn exponential(rng: &mut ChaCha8Rng, rate: f64) -> f64 {
    -libm::log1p(-uniform(rng)) / rate
}

/// Uniform integer in [0, n), unbiased (rejection of the incomplete top zone).
fn below(rng: &mut ChaCha8Rng, n: u64) -> u64 {
    assert!(n > 0);
    let zone = u64::MAX - (0u64.wrapping_sub(n) % n);
    loop {
        let x = rng.next_u64();
        if x <= zone {
            return x % n;
        }
    }
}

/// SUMO's seed for an experiment seed (in [0, 2³¹), as SUMO's `--seed` is an int).
pub fn sumo_seed(seed: u64) -> u32 {
    rng(seed, STREAM_SUMO_SEED).next_u32() >> 1
}

/// The seed of episode `episode` of an experiment: a deterministic function of both, distinct for distinct
/// episodes with overwhelming probability. Pass it to [`write()`] for that episode.
pub fn episode_seed(experiment_seed: u64, episode: u64) -> u64 {
    let mut r = rng(experiment_seed, STREAM_EPISODE_SEEDS);
    r.set_word_pos(u128::from(episode) * 2);
    r.next_u64()
}

/// The vehicles of a spec's demand for a seed, in departure order (ties by path id); their ids are `v0`, `v1`, …
/// in that order. Empty for [`PoissonForm::SumoFlows`], where SUMO draws the vehicles.
pub fn plan(spec: &ScenarioSpec, seed: u64) -> Result<Vec<PlannedVehicle>, String> {
    spec.validate()?;
    let mut vehicles = match &spec.demand {
        Demand::Poisson(p) if p.form == PoissonForm::SumoFlows => return Ok(Vec::new()),
        Demand::Poisson(p) => poisson(p, spec.horizon_steps, seed),
        Demand::Episode(e) => episode(e, seed),
    };
    vehicles.sort_by_key(|v| (v.depart_step, v.path));
    for (i, v) in vehicles.iter_mut().enumerate() {
        v.id = format!("v{i}");
    }
    Ok(vehicles)
}

fn poisson(p: &PoissonDemand, horizon_steps: u32, seed: u64) -> Vec<PlannedVehicle> {
    let rate = p.rate_per_movement();
    let horizon_s = f64::from(horizon_steps) * STEP_LENGTH_S;
    let mut vehicles = Vec::new();
    for path in 0..MOVEMENTS {
        let mut r = rng(seed, STREAM_POISSON + u64::from(path));
        let mut t = 0.0;
        loop {
            t += exponential(&mut r, rate);
            // Draw the powertrain for every arrival, so the arrival times do not depend on the share.
            let electric = uniform(&mut r) < p.electric_share;
            if t >= horizon_s {
                break;
            }
            // The first step at or after the arrival: when SUMO could insert it at the earliest.
            let step = (t * f64::from(STEPS_PER_SECOND)).ceil();
            if step >= f64::from(horizon_steps) {
                break;
            }
            vehicles.push(PlannedVehicle {
                id: String::new(),
                path,
                powertrain: if electric { Powertrain::Electric } else { Powertrain::Petrol },
                depart_step: step as u32,
            });
        }
    }
    vehicles
}

fn episode(e: &EpisodeDemand, seed: u64) -> Vec<PlannedVehicle> {
    let mut r = rng(seed, STREAM_EPISODE);
    let turns: Vec<u8> = (0..4).map(|_| below(&mut r, 3) as u8).collect();
    // Partial Fisher–Yates: the first `electric` entries are a uniform subset of the approaches.
    let mut order = [0u8, 1, 2, 3];
    for i in 0..usize::from(e.electric) {
        let j = i + below(&mut r, (4 - i) as u64) as usize;
        order.swap(i, j);
    }
    let electric = &order[..usize::from(e.electric)];
    (0..4u8)
        .map(|approach| PlannedVehicle {
            id: String::new(),
            path: 3 * approach + turns[usize::from(approach)],
            powertrain: if electric.contains(&approach) { Powertrain::Electric } else { Powertrain::Petrol },
            depart_step: 0,
        })
        .collect()
}

/// The edges of a path id, e.g. `["S2C", "C2E"]` for path 0.
pub fn path_edges(path: u8) -> [String; 2] {
    let (origin, destination, _) = movement(path);
    [format!("{origin}2{CENTRE}"), format!("{CENTRE}2{destination}")]
}

/// A path id as a traffic engineer names the movement: the arm it comes from, the arm it leaves by (`S`, `E`,
/// `N`, `W`) and the turn (`right`, `straight`, `left`).
pub fn movement(path: u8) -> (char, char, &'static str) {
    let approach = usize::from(path / 3) % 4;
    let turn = usize::from(path % 3);
    (ARMS[approach], ARMS[(approach + 1 + turn) % 4], ["right", "straight", "left"][turn])
}

/// Writes the route file and the configuration (and, for a junction control other than priority, the network)
/// of `spec` and `seed` into `out_dir`, creating it. Every file is written atomically; the same spec and seed
/// give the same bytes (the configuration names the committed network by its absolute path, the other files by
/// name, relative to `out_dir`).
pub fn write(spec: &ScenarioSpec, seed: u64, out_dir: &Path) -> Result<ScenarioFiles, String> {
    let vehicles = plan(spec, seed)?;
    let name = spec.scenario.name();
    std::fs::create_dir_all(out_dir).map_err(|e| format!("{}: {e}", out_dir.display()))?;
    let sumo_seed = sumo_seed(seed);

    let (net, net_value) = match spec.junction {
        JunctionControl::Priority => {
            let committed = spec.scenario.net(&spec.scenarios_dir);
            let absolute = std::fs::canonicalize(&committed).map_err(|e| format!("{}: {e}", committed.display()))?;
            let value = absolute.to_string_lossy().into_owned();
            (absolute, value)
        }
        control => {
            let file = format!("{name}.{}.net.xml", control.name());
            let net = out_dir.join(&file);
            build_net(spec, control, out_dir, &net)?;
            (net, file)
        }
    };

    let routes_file = format!("{name}.rou.xml");
    let routes = out_dir.join(&routes_file);
    let config = out_dir.join(format!("{name}.sumocfg"));
    let provenance = provenance(spec, seed, sumo_seed);
    write_file(&routes, routes_xml(spec, &vehicles, &provenance).as_bytes())?;
    write_file(&config, config_xml(spec, &net_value, &routes_file, sumo_seed, &provenance).as_bytes())?;
    Ok(ScenarioFiles {
        dir: out_dir.to_path_buf(),
        config,
        routes,
        net,
        tripinfo: out_dir.join(TRIPINFO_FILE),
        collisions: out_dir.join(COLLISIONS_FILE),
        statistics: out_dir.join(STATISTICS_FILE),
        sumo_seed,
        end_s: spec.duration_s(),
        vehicles,
    })
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), String> {
    rsu_runtime::onnx::write_atomically(path, bytes).map_err(|e| format!("{}: {e}", path.display()))
}

/// Builds the scenario's network with the centre node's type replaced into `net`; the modified node file is
/// left beside it.
fn build_net(spec: &ScenarioSpec, control: JunctionControl, out_dir: &Path, net: &Path) -> Result<(), String> {
    let nodes_in = spec.scenario.nodes(&spec.scenarios_dir);
    let text = std::fs::read_to_string(&nodes_in).map_err(|e| format!("{}: {e}", nodes_in.display()))?;
    let modified = with_centre_type(&text, control).map_err(|e| format!("{}: {e}", nodes_in.display()))?;
    let nodes = out_dir.join(format!("{}.{}.nod.xml", spec.scenario.name(), control.name()));
    write_file(&nodes, modified.as_bytes())?;
    let netconvert = sumo_map::locate_netconvert().map_err(|e| e.to_string())?;
    sumo_map::run_netconvert(&netconvert, &nodes, &spec.scenario.edges(&spec.scenarios_dir), net)
        .map_err(|e| e.to_string())
}

/// The node file with the centre node's `type` (and `tlType`) set for `control`; everything else unchanged.
pub fn with_centre_type(nodes_xml: &str, control: JunctionControl) -> Result<String, String> {
    let doc = roxmltree::Document::parse(nodes_xml).map_err(|e| format!("not well-formed XML: {e}"))?;
    let centre = doc
        .descendants()
        .find(|n| n.has_tag_name("node") && n.attribute("id") == Some(CENTRE))
        .ok_or_else(|| format!("no <node id=\"{CENTRE}\">"))?;
    if centre.attribute("tlType").is_some() {
        return Err(format!("node {CENTRE} already has a tlType"));
    }
    let range = centre.range();
    let element = &nodes_xml[range.clone()];
    let (kind, tl_type) = control.node_attributes();
    let mut replacement = format!(" type=\"{kind}\"");
    if let Some(tl) = tl_type {
        write!(replacement, " tlType=\"{tl}\"").expect("writing to a String");
    }
    let new_element = match centre.attribute("type") {
        Some(old) => {
            let pattern = format!(" type=\"{old}\"");
            if element.matches(&pattern).count() != 1 {
                return Err(format!("cannot find {pattern} exactly once in {element}"));
            }
            element.replacen(&pattern, &replacement, 1)
        }
        None => {
            let end = element.trim_end_matches("/>").trim_end_matches('>').trim_end().len();
            format!("{}{replacement}{}", &element[..end], &element[end..])
        }
    };
    Ok(format!("{}{new_element}{}", &nodes_xml[..range.start], &nodes_xml[range.end..]))
}

/// Shortest round-trip decimal of a number (Rust's `Display`, stable across platforms).
fn num(x: f64) -> String {
    format!("{x}")
}

/// A step count as seconds with one decimal, by integer arithmetic.
fn step_time(steps: u32) -> String {
    format!("{}.{}", steps / STEPS_PER_SECOND, steps % STEPS_PER_SECOND)
}

/// One line describing what generated the files; `--` cannot appear in an XML comment.
fn provenance(spec: &ScenarioSpec, seed: u64, sumo_seed: u32) -> String {
    let demand = match &spec.demand {
        Demand::Poisson(p) => format!(
            "Poisson {} veh/h x {} ({:?}), electric share {}, departSpeed {}",
            num(p.vehicles_per_hour),
            num(p.scale),
            p.form,
            num(p.electric_share),
            p.depart_speed.attribute()
        ),
        Demand::Episode(e) => format!("episode: 4 vehicles at rest, {} electric", e.electric),
    };
    let text = format!(
        "generated by sim-harness scenario: {}, junction {}, {demand}, petrol {}, {} steps of {} s, seed {seed}, \
         SUMO seed {sumo_seed}",
        spec.scenario.name(),
        spec.junction.name(),
        spec.petrol_emission_class,
        spec.horizon_steps,
        num(STEP_LENGTH_S),
    );
    escape(&text).replace("--", "- -")
}

fn routes_xml(spec: &ScenarioSpec, vehicles: &[PlannedVehicle], provenance: &str) -> String {
    let v = &spec.vehicle;
    let mut out = String::new();
    let w = &mut out;
    let common = format!(
        "vClass=\"passenger\" length=\"{}\" minGap=\"{}\" accel=\"{}\" decel=\"{}\" emergencyDecel=\"{}\" \
         sigma=\"{}\" tau=\"{}\" maxSpeed=\"{}\" speedFactor=\"1\" speedDev=\"0\"",
        num(v.length_m),
        num(v.min_gap_m),
        num(v.accel),
        num(v.decel),
        num(v.emergency_decel),
        num(v.sigma),
        num(v.tau_s),
        num(v.max_speed),
    );
    // Writing to a String cannot fail.
    let _ = writeln!(w, "<?xml version=\"1.0\" encoding=\"UTF-8\"?>");
    let _ = writeln!(w, "<!-- {provenance} -->");
    let _ = writeln!(
        w,
        "<routes xmlns:xsi=\"http://www.w3.org/2001/XMLSchema-instance\" \
         xsi:noNamespaceSchemaLocation=\"http://sumo.dlr.de/xsd/routes_file.xsd\">"
    );
    let _ = writeln!(
        w,
        "    <vType id=\"{}\" {common} emissionClass=\"{}\"/>",
        Powertrain::Petrol.type_id(),
        escape(&spec.petrol_emission_class)
    );
    let _ = writeln!(
        w,
        "    <vType id=\"{}\" {common} emissionClass=\"{ELECTRIC_CLASS}\" mass=\"{}\">",
        Powertrain::Electric.type_id(),
        num(v.electric_mass_kg)
    );
    let _ = writeln!(w, "        <param key=\"has.battery.device\" value=\"true\"/>");
    let _ = writeln!(w, "        <param key=\"device.battery.capacity\" value=\"{}\"/>", num(v.battery_capacity_wh));
    let _ = writeln!(w, "        <param key=\"device.battery.chargeLevel\" value=\"{}\"/>", num(v.battery_charge_wh));
    let _ = writeln!(w, "    </vType>");
    for path in 0..MOVEMENTS {
        let [from, to] = path_edges(path);
        let _ = writeln!(w, "    <route id=\"r{path}\" edges=\"{from} {to}\"/>");
    }
    match &spec.demand {
        Demand::Poisson(p) if p.form == PoissonForm::SumoFlows => {
            let share = p.electric_share;
            let _ = writeln!(
                w,
                "    <vTypeDistribution id=\"mix\" vTypes=\"{} {}\" probabilities=\"{} {}\"/>",
                Powertrain::Petrol.type_id(),
                Powertrain::Electric.type_id(),
                num(1.0 - share),
                num(share)
            );
            for path in 0..MOVEMENTS {
                let _ = writeln!(
                    w,
                    "    <flow id=\"f{path}\" type=\"mix\" route=\"r{path}\" begin=\"0.0\" end=\"{}\" \
                     period=\"exp({})\" departSpeed=\"{}\"/>",
                    step_time(spec.horizon_steps),
                    num(p.rate_per_movement()),
                    p.depart_speed.attribute()
                );
            }
        }
        Demand::Poisson(_) | Demand::Episode(_) => {
            // The two listed forms differ only in how a vehicle enters: at the configured speed, or standing at
            // the start of its lane (the reference's episodes).
            let entry = match &spec.demand {
                Demand::Poisson(p) => format!("departSpeed=\"{}\"", p.depart_speed.attribute()),
                _ => "departPos=\"0\" departSpeed=\"0\"".to_string(),
            };
            for v in vehicles {
                let _ = writeln!(
                    w,
                    "    <vehicle id=\"{}\" type=\"{}\" route=\"r{}\" depart=\"{}\" {entry}/>",
                    v.id,
                    v.powertrain.type_id(),
                    v.path,
                    step_time(v.depart_step)
                );
            }
        }
    }
    let _ = writeln!(w, "</routes>");
    out
}

fn config_xml(spec: &ScenarioSpec, net: &str, routes: &str, sumo_seed: u32, provenance: &str) -> String {
    let mut out = String::new();
    let w = &mut out;
    let option = |w: &mut String, name: &str, value: &str| {
        let _ = writeln!(w, "        <{name} value=\"{}\"/>", escape(value));
    };
    let _ = writeln!(w, "<?xml version=\"1.0\" encoding=\"UTF-8\"?>");
    let _ = writeln!(w, "<!-- {provenance} -->");
    let _ = writeln!(
        w,
        "<configuration xmlns:xsi=\"http://www.w3.org/2001/XMLSchema-instance\" \
         xsi:noNamespaceSchemaLocation=\"http://sumo.dlr.de/xsd/sumoConfiguration.xsd\">"
    );
    let _ = writeln!(w, "    <input>");
    option(w, "net-file", net);
    option(w, "route-files", routes);
    let _ = writeln!(w, "    </input>");
    let _ = writeln!(w, "    <output>");
    option(w, "tripinfo-output", TRIPINFO_FILE);
    option(w, "collision-output", COLLISIONS_FILE);
    option(w, "statistic-output", STATISTICS_FILE);
    let _ = writeln!(w, "    </output>");
    let _ = writeln!(w, "    <time>");
    option(w, "begin", "0.0");
    option(w, "end", &step_time(spec.horizon_steps));
    option(w, "step-length", &num(STEP_LENGTH_S));
    let _ = writeln!(w, "    </time>");
    let _ = writeln!(w, "    <processing>");
    option(w, "step-method.ballistic", "true");
    option(w, "collision.check-junctions", "true");
    option(w, "collision.mingap-factor", "0");
    option(w, "collision.action", spec.collision_action.name());
    option(w, "time-to-teleport", "-1");
    let _ = writeln!(w, "    </processing>");
    let _ = writeln!(w, "    <report>");
    option(w, "no-step-log", "true");
    let _ = writeln!(w, "    </report>");
    let _ = writeln!(w, "    <emissions>");
    option(w, "device.emissions.probability", "1");
    let _ = writeln!(w, "    </emissions>");
    let _ = writeln!(w, "    <random_number>");
    option(w, "seed", &sumo_seed.to_string());
    let _ = writeln!(w, "    </random_number>");
    let _ = writeln!(w, "</configuration>");
    out
}

/// A command that runs `sumo` without TraCI (baselines, checks), found as the closed loop finds it
/// ([`sumo_traci::locate_sumo`]), with `SUMO_HOME` set when the environment lacks it.
pub fn sumo_command() -> Result<std::process::Command, String> {
    let binary = sumo_traci::locate_sumo(false).map_err(|e| e.to_string())?;
    let mut command = std::process::Command::new(&binary.program);
    if std::env::var_os("SUMO_HOME").is_none()
        && let Some(home) = &binary.home
    {
        command.env("SUMO_HOME", home);
    }
    Ok(command)
}

/// One `<tripinfo>` record.
#[derive(Clone, Debug, PartialEq)]
pub struct TripInfo {
    /// Vehicle id.
    pub id: String,
    /// Vehicle type id.
    pub vtype: String,
    /// Actual departure (insertion), s.
    pub depart_s: f64,
    /// Insertion delay behind the planned departure, s.
    pub depart_delay_s: f64,
    /// Lane the vehicle was inserted on.
    pub depart_lane: String,
    /// Position at insertion, m.
    pub depart_pos_m: f64,
    /// Speed at insertion, m/s.
    pub depart_speed: f64,
    /// Arrival, s (−1 for an unfinished trip).
    pub arrival_s: f64,
    /// Arrival minus actual departure, s.
    pub duration_s: f64,
    /// Distance driven, m.
    pub route_length_m: f64,
    /// Time spent below 0.1 m/s, s.
    pub waiting_time_s: f64,
    /// Time lost against driving at the desired speed, s.
    pub time_loss_s: f64,
    /// Why the vehicle left early (`collision` when removed after one), empty for a normal arrival.
    pub vaporized: String,
    /// Trip CO2, mg (with the emissions device).
    pub co2_mg: Option<f64>,
    /// Trip electricity, Wh (with the emissions device).
    pub electricity_wh: Option<f64>,
}

impl TripInfo {
    /// The powertrain, from the type id.
    pub fn powertrain(&self) -> Option<Powertrain> {
        Powertrain::from_type_id(&self.vtype)
    }

    /// Planned departure, s.
    pub fn planned_depart_s(&self) -> f64 {
        self.depart_s - self.depart_delay_s
    }

    /// Travel time from the planned departure, s (includes waiting for insertion).
    pub fn travel_time_s(&self) -> f64 {
        self.arrival_s - self.planned_depart_s()
    }

    /// Whether the vehicle reached the end of its route (not removed, not unfinished).
    pub fn arrived(&self) -> bool {
        self.vaporized.is_empty() && self.arrival_s >= 0.0
    }
}

/// Reads a tripinfo output.
pub fn read_tripinfos(path: &Path) -> Result<Vec<TripInfo>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let doc = roxmltree::Document::parse(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let err = |m: String| format!("{}: {m}", path.display());
    let mut trips = Vec::new();
    for node in doc.root_element().children().filter(|n| n.has_tag_name("tripinfo")) {
        let s = |name: &str| node.attribute(name).map(str::to_string).ok_or_else(|| err(format!("no {name}")));
        let f = |name: &str| -> Result<f64, String> {
            let text = node.attribute(name).ok_or_else(|| err(format!("tripinfo without {name}")))?;
            text.parse().map_err(|_| err(format!("{name}={text:?} is not a number")))
        };
        let emissions = node.children().find(|n| n.has_tag_name("emissions"));
        let emission = |name: &str| emissions.and_then(|e| e.attribute(name)).and_then(|v| v.parse().ok());
        trips.push(TripInfo {
            id: s("id")?,
            vtype: s("vType")?,
            depart_s: f("depart")?,
            depart_delay_s: f("departDelay")?,
            depart_lane: s("departLane")?,
            depart_pos_m: f("departPos")?,
            depart_speed: f("departSpeed")?,
            arrival_s: f("arrival")?,
            duration_s: f("duration")?,
            route_length_m: f("routeLength")?,
            waiting_time_s: f("waitingTime")?,
            time_loss_s: f("timeLoss")?,
            vaporized: node.attribute("vaporized").unwrap_or("").to_string(),
            co2_mg: emission("CO2_abs"),
            electricity_wh: emission("electricity_abs"),
        });
    }
    Ok(trips)
}

/// One `<collision>` record of a collision output.
#[derive(Clone, Debug, PartialEq)]
pub struct Collision {
    /// Time, s.
    pub time_s: f64,
    /// `collision` (same lane) or `junction`.
    pub kind: String,
    /// Lane where it happened.
    pub lane: String,
    /// The vehicle that hit.
    pub collider: String,
    /// The vehicle that was hit.
    pub victim: String,
}

/// Reads a collision output.
pub fn read_collisions(path: &Path) -> Result<Vec<Collision>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let doc = roxmltree::Document::parse(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let a = |n: &roxmltree::Node<'_, '_>, name: &str| n.attribute(name).unwrap_or("").to_string();
    Ok(doc
        .root_element()
        .children()
        .filter(|n| n.has_tag_name("collision"))
        .map(|n| Collision {
            time_s: n.attribute("time").and_then(|t| t.parse().ok()).unwrap_or(f64::NAN),
            kind: a(&n, "type"),
            lane: a(&n, "lane"),
            collider: a(&n, "collider"),
            victim: a(&n, "victim"),
        })
        .collect())
}

/// SUMO's end-of-run statistics (`--statistic-output`), the counts of served demand.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SumoStatistics {
    /// Vehicles inserted into the network.
    pub inserted: usize,
    /// Vehicles still in the network at the end.
    pub running: usize,
    /// Vehicles due to depart that SUMO could not insert yet.
    pub waiting: usize,
}

/// Reads a statistic output.
pub fn read_statistics(path: &Path) -> Result<SumoStatistics, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let doc = roxmltree::Document::parse(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let vehicles = doc
        .root_element()
        .children()
        .find(|n| n.has_tag_name("vehicles"))
        .ok_or_else(|| format!("{}: no <vehicles> element", path.display()))?;
    let count = |name: &str| -> Result<usize, String> {
        let text = vehicles.attribute(name).ok_or_else(|| format!("{}: <vehicles> without {name}", path.display()))?;
        text.parse().map_err(|_| format!("{}: {name}={text:?} is not a count", path.display()))
    };
    Ok(SumoStatistics { inserted: count("inserted")?, running: count("running")?, waiting: count("waiting")? })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_statistic_output_reads_as_its_counts_and_a_bad_one_says_what_is_wrong() {
        let dir = std::env::temp_dir().join(format!("rsu-statistics-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(STATISTICS_FILE);
        let write =
            |vehicles: &str| std::fs::write(&path, format!("<statistics><vehicles {vehicles}/></statistics>")).unwrap();
        write(r#"loaded="9" inserted="7" running="2" waiting="2""#);
        assert_eq!(read_statistics(&path).unwrap(), SumoStatistics { inserted: 7, running: 2, waiting: 2 });
        write(r#"loaded="9" inserted="x" running="0" waiting="0""#);
        assert!(read_statistics(&path).unwrap_err().contains("inserted=\"x\" is not a count"));
        write(r#"loaded="9" running="0" waiting="0""#);
        assert!(read_statistics(&path).unwrap_err().contains("without inserted"));
        std::fs::write(&path, "<statistics/>").unwrap();
        assert!(read_statistics(&path).unwrap_err().contains("no <vehicles> element"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn below_is_in_range_and_covers_it() {
        let mut r = rng(1, 0);
        let mut seen = [0u32; 3];
        for _ in 0..3000 {
            seen[below(&mut r, 3) as usize] += 1;
        }
        assert!(seen.iter().all(|&n| (900..1100).contains(&n)), "{seen:?}");
    }

    #[test]
    fn exponential_has_the_right_mean() {
        let mut r = rng(2, 0);
        let mean = (0..20_000).map(|_| exponential(&mut r, 0.5)).sum::<f64>() / 20_000.0;
        assert!((mean - 2.0).abs() < 0.06, "{mean}");
    }

    #[test]
    fn step_times_are_exact() {
        assert_eq!(step_time(0), "0.0");
        assert_eq!(step_time(1), "0.1");
        assert_eq!(step_time(36000), "3600.0");
        assert_eq!(step_time(12345), "1234.5");
    }

    #[test]
    fn centre_type_is_replaced_only_on_the_centre() {
        let xml = "<nodes>\n  <node id=\"C\" x=\"0\" y=\"0\" type=\"priority\" radius=\"7.44\"/>\n  \
                   <node id=\"S\" x=\"0\" y=\"-1\" type=\"priority\"/>\n</nodes>\n";
        let out = with_centre_type(xml, JunctionControl::TrafficLightActuated).unwrap();
        assert_eq!(
            out,
            "<nodes>\n  <node id=\"C\" x=\"0\" y=\"0\" type=\"traffic_light\" tlType=\"actuated\" radius=\"7.44\"/>\n  \
             <node id=\"S\" x=\"0\" y=\"-1\" type=\"priority\"/>\n</nodes>\n"
        );
        let untyped = "<nodes><node id=\"C\" x=\"0\" y=\"0\"/></nodes>";
        assert_eq!(
            with_centre_type(untyped, JunctionControl::AllwayStop).unwrap(),
            "<nodes><node id=\"C\" x=\"0\" y=\"0\" type=\"allway_stop\"/></nodes>"
        );
        assert!(with_centre_type("<nodes/>", JunctionControl::AllwayStop).is_err());
    }

    #[test]
    fn path_edges_follow_the_map_numbering() {
        assert_eq!(path_edges(0), ["S2C", "C2E"]);
        assert_eq!(path_edges(1), ["S2C", "C2N"]);
        assert_eq!(path_edges(2), ["S2C", "C2W"]);
        assert_eq!(path_edges(3), ["E2C", "C2N"]);
        assert_eq!(path_edges(11), ["W2C", "C2N"]);
        assert_eq!(movement(0), ('S', 'E', "right"));
        assert_eq!(movement(4), ('E', 'W', "straight"));
        assert_eq!(movement(11), ('W', 'N', "left"));
    }
}
