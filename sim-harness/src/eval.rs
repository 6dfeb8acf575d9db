//! Policy evaluation over an ω sweep (the paper's Sec. 4.3, the reference's §13): every (ω, episode) job in
//! real SUMO through [`closed_loop::run`], on worker threads; per-ω metrics, Pareto fronts under two objective
//! definitions, hypervolumes, K-means clusters of the front, the Δ_F trend over the Pareto policies and the
//! Spearman ρ of speed and CO₂ with ω. Written atomically to `out_dir/report.json`, `per_omega.csv` and
//! `front.csv`; each finished job is kept in `out_dir/jobs/<job>.json`, so a rerun resumes.
//!
//! Objective definitions (both maximised):
//! - **paper**: x = mean speed over vehicle-steps (m/s), y = − mean CO₂ rate over **petrol** vehicle-steps (g/s),
//!   the same petrol-only mean as `R_env`. Hypervolume reference point (0, −51.5 g/s), the physical point of the
//!   reference's (0, −1.03) in 50 g/s units.
//! - **reference** (§13.1): over the steps with vehicles, x = mean of the step's mean speed (m/s), y = − mean of the
//!   step's all-vehicle mean CO₂ rate (mg/s) / 50 000; hypervolume reference point (0, −1.03).
//!
//! Means of the reward terms are over the steps with at least one vehicle (an empty network scores 0 anyway, and
//! the reference records statistics only while vehicles exist). `Δ_F` is per trip over all trips of an ω
//! (all its episodes pooled): mean petrol travel time minus mean electric travel time.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use rsu_runtime::graph::{E_MAX, N_MAX};
use rsu_runtime::model::Policy;
use rsu_runtime::onnx::write_atomically;
use serde::{Deserialize, Serialize};

use crate::closed_loop::{self, Coupling, LoopConfig, RunResult};
use crate::metrics::{ServedDemand, TripMetrics};
use crate::pareto::{self, Clustering, LinearFit, Point};
use crate::scenario::{self, ScenarioSpec};
use crate::sumo_map;
use crate::table::{csv, write_output};

/// Version of `report.json`'s layout.
pub const REPORT_VERSION: u32 = 1;
/// Version of the job files' layout (a file of another version is rerun).
pub const JOB_VERSION: u32 = 1;
/// The reference's CO₂ scale, mg/s.
pub const REFERENCE_CO2_SCALE_MG_S: f64 = 50_000.0;
/// Hypervolume reference point of the reference definition.
pub const REFERENCE_HV_POINT: Point = (0.0, -1.03);
/// Hypervolume reference point of the paper definition (m/s, g/s): the same physical point.
pub const PAPER_HV_POINT: Point = (0.0, -1.03 * REFERENCE_CO2_SCALE_MG_S / 1000.0);
/// Seed of the K-means++ initialisation.
pub const KMEANS_SEED: u64 = 42;
/// Step length of the closed loop, s.
const DT_S: f64 = scenario::STEP_LENGTH_S;

/// Which scenario to evaluate on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EvalScenario {
    /// Continuous Poisson demand, one run of `duration_s` per ω.
    Paper,
    /// The reference's 4-vehicle episodes, `episodes` per ω.
    Reference,
}

/// What to evaluate.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EvalConfig {
    /// Scenario.
    pub scenario: EvalScenario,
    /// Number of ω values, `linspace(0, 1, omegas)`.
    pub omegas: usize,
    /// Episodes per ω (reference scenario; the paper scenario runs one per ω).
    pub episodes: usize,
    /// Simulated seconds per run (paper scenario).
    pub duration_s: f64,
    /// Total Poisson demand of the paper scenario, veh/h (a report without the field reads as the paper's 1200).
    #[serde(default = "paper_demand")]
    pub demand_veh_h: f64,
    /// Experiment seed (the same demand for every ω).
    pub seed: u64,
    /// Label of the inference backend (recorded, and part of a job's identity).
    pub backend: String,
    /// Label of the model (recorded, and part of a job's identity).
    pub model: String,
    /// The model's `rsu.source` metadata (`seeded-init`, `train:<scenario>:seed<S>:step<N>`, …), recorded so
    /// that a report says what it evaluated (`None` without the key, and in reports that do not record it).
    #[serde(default)]
    pub model_source: Option<String>,
    /// The harness that ran the sweep ([`crate::harness_version`]; `None` in reports that do not record it).
    #[serde(default)]
    pub harness: Option<String>,
    /// Safety shield on.
    pub shield: bool,
    /// Worker threads.
    pub jobs: usize,
    /// Output folder.
    pub out_dir: PathBuf,
    /// Keep each job's SUMO files.
    pub keep: bool,
    /// Run each job in sumo-gui for a person to watch: one job at a time (one window), and finished jobs are
    /// rerun rather than reused, since there would be nothing to watch. A report without the field reads as off.
    #[serde(default)]
    pub gui: bool,
    /// How the jobs talk to SUMO. With libsumo (SUMO in this process: ~10 ms to start a simulation where a
    /// TraCI child takes ~200 ms) the jobs run one at a time, SUMO's state being one per process. The traffic
    /// is the same either way, so it is not part of a job's key. A report without the field reads as TraCI.
    #[serde(default)]
    pub coupling: Coupling,
}

/// The paper's demand, veh/h: what files written before `demand_veh_h` existed ran.
fn paper_demand() -> f64 {
    scenario::PAPER_VEHICLES_PER_HOUR
}

impl EvalConfig {
    /// The ω values.
    pub fn omega_values(&self) -> Vec<f32> {
        match self.omegas {
            0 => Vec::new(),
            1 => vec![0.0],
            n => (0..n).map(|i| i as f32 / (n - 1) as f32).collect(),
        }
    }

    /// Worker threads actually used: one under `gui`, so that one sumo-gui window is open at a time, and one on
    /// libsumo, which holds one simulation per process.
    pub fn workers(&self) -> usize {
        if self.gui || self.coupling == Coupling::Libsumo { 1 } else { self.jobs }
    }

    /// Episodes per ω actually run.
    pub fn episodes_per_omega(&self) -> usize {
        match self.scenario {
            EvalScenario::Paper => 1,
            EvalScenario::Reference => self.episodes,
        }
    }

    /// The scenario spec.
    pub fn spec(&self) -> ScenarioSpec {
        match self.scenario {
            EvalScenario::Paper => ScenarioSpec::paper_with(self.duration_s, self.demand_veh_h),
            EvalScenario::Reference => ScenarioSpec::reference(),
        }
    }

    /// Seed of an episode.
    pub fn episode_seed(&self, episode: usize) -> u64 {
        match self.scenario {
            EvalScenario::Paper => self.seed,
            EvalScenario::Reference => scenario::episode_seed(self.seed, episode as u64),
        }
    }

    fn validate(&self) -> Result<(), String> {
        if self.omegas == 0 {
            return Err("at least one ω is needed".into());
        }
        if self.episodes_per_omega() == 0 {
            return Err("at least one episode per ω is needed".into());
        }
        if self.scenario == EvalScenario::Paper && !(self.duration_s.is_finite() && self.duration_s > 0.0) {
            return Err(format!("duration must be a positive number of seconds, got {}", self.duration_s));
        }
        if !(self.demand_veh_h.is_finite() && self.demand_veh_h > 0.0) {
            return Err(format!("demand must be a positive number of vehicles per hour, got {}", self.demand_veh_h));
        }
        if self.jobs == 0 {
            return Err("at least one worker is needed".into());
        }
        Ok(())
    }
}

/// What identifies a job's result: a job file is reused only when all of it matches.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobKey {
    /// Layout version.
    pub version: u32,
    /// Scenario.
    pub scenario: EvalScenario,
    /// ω.
    pub omega: f32,
    /// Episode index.
    pub episode: usize,
    /// Seed the episode ran with.
    pub seed: u64,
    /// Simulated steps.
    pub horizon_steps: u32,
    /// Total demand, veh/h (a job file without the field reads as the paper's 1200).
    #[serde(default = "paper_demand")]
    pub demand_veh_h: f64,
    /// Shield.
    pub shield: bool,
    /// Backend label.
    pub backend: String,
    /// Model label.
    pub model: String,
    /// Fingerprint of the harness's and the runtime's code and scenario files ([`CODE_FINGERPRINT`]): a job
    /// run by other code (another shield, say) is rerun. A job file without the field is never reused.
    #[serde(default)]
    pub code: String,
}

/// Fingerprint of the code that built this binary (see `build.rs`).
pub const CODE_FINGERPRINT: &str = env!("SIM_HARNESS_CODE_FINGERPRINT");

/// One finished trip, as the evaluation keeps it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TripSummary {
    /// Petrol (true) or electric.
    pub petrol: bool,
    /// Travel time from planned departure, s.
    pub travel_time_s: f64,
    /// Route length over travel time, m/s (NaN-free: `None` without a known route length).
    pub mean_speed_mps: Option<f64>,
    /// CO₂ over the trip, g.
    pub co2_g: f64,
}

/// Sums of one job, enough to pool jobs into per-ω means.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobResult {
    /// Identity.
    pub key: JobKey,
    /// Steps simulated.
    pub steps: usize,
    /// Steps with at least one vehicle.
    pub steps_with_vehicles: usize,
    /// Vehicle-steps.
    pub vehicle_steps: usize,
    /// Σ speed over vehicle-steps, m/s.
    pub speed_sum: f64,
    /// Petrol vehicle-steps.
    pub petrol_vehicle_steps: usize,
    /// CO₂ of petrol vehicles, mg.
    pub petrol_co2_mg: f64,
    /// Σ over steps with vehicles of the step's mean speed, m/s.
    pub step_mean_speed_sum: f64,
    /// Σ over steps with vehicles of the step's all-vehicle mean CO₂ rate, mg/s.
    pub step_mean_co2_mg_s_sum: f64,
    /// Σ over steps with vehicles of `R_eff`, `R_env`, `R_saf`, `R_ω`.
    pub reward_sums: [f64; 4],
    /// Collision events.
    pub collisions: usize,
    /// Steps with a collision.
    pub crash_steps: usize,
    /// When the run stalled ([`closed_loop::STALL_AFTER_S`]), s. (`None` also in a job file that does not
    /// record stalls.)
    #[serde(default)]
    pub stalled_at_s: Option<f64>,
    /// Finished trips.
    pub trips: Vec<TripSummary>,
    /// Served against offered demand. (All zero in a job file that does not record it.)
    #[serde(default)]
    pub served: ServedDemand,
    /// Wall time of the closed loop, s.
    pub wall_s: f64,
}

impl JobResult {
    /// Summarises a run. `route_length` gives a vehicle's route length, m.
    pub fn from_run(key: JobKey, r: &RunResult, route_length: impl Fn(&str) -> Option<f64>) -> Self {
        let mut j = JobResult {
            key,
            steps: r.steps,
            steps_with_vehicles: 0,
            vehicle_steps: 0,
            speed_sum: 0.0,
            petrol_vehicle_steps: 0,
            petrol_co2_mg: 0.0,
            step_mean_speed_sum: 0.0,
            step_mean_co2_mg_s_sum: 0.0,
            reward_sums: [0.0; 4],
            collisions: r.collisions,
            crash_steps: r.step_records.iter().filter(|s| s.collisions > 0).count(),
            stalled_at_s: r.stalled_at_s,
            trips: Vec::new(),
            served: r.served,
            wall_s: r.wall_s,
        };
        for s in r.step_records.iter().filter(|s| s.vehicles > 0) {
            j.steps_with_vehicles += 1;
            j.vehicle_steps += s.vehicles;
            j.speed_sum += s.mean_speed_mps * s.vehicles as f64;
            j.petrol_vehicle_steps += s.petrol_vehicles;
            j.petrol_co2_mg += s.petrol_co2_mg;
            j.step_mean_speed_sum += s.mean_speed_mps;
            j.step_mean_co2_mg_s_sum += s.co2_mg / DT_S / s.vehicles as f64;
            for (sum, v) in j.reward_sums.iter_mut().zip([
                s.reward.efficiency,
                s.reward.environment,
                s.reward.safety,
                s.reward_omega,
            ]) {
                *sum += v;
            }
        }
        j.trips = r
            .trips
            .iter()
            .map(|t| {
                let tt = t.travel_time_s();
                TripSummary {
                    petrol: t.petrol,
                    travel_time_s: tt,
                    mean_speed_mps: route_length(&t.vehicle).filter(|_| tt > 0.0).map(|len| len / tt),
                    co2_g: t.co2_mg / 1000.0,
                }
            })
            .collect();
        j
    }
}

/// Per-ω results (all episodes of the ω pooled).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OmegaRecord {
    /// Index in the sweep.
    pub index: usize,
    /// ω.
    pub omega: f32,
    /// Episodes pooled.
    pub episodes: usize,
    /// Mean speed over vehicle-steps, m/s.
    pub mean_speed_mps: Option<f64>,
    /// Mean CO₂ rate over petrol vehicle-steps, g/s (the paper's emission objective).
    pub mean_petrol_co2_g_s: Option<f64>,
    /// Reference definition: mean over steps with vehicles of the step's mean speed, m/s.
    pub ref_mean_speed_mps: Option<f64>,
    /// Reference definition: mean over steps with vehicles of the step's all-vehicle mean CO₂ rate, mg/s.
    pub ref_mean_co2_mg_s: Option<f64>,
    /// Mean `R_eff` over steps with vehicles.
    pub mean_r_eff: Option<f64>,
    /// Mean `R_env`.
    pub mean_r_env: Option<f64>,
    /// Mean `R_saf`.
    pub mean_r_saf: Option<f64>,
    /// Mean `R_ω`.
    pub mean_r_omega: Option<f64>,
    /// Collision events.
    pub collisions: usize,
    /// Steps with a collision.
    pub crash_steps: usize,
    /// Collision events per 1000 episodes.
    pub crashes_per_1000_episodes: f64,
    /// Episodes that stalled: vehicles in the network and no trip finished for
    /// [`closed_loop::STALL_AFTER_S`] (a gridlock). (0 also in a report that does not record stalls.)
    #[serde(default)]
    pub stalled_episodes: usize,
    /// Finished trips.
    pub trips: usize,
    /// Served against offered demand, the episodes pooled. (All zero in a report that does not record it.)
    #[serde(default)]
    pub served: ServedDemand,
    /// Completed trips over offered vehicles (`None` when none was offered or the report does not record it).
    #[serde(default)]
    pub served_fraction: Option<f64>,
    /// Mean wait of the vehicles still queued to enter at the end, s (`None` when none waits).
    #[serde(default)]
    pub mean_waiting_delay_s: Option<f64>,
    /// Petrol trips.
    pub petrol_trips: usize,
    /// Electric trips.
    pub electric_trips: usize,
    /// Mean travel time, s.
    pub mean_travel_time_s: Option<f64>,
    /// Mean CO₂ per petrol trip, g.
    pub co2_per_petrol_trip_g: Option<f64>,
    /// `Δ_F`, s (per trip).
    pub fairness_gap_s: Option<f64>,
    /// Per-trip mean speed (route length / travel time), m/s, for boxplots.
    pub trip_mean_speeds_mps: Vec<f64>,
    /// Per-trip CO₂, g (petrol trips; electric ones emit 0), for boxplots.
    pub trip_co2_g: Vec<f64>,
    /// Paper objective point (speed, −petrol CO₂ g/s).
    pub paper_point: Option<Point>,
    /// Reference objective point (speed, −CO₂ mg/s / 50 000).
    pub reference_point: Option<Point>,
}

fn ratio(num: f64, den: usize) -> Option<f64> {
    (den > 0).then(|| num / den as f64)
}

impl OmegaRecord {
    /// Pools the jobs of one ω.
    pub fn pool(index: usize, omega: f32, jobs: &[&JobResult]) -> Self {
        let sum = |f: fn(&JobResult) -> f64| jobs.iter().map(|j| f(j)).sum::<f64>();
        let count = |f: fn(&JobResult) -> usize| jobs.iter().map(|j| f(j)).sum::<usize>();
        let steps = count(|j| j.steps_with_vehicles);
        let trips: Vec<&TripSummary> = jobs.iter().flat_map(|j| j.trips.iter()).collect();
        let per_trip = TripMetrics::of(trips.iter().map(|t| (t.petrol, t.travel_time_s, t.co2_g)));
        let mean_speed_mps = ratio(sum(|j| j.speed_sum), count(|j| j.vehicle_steps));
        let mean_petrol_co2_g_s = ratio(sum(|j| j.petrol_co2_mg) / 1000.0 / DT_S, count(|j| j.petrol_vehicle_steps));
        let ref_mean_speed_mps = ratio(sum(|j| j.step_mean_speed_sum), steps);
        let ref_mean_co2_mg_s = ratio(sum(|j| j.step_mean_co2_mg_s_sum), steps);
        let reward = |k: usize| ratio(jobs.iter().map(|j| j.reward_sums[k]).sum::<f64>(), steps);
        let collisions = count(|j| j.collisions);
        let served: ServedDemand = jobs.iter().map(|j| j.served).sum();
        OmegaRecord {
            index,
            omega,
            episodes: jobs.len(),
            mean_speed_mps,
            mean_petrol_co2_g_s,
            ref_mean_speed_mps,
            ref_mean_co2_mg_s,
            mean_r_eff: reward(0),
            mean_r_env: reward(1),
            mean_r_saf: reward(2),
            mean_r_omega: reward(3),
            collisions,
            crash_steps: count(|j| j.crash_steps),
            crashes_per_1000_episodes: ratio(collisions as f64 * 1000.0, jobs.len()).unwrap_or(0.0),
            stalled_episodes: jobs.iter().filter(|j| j.stalled_at_s.is_some()).count(),
            trips: per_trip.trips,
            served,
            served_fraction: served.served_fraction(),
            mean_waiting_delay_s: served.mean_waiting_delay_s(),
            petrol_trips: per_trip.petrol_trips,
            electric_trips: per_trip.trips - per_trip.petrol_trips,
            mean_travel_time_s: per_trip.mean_travel_time_s,
            co2_per_petrol_trip_g: per_trip.co2_per_petrol_trip_g,
            fairness_gap_s: per_trip.fairness_gap_s,
            trip_mean_speeds_mps: trips.iter().filter_map(|t| t.mean_speed_mps).collect(),
            trip_co2_g: trips.iter().filter(|t| t.petrol).map(|t| t.co2_g).collect(),
            paper_point: mean_speed_mps.zip(mean_petrol_co2_g_s).map(|(v, c)| (v, -c)),
            reference_point: ref_mean_speed_mps.zip(ref_mean_co2_mg_s).map(|(v, c)| (v, -c / REFERENCE_CO2_SCALE_MG_S)),
        }
    }
}

/// A Pareto front under one objective definition.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Front {
    /// Indices into the records, by efficiency descending.
    pub indices: Vec<usize>,
    /// Their ω.
    pub omegas: Vec<f32>,
    /// Their points.
    pub points: Vec<Point>,
    /// Hypervolume reference point.
    pub hv_reference: Point,
    /// Hypervolume.
    pub hypervolume: f64,
}

impl Front {
    fn of(records: &[OmegaRecord], point: fn(&OmegaRecord) -> Option<Point>, hv_reference: Point) -> Self {
        let points: Vec<Point> = records.iter().map(|r| point(r).unwrap_or((f64::NAN, f64::NAN))).collect();
        let indices = pareto::pareto_front(&points);
        let front_points: Vec<Point> = indices.iter().map(|&i| points[i]).collect();
        Front {
            omegas: indices.iter().map(|&i| records[i].omega).collect(),
            hypervolume: pareto::hypervolume_2d(&front_points, hv_reference),
            points: front_points,
            indices,
            hv_reference,
        }
    }
}

/// Both fronts.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Fronts {
    /// Paper definition (speed m/s, −petrol CO₂ g/s).
    pub paper: Front,
    /// Reference definition (speed m/s, −all-vehicle CO₂ / 50 g/s).
    pub reference: Front,
}

/// One sample of the Δ_F trend.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BandPoint {
    /// ω.
    pub omega: f64,
    /// Line.
    pub fit: f64,
    /// Lower end of the 95 % band of the mean (NaN, written `null`, from a two-point fit).
    #[serde(deserialize_with = "pareto::f64_or_nan")]
    pub lower: f64,
    /// Upper end.
    #[serde(deserialize_with = "pareto::f64_or_nan")]
    pub upper: f64,
}

/// Trends.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Fits {
    /// Δ_F against ω over the paper front's policies.
    pub fairness_vs_omega: Option<LinearFit>,
    /// The line and its band at each of those ω.
    pub fairness_band: Vec<BandPoint>,
    /// Spearman ρ of mean speed with ω (all ω).
    pub spearman_speed_omega: Option<f64>,
    /// Spearman ρ of mean petrol CO₂ rate with ω (all ω).
    pub spearman_co2_omega: Option<f64>,
}

/// `report.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Report {
    /// [`REPORT_VERSION`].
    pub report_version: u32,
    /// What ran.
    pub config: EvalConfig,
    /// Per-ω records, in ω order.
    pub records: Vec<OmegaRecord>,
    /// Pareto fronts.
    pub fronts: Fronts,
    /// K-means (3 clusters) on the paper front's points, in front order.
    pub clusters: Clustering,
    /// Trends.
    pub fits: Fits,
    /// Wall time of this invocation, s.
    pub wall_s: f64,
    /// Jobs run by this invocation (the others were reused from job files).
    pub jobs_run: usize,
    /// Jobs reused.
    pub jobs_reused: usize,
}

/// Builds the report from the per-ω records.
pub fn analyse(
    config: &EvalConfig,
    records: Vec<OmegaRecord>,
    wall_s: f64,
    jobs_run: usize,
    jobs_reused: usize,
) -> Report {
    let paper = Front::of(&records, |r| r.paper_point, PAPER_HV_POINT);
    let reference = Front::of(&records, |r| r.reference_point, REFERENCE_HV_POINT);
    let clusters = pareto::kmeans(&paper.points, 3, KMEANS_SEED);
    let (xs, ys): (Vec<f64>, Vec<f64>) = paper
        .indices
        .iter()
        .filter_map(|&i| records[i].fairness_gap_s.map(|f| (f64::from(records[i].omega), f)))
        .unzip();
    let fit = pareto::linear_fit_with_band(&xs, &ys);
    let fairness_band = fit
        .map(|f| {
            let mut omegas = xs.clone();
            omegas.sort_by(f64::total_cmp);
            omegas
                .into_iter()
                .map(|w| BandPoint { omega: w, fit: f.at(w), lower: f.at(w) - f.band(w), upper: f.at(w) + f.band(w) })
                .collect()
        })
        .unwrap_or_default();
    let omegas: Vec<f64> = records.iter().map(|r| f64::from(r.omega)).collect();
    let nan = |v: Option<f64>| v.unwrap_or(f64::NAN);
    let speeds: Vec<f64> = records.iter().map(|r| nan(r.mean_speed_mps)).collect();
    let co2: Vec<f64> = records.iter().map(|r| nan(r.mean_petrol_co2_g_s)).collect();
    Report {
        report_version: REPORT_VERSION,
        config: config.clone(),
        fits: Fits {
            fairness_vs_omega: fit,
            fairness_band,
            spearman_speed_omega: pareto::spearman(&omegas, &speeds),
            spearman_co2_omega: pareto::spearman(&omegas, &co2),
        },
        records,
        fronts: Fronts { paper, reference },
        clusters,
        wall_s,
        jobs_run,
        jobs_reused,
    }
}

fn job_name(omega_index: usize, episode: usize) -> String {
    format!("w{omega_index:03}_e{episode:04}")
}

fn read_job(path: &Path, key: &JobKey) -> Option<JobResult> {
    let text = std::fs::read_to_string(path).ok()?;
    let job: JobResult = serde_json::from_str(&text).ok()?;
    (job.key == *key).then_some(job)
}

fn fmt_duration(s: f64) -> String {
    if s >= 3600.0 {
        format!("{}h{:02}m", (s / 3600.0) as u64, ((s % 3600.0) / 60.0) as u64)
    } else if s >= 60.0 {
        format!("{}m{:02}s", (s / 60.0) as u64, (s % 60.0) as u64)
    } else {
        format!("{s:.0}s")
    }
}

/// Runs the sweep (resuming from job files), writes the report files and returns the report.
///
/// `make_policy` is called once per job, on the worker thread that runs it.
pub fn run_eval<P, F>(config: &EvalConfig, make_policy: F) -> Result<Report, String>
where
    P: Policy<N_MAX, E_MAX>,
    F: Fn() -> Result<P, String> + Sync,
{
    config.validate()?;
    let started = Instant::now();
    let spec = config.spec();
    let jobs_dir = config.out_dir.join("jobs");
    let sumo_dir = config.out_dir.join("sumo");
    std::fs::create_dir_all(&jobs_dir).map_err(|e| format!("{}: {e}", jobs_dir.display()))?;
    let net = spec.scenario.net(&spec.scenarios_dir);
    let map = sumo_map::map_from_net_file(&net).map_err(|e| format!("{}: {e}", net.display()))?;
    let path_length = |path: u8| map.map.path(path).map(|p| f64::from(p.length_m));

    let omegas = config.omega_values();
    let episodes = config.episodes_per_omega();
    struct Job {
        omega_index: usize,
        episode: usize,
        key: JobKey,
        file: PathBuf,
    }
    let mut results: Vec<Option<JobResult>> = Vec::new();
    let mut todo: Vec<Job> = Vec::new();
    for (i, &omega) in omegas.iter().enumerate() {
        for e in 0..episodes {
            let key = JobKey {
                version: JOB_VERSION,
                scenario: config.scenario,
                omega,
                episode: e,
                seed: config.episode_seed(e),
                horizon_steps: spec.horizon_steps,
                demand_veh_h: config.demand_veh_h,
                shield: config.shield,
                backend: config.backend.clone(),
                model: config.model.clone(),
                code: CODE_FINGERPRINT.to_string(),
            };
            let file = jobs_dir.join(format!("{}.json", job_name(i, e)));
            let reused = if config.gui { None } else { read_job(&file, &key) };
            if reused.is_none() {
                todo.push(Job { omega_index: i, episode: e, key, file });
            }
            results.push(reused);
        }
    }
    let total = results.len();
    let reused = total - todo.len();
    if reused > 0 {
        eprintln!("[eval] {reused} of {total} jobs reused from {}", jobs_dir.display());
    }
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let finished: Mutex<Vec<(usize, JobResult)>> = Mutex::new(Vec::new());
    let errors: Mutex<Vec<String>> = Mutex::new(Vec::new());
    if config.gui && config.jobs > 1 {
        eprintln!("[eval] sumo-gui: running the {} jobs one at a time", todo.len());
    } else if config.coupling == Coupling::Libsumo && config.jobs > 1 {
        eprintln!("[eval] libsumo: running the {} jobs one at a time (one SUMO per process)", todo.len());
    }
    let workers = config.workers().min(todo.len()).max(1);
    std::thread::scope(|scope| {
        for _ in 0..workers {
            let builder = std::thread::Builder::new().name("eval-worker".into()).stack_size(64 << 20);
            let spawned = builder.spawn_scoped(scope, || {
                loop {
                    let n = next.fetch_add(1, Ordering::SeqCst);
                    let Some(job) = todo.get(n) else { break };
                    let name = job_name(job.omega_index, job.episode);
                    let work_dir = sumo_dir.join(&name);
                    let outcome = (|| -> Result<JobResult, String> {
                        let loop_config = LoopConfig {
                            spec: spec.clone(),
                            seed: job.key.seed,
                            omega: job.key.omega,
                            shield: config.shield,
                            work_dir: work_dir.clone(),
                            gui: config.gui,
                            coupling: config.coupling,
                            // `--shield off` measures the policy alone: neither of the RSU's guards.
                            liveness: config.shield,
                        };
                        let plan = scenario::plan(&spec, job.key.seed)?;
                        let routes: HashMap<String, u8> = plan.into_iter().map(|v| (v.id, v.path)).collect();
                        let result = closed_loop::run(&loop_config, make_policy()?)?;
                        let summary = JobResult::from_run(job.key.clone(), &result, |id| {
                            routes.get(id).and_then(|&p| path_length(p))
                        });
                        let json = serde_json::to_string(&summary).map_err(|e| e.to_string())?;
                        drop(summary);
                        write_atomically(&job.file, json.as_bytes())
                            .map_err(|e| format!("writing {}: {e}", job.file.display()))?;
                        if !config.keep {
                            let _ = std::fs::remove_dir_all(&work_dir);
                        }
                        // Pool what the file holds (JSON floats need not round-trip to the last bit), so a
                        // resumed run reports exactly what an uninterrupted one does.
                        serde_json::from_str(&json).map_err(|e| format!("reading back {}: {e}", job.file.display()))
                    })();
                    let finished_now = done.fetch_add(1, Ordering::SeqCst) + 1;
                    let elapsed = started.elapsed().as_secs_f64();
                    let eta = elapsed / finished_now as f64 * (todo.len() - finished_now) as f64;
                    match outcome {
                        Ok(summary) => {
                            eprintln!(
                                "[eval] {}/{total} jobs (ω {:.3}, episode {}) in {}, ETA {}",
                                reused + finished_now,
                                job.key.omega,
                                job.episode,
                                fmt_duration(elapsed),
                                fmt_duration(eta)
                            );
                            let index = job.omega_index * episodes + job.episode;
                            finished.lock().unwrap_or_else(|e| e.into_inner()).push((index, summary));
                        }
                        Err(e) => {
                            let label = format!("job {name} (ω {:.3}, episode {})", job.key.omega, job.episode);
                            eprintln!("[eval] {label} failed: {e}");
                            errors.lock().unwrap_or_else(|e| e.into_inner()).push(format!("{label}: {e}"));
                        }
                    }
                }
            });
            if let Err(e) = spawned {
                errors.lock().unwrap_or_else(|e| e.into_inner()).push(format!("cannot start a worker: {e}"));
            }
        }
    });
    let errors = errors.into_inner().unwrap_or_else(|e| e.into_inner());
    if !errors.is_empty() {
        return Err(format!(
            "{} of {} jobs failed (finished jobs are kept in {} and reused on rerun): {}",
            errors.len(),
            todo.len(),
            jobs_dir.display(),
            errors.join("; ")
        ));
    }
    let jobs_run = todo.len();
    for (index, summary) in finished.into_inner().unwrap_or_else(|e| e.into_inner()) {
        results[index] = Some(summary);
    }
    let results: Vec<JobResult> = results.into_iter().collect::<Option<Vec<_>>>().ok_or("a job has no result")?;
    if !config.keep {
        // Removes the folder only when empty (other runs' kept files stay).
        let _ = std::fs::remove_dir(&sumo_dir);
    }
    let records: Vec<OmegaRecord> = omegas
        .iter()
        .enumerate()
        .map(|(i, &omega)| {
            let jobs: Vec<&JobResult> = results[i * episodes..(i + 1) * episodes].iter().collect();
            OmegaRecord::pool(i, omega, &jobs)
        })
        .collect();
    let report = analyse(config, records, started.elapsed().as_secs_f64(), jobs_run, reused);
    write_report(&config.out_dir, &report)?;
    Ok(report)
}

fn opt(v: Option<f64>) -> String {
    v.map_or_else(String::new, |v| format!("{v:.6}"))
}

/// Writes report.json, per_omega.csv and front.csv into `out`, each atomically.
pub fn write_report(out: &Path, report: &Report) -> Result<(), String> {
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let write = |name: &str, text: String| write_output(out, name, &text);
    write("report.json", serde_json::to_string_pretty(report).map_err(|e| e.to_string())?)?;
    let on_front = |i: usize, f: &Front| f.indices.contains(&i);
    let header = "omega,episodes,mean_speed_mps,mean_petrol_co2_g_s,ref_mean_speed_mps,ref_mean_co2_mg_s,r_eff,\
                  r_env,r_saf,r_omega,collisions,crashes_per_1000_episodes,trips,petrol_trips,electric_trips,\
                  mean_travel_time_s,co2_per_petrol_trip_g,fairness_gap_s,paper_front,reference_front,\
                  stalled_episodes,offered,departed,waiting_to_enter,mean_waiting_delay_s";
    let per_omega = csv(header, &report.records, |r| {
        format!(
            "{:.4},{},{},{},{},{},{},{},{},{},{},{:.1},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.omega,
            r.episodes,
            opt(r.mean_speed_mps),
            opt(r.mean_petrol_co2_g_s),
            opt(r.ref_mean_speed_mps),
            opt(r.ref_mean_co2_mg_s),
            opt(r.mean_r_eff),
            opt(r.mean_r_env),
            opt(r.mean_r_saf),
            opt(r.mean_r_omega),
            r.collisions,
            r.crashes_per_1000_episodes,
            r.trips,
            r.petrol_trips,
            r.electric_trips,
            opt(r.mean_travel_time_s),
            opt(r.co2_per_petrol_trip_g),
            opt(r.fairness_gap_s),
            on_front(r.index, &report.fronts.paper),
            on_front(r.index, &report.fronts.reference),
            r.stalled_episodes,
            r.served.offered,
            r.served.departed,
            r.served.waiting_to_enter,
            opt(r.served.mean_waiting_delay_s()),
        )
    });
    write("per_omega.csv", per_omega)?;
    let cluster_of = |rank: usize| {
        let label = report.clusters.labels.get(rank)?;
        report.clusters.names.get(*label).cloned()
    };
    let ranked =
        [("paper", &report.fronts.paper), ("reference", &report.fronts.reference)].into_iter().flat_map(|(name, f)| {
            f.indices.iter().zip(&f.points).enumerate().map(move |(rank, (&i, p))| (name, rank, i, p))
        });
    let front =
        csv("definition,rank,omega,efficiency,emission,cluster,fairness_gap_s", ranked, |(name, rank, i, p)| {
            // K-means groups the paper front's policies only.
            let cluster = if name == "paper" { cluster_of(rank).unwrap_or_default() } else { String::new() };
            format!(
                "{name},{rank},{:.4},{:.6},{:.6},{cluster},{}",
                report.records[i].omega,
                p.0,
                p.1,
                opt(report.records[i].fairness_gap_s)
            )
        });
    write("front.csv", front)
}

/// The policy `select` picked.
#[derive(Clone, Debug, PartialEq)]
pub struct Selection {
    /// The record.
    pub record: SelectRecord,
    /// Pareto policies that met every limit.
    pub qualified: usize,
    /// Pareto policies considered.
    pub considered: usize,
}

/// What `select` reads of a per-ω record.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SelectRecord {
    /// Index in the sweep.
    pub index: usize,
    /// ω.
    pub omega: f32,
    /// Mean speed, m/s.
    pub mean_speed_mps: Option<f64>,
    /// Mean petrol CO₂ rate, g/s.
    pub mean_petrol_co2_g_s: Option<f64>,
    /// Δ_F, s.
    pub fairness_gap_s: Option<f64>,
    /// Mean travel time, s.
    #[serde(default)]
    pub mean_travel_time_s: Option<f64>,
    /// Mean CO₂ per petrol trip, g.
    #[serde(default)]
    pub co2_per_petrol_trip_g: Option<f64>,
    /// Collisions.
    #[serde(default)]
    pub collisions: usize,
}

/// The operator's limits for [`select`]: an emission cap and a speed floor, each in the paper's rate terms or
/// per trip (a slow policy lowers the CO₂ rate while emitting more per trip). Every limit given must hold.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Limits {
    /// Largest mean petrol CO₂ rate, g/s.
    pub max_co2_g_s: Option<f64>,
    /// Largest mean CO₂ per petrol trip, g.
    pub max_co2_per_trip_g: Option<f64>,
    /// Smallest mean speed, m/s.
    pub min_speed_mps: Option<f64>,
    /// Largest mean travel time, s.
    pub max_travel_time_s: Option<f64>,
}

impl Limits {
    /// The paper's pair: a CO₂ rate cap and a speed floor.
    pub fn rates(max_co2_g_s: f64, min_speed_mps: f64) -> Self {
        Limits { max_co2_g_s: Some(max_co2_g_s), min_speed_mps: Some(min_speed_mps), ..Limits::default() }
    }

    /// What `record` misses of these limits (empty: it qualifies), and how far it is from meeting them (relative
    /// excess summed over the limits; infinite where a figure is missing).
    fn misses(&self, record: &SelectRecord) -> (f64, Vec<String>) {
        let mut why = Vec::new();
        let mut distance = 0.0;
        let mut bound = |limit: Option<f64>, value: Option<f64>, at_most: bool, name: &str, unit: &str| {
            let Some(limit) = limit else { return };
            match value {
                Some(v) if (at_most && v <= limit) || (!at_most && v >= limit) => {}
                Some(v) => {
                    distance += (v - limit).abs() / limit.abs().max(1e-9);
                    let op = if at_most { ">" } else { "<" };
                    why.push(format!("{name} {v:.4} {unit} {op} {limit} {unit}"));
                }
                None => {
                    distance += f64::INFINITY;
                    why.push(format!("no {name} measured"));
                }
            }
        };
        bound(self.max_co2_g_s, record.mean_petrol_co2_g_s, true, "CO2", "g/s");
        bound(self.max_co2_per_trip_g, record.co2_per_petrol_trip_g, true, "CO2 per petrol trip", "g");
        bound(self.min_speed_mps, record.mean_speed_mps, false, "speed", "m/s");
        bound(self.max_travel_time_s, record.mean_travel_time_s, true, "travel time", "s");
        if record.fairness_gap_s.is_none() {
            why.push("no Δ_F (needs a petrol and an electric trip)".into());
            distance += 1e6;
        }
        (distance, why)
    }

    /// The limits as the text output states them, e.g. `mean petrol CO2 <= 3 g/s and mean speed >= 11 m/s`.
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        let mut add = |limit: Option<f64>, name: &str, unit: &str| {
            if let Some(limit) = limit {
                parts.push(format!("{name} {limit} {unit}"));
            }
        };
        add(self.max_co2_g_s, "mean petrol CO2 <=", "g/s");
        add(self.max_co2_per_trip_g, "CO2 per petrol trip <=", "g");
        add(self.min_speed_mps, "mean speed >=", "m/s");
        add(self.max_travel_time_s, "mean travel time <=", "s");
        parts.join(" and ")
    }
}

#[derive(Deserialize)]
struct SelectFront {
    indices: Vec<usize>,
}

#[derive(Deserialize)]
struct SelectFronts {
    paper: SelectFront,
}

#[derive(Deserialize)]
struct SelectReport {
    report_version: u32,
    records: Vec<SelectRecord>,
    fronts: SelectFronts,
}

/// Why nothing qualified: the Pareto policies closest to the limits, closest first, each with what it misses.
#[derive(Clone, Debug, PartialEq)]
pub struct NoneQualifies {
    /// `(record, reason)`.
    pub closest: Vec<(SelectRecord, String)>,
}

/// Reads the Pareto records (paper definition) of a report file.
pub fn read_pareto_records(path: &Path) -> Result<Vec<SelectRecord>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let report: SelectReport =
        serde_json::from_str(&text).map_err(|e| format!("{}: not an evaluation report: {e}", path.display()))?;
    if report.report_version != REPORT_VERSION {
        return Err(format!(
            "{}: report_version {} (this build reads {REPORT_VERSION})",
            path.display(),
            report.report_version
        ));
    }
    report
        .fronts
        .paper
        .indices
        .iter()
        .map(|&i| {
            report.records.iter().find(|r| r.index == i).cloned().ok_or_else(|| {
                format!("{}: the paper front names record {i}, which the report does not have", path.display())
            })
        })
        .collect()
}

/// The paper's rule: among `pareto` within `limits` (the paper's: mean petrol CO₂ rate ≤ a cap, mean speed ≥ a
/// floor; or per trip), the one with the smallest |Δ_F| (ties: the lower ω). A policy without Δ_F does not
/// qualify.
pub fn select(pareto: &[SelectRecord], limits: &Limits) -> Result<Selection, NoneQualifies> {
    let misses = |r: &SelectRecord| limits.misses(r);
    let mut qualified: Vec<&SelectRecord> = pareto.iter().filter(|r| misses(r).1.is_empty()).collect();
    qualified.sort_by(|a, b| {
        let (fa, fb) =
            (a.fairness_gap_s.unwrap_or(f64::INFINITY).abs(), b.fairness_gap_s.unwrap_or(f64::INFINITY).abs());
        fa.total_cmp(&fb).then(a.omega.total_cmp(&b.omega))
    });
    match qualified.first() {
        Some(best) => Ok(Selection { record: (*best).clone(), qualified: qualified.len(), considered: pareto.len() }),
        None => {
            let mut closest: Vec<(f64, SelectRecord, String)> = pareto
                .iter()
                .map(|r| {
                    let (d, why) = misses(r);
                    (d, r.clone(), why.join(", "))
                })
                .collect();
            closest.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.omega.total_cmp(&b.1.omega)));
            Err(NoneQualifies { closest: closest.into_iter().take(3).map(|(_, r, why)| (r, why)).collect() })
        }
    }
}

/// `select --json`: the outcome of [`select`] as one JSON document (`selected` is `null` when nothing qualifies,
/// and `closest` then lists the nearest misses).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SelectSummary {
    /// The limits (`null` where not given).
    #[serde(flatten)]
    pub limits: Limits,
    /// Pareto policies considered.
    pub considered: usize,
    /// Of them, those that met every limit.
    pub qualified: usize,
    /// The policy picked.
    pub selected: Option<SelectRecord>,
    /// When none qualifies: the closest misses, closest first.
    pub closest: Vec<Miss>,
}

/// A Pareto policy that missed a limit, and why.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Miss {
    /// The policy.
    pub record: SelectRecord,
    /// What it misses.
    pub why: String,
}

impl SelectSummary {
    /// The summary of `select(pareto, limits)`'s `outcome`.
    pub fn new(pareto: &[SelectRecord], limits: &Limits, outcome: &Result<Selection, NoneQualifies>) -> Self {
        let (qualified, selected, closest) = match outcome {
            Ok(s) => (s.qualified, Some(s.record.clone()), Vec::new()),
            Err(none) => (
                0,
                None,
                none.closest.iter().map(|(record, why)| Miss { record: record.clone(), why: why.clone() }).collect(),
            ),
        };
        SelectSummary { limits: *limits, considered: pareto.len(), qualified, selected, closest }
    }
}

/// `eval --json`: what the text summary says, as one JSON document (the whole report is in `report.json`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalSummary {
    /// `report.json`'s path.
    pub report: String,
    /// ω evaluated.
    pub omegas: usize,
    /// Jobs run by this invocation.
    pub jobs_run: usize,
    /// Jobs reused from job files.
    pub jobs_reused: usize,
    /// Wall time, s.
    pub wall_s: f64,
    /// Collisions over the whole sweep.
    pub collisions: usize,
    /// Steps with a collision over the whole sweep.
    pub crash_steps: usize,
    /// The paper front (speed, −petrol CO₂), by efficiency descending.
    pub paper: FrontSummary,
    /// The reference front (speed, −all-vehicle CO₂ / 50).
    pub reference: FrontSummary,
    /// ω with stalled episodes (no trip finished for a long time with vehicles in the network).
    pub stalled: Vec<StalledOmega>,
    /// Served against offered demand over the whole sweep.
    pub served: ServedDemand,
}

/// One front of an [`EvalSummary`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FrontSummary {
    /// Hypervolume.
    pub hypervolume: f64,
    /// Its reference point.
    pub hv_reference: Point,
    /// The front's policies.
    pub policies: Vec<FrontPolicy>,
}

/// One Pareto policy of a [`FrontSummary`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FrontPolicy {
    /// ω.
    pub omega: f32,
    /// Its point on this front's axes.
    pub point: Point,
    /// Mean speed, m/s.
    pub mean_speed_mps: Option<f64>,
    /// Mean petrol CO₂ rate, g/s.
    pub mean_petrol_co2_g_s: Option<f64>,
    /// Δ_F, s.
    pub fairness_gap_s: Option<f64>,
    /// Collisions.
    pub collisions: usize,
    /// Served against offered demand.
    pub served: ServedDemand,
    /// K-means group (paper front only).
    pub cluster: Option<String>,
}

/// An ω some of whose episodes stalled.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StalledOmega {
    /// ω.
    pub omega: f32,
    /// Stalled episodes.
    pub stalled_episodes: usize,
    /// Episodes.
    pub episodes: usize,
}

impl EvalSummary {
    /// The summary of `report`, written to `report_path`.
    pub fn new(report: &Report, report_path: &Path) -> Self {
        let front = |front: &Front, clusters: Option<&Clustering>| FrontSummary {
            hypervolume: front.hypervolume,
            hv_reference: front.hv_reference,
            policies: front
                .indices
                .iter()
                .zip(&front.points)
                .enumerate()
                .filter_map(|(rank, (&i, &point))| {
                    let r = report.records.get(i)?;
                    let cluster =
                        clusters.and_then(|c| c.labels.get(rank).and_then(|&label| c.names.get(label))).cloned();
                    Some(FrontPolicy {
                        omega: r.omega,
                        point,
                        mean_speed_mps: r.mean_speed_mps,
                        mean_petrol_co2_g_s: r.mean_petrol_co2_g_s,
                        fairness_gap_s: r.fairness_gap_s,
                        collisions: r.collisions,
                        served: r.served,
                        cluster,
                    })
                })
                .collect(),
        };
        EvalSummary {
            report: report_path.display().to_string(),
            omegas: report.records.len(),
            jobs_run: report.jobs_run,
            jobs_reused: report.jobs_reused,
            wall_s: report.wall_s,
            collisions: report.records.iter().map(|r| r.collisions).sum(),
            crash_steps: report.records.iter().map(|r| r.crash_steps).sum(),
            paper: front(&report.fronts.paper, Some(&report.clusters)),
            reference: front(&report.fronts.reference, None),
            stalled: report
                .records
                .iter()
                .filter(|r| r.stalled_episodes > 0)
                .map(|r| StalledOmega { omega: r.omega, stalled_episodes: r.stalled_episodes, episodes: r.episodes })
                .collect(),
            served: report.records.iter().map(|r| r.served).sum(),
        }
    }
}

/// The report's plots, written beside it as SVG: the Pareto front (paper objectives) with its K-means groups
/// and the baselines on the same axes, speed and CO₂ boxplots per Pareto policy, and `Δ_F` per Pareto
/// policy with its linear fit and 95 % band. Returns the files written.
pub fn write_plots(
    out: &Path,
    report: &Report,
    baselines: &[crate::baselines::BaselineResult],
) -> Result<Vec<PathBuf>, String> {
    use crate::plots::{self, BoxGroup, LabelledPoint, ParetoPoint};
    let front = &report.fronts.paper;
    let points: Vec<ParetoPoint> = report
        .records
        .iter()
        .filter_map(|r| {
            let (speed, minus_co2) = r.paper_point?;
            let slot = front.indices.iter().position(|&i| i == r.index);
            Some(ParetoPoint {
                x: speed,
                y: -minus_co2,
                omega: f64::from(r.omega),
                cluster: slot.and_then(|k| report.clusters.labels.get(k).copied()),
                on_front: slot.is_some(),
            })
        })
        .collect();
    let names: Vec<&str> = report.clusters.names.iter().map(String::as_str).collect();
    let baseline_points: Vec<LabelledPoint> = baselines
        .iter()
        .filter_map(|b| Some(LabelledPoint { x: b.mean_speed_mps?, y: b.mean_petrol_co2_g_s?, label: b.name.clone() }))
        .collect();
    // Pareto policies in ascending ω, as the paper's figures order them.
    let mut pareto: Vec<&OmegaRecord> = front.indices.iter().map(|&i| &report.records[i]).collect();
    pareto.sort_by(|a, b| a.omega.total_cmp(&b.omega));
    let label = |r: &OmegaRecord| format!("ω={:.2}", r.omega);
    let groups = |values: fn(&OmegaRecord) -> &Vec<f64>| -> Vec<BoxGroup> {
        pareto.iter().map(|r| BoxGroup { label: label(r), values: values(r).clone(), colour_key: None }).collect()
    };
    let fairness: Vec<&&OmegaRecord> = pareto.iter().filter(|r| r.fairness_gap_s.is_some()).collect();
    let xs: Vec<f64> = fairness.iter().map(|r| f64::from(r.omega)).collect();
    let ys: Vec<f64> = fairness.iter().filter_map(|r| r.fairness_gap_s).collect();
    let band: Vec<(f64, f64, f64)> = report.fits.fairness_band.iter().map(|b| (b.omega, b.lower, b.upper)).collect();
    let fit = report.fits.fairness_vs_omega.as_ref().map(|f| (f.slope, f.intercept));
    let svgs = [
        (
            "pareto.svg",
            plots::pareto_svg(
                "Pareto front over ω (K-means groups) and baselines",
                "mean speed [m/s]",
                "mean petrol CO₂ [g/s]",
                &points,
                &names,
                &baseline_points,
            ),
        ),
        (
            "boxplot_speed.svg",
            plots::boxplot_svg("Speed per trip, Pareto policies", "m/s", &groups(|r| &r.trip_mean_speeds_mps)),
        ),
        (
            "boxplot_co2.svg",
            plots::boxplot_svg("CO₂ per petrol trip, Pareto policies", "g", &groups(|r| &r.trip_co2_g)),
        ),
        (
            "fairness.svg",
            plots::fit_svg(
                "Δ_F (petrol − electric mean travel time) per Pareto policy",
                "ω",
                "Δ_F [s]",
                &xs,
                &ys,
                &[],
                fit,
                (!band.is_empty()).then_some(&band[..]),
            ),
        ),
    ];
    let mut written = Vec::new();
    for (name, svg) in svgs {
        let path = out.join(name);
        plots::write_svg(&path, &svg).map_err(|e| format!("writing {}: {e}", path.display()))?;
        written.push(path);
    }
    Ok(written)
}
