//! `sim-harness`: host tools around the RSU runtime.
//!
//! - `weights`: copy the actor's parameters out of an ONNX file into the postcard blob that firmware embeds;
//! - `golden-scenes`: write the golden input scenes, built by the Rust graph builder;
//! - `infer`: run a policy on one recorded scene and print its actions as JSON;
//! - `map`: build a scenario's SUMO network with netconvert and write its intersection map (postcard);
//! - `eval`: evaluate a policy over an ω sweep in real SUMO (Pareto fronts, hypervolumes, clusters, Δ_F trend);
//! - `select`: pick the fairest Pareto policy of an evaluation report within CO₂ and speed limits;
//! - `check`: a report against the paper's claims and `onnx/metrics.json` (`--write-metrics` sets it from a report);
//! - `plot-training`: the trainer's per-seed evaluation logs as curves with the mean and its 95 % band;
//! - `serve --stdio`: the closed loop as a learner's environment over the protocol of `PROTOCOL.md`.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Mutex;

use clap::{Parser, Subcommand, ValueEnum};
use rsu_runtime::adversarial::{Adversary, OmegaFlip};
use rsu_runtime::graph::{E_MAX, Graph, N_MAX};
use rsu_runtime::map::{ConflictKind, IntersectionMap};
use rsu_runtime::model::{NativeActor, Policy};
use rsu_runtime::onnx::{HostWeights, OnnxError, OnnxFile, write_atomically};
use rsu_runtime::shield::{Shield, ShieldConfig, Verdict};
use rsu_runtime::tract::TractPolicy;
use serde::Serialize;

use sim_harness::closed_loop::{self, Coupling, LoopConfig};
use sim_harness::eval::{self, EvalConfig, EvalScenario};
use sim_harness::scenario::ScenarioSpec;
use sim_harness::scenes;
use sim_harness::sumo_map::{self, Scenario};
use sim_harness::table::{csv, write_output};

#[derive(Parser)]
#[command(name = "sim-harness", version, about = "Closed-loop harness and host tools for the RSU runtime")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum Backend {
    /// The no_std runtime's own RGCN.
    Native,
    /// The ONNX file through tract.
    Tract,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum ScenarioArg {
    /// 100 m approaches, 50 m exits, 13.89 m/s.
    Paper,
    /// 50 m arms, 30 m/s, centre radius 7.44 m (the reference code's network).
    Reference,
}

impl From<ScenarioArg> for Scenario {
    fn from(s: ScenarioArg) -> Self {
        match s {
            ScenarioArg::Paper => Scenario::Paper,
            ScenarioArg::Reference => Scenario::Reference,
        }
    }
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum ScenarioName {
    /// The paper's setting.
    Paper,
    /// The reference code's setting.
    Reference,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum SumoCoupling {
    /// SUMO as a child process over TraCI.
    Traci,
    /// SUMO in this process through libsumo.
    Libsumo,
}

impl SumoCoupling {
    fn coupling(self) -> Coupling {
        match self {
            SumoCoupling::Traci => Coupling::Traci,
            SumoCoupling::Libsumo => Coupling::Libsumo,
        }
    }
}

/// `run --adversary` (`rsu_runtime::adversarial`).
#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum AdversaryArg {
    /// Always 0 m/s².
    Hold,
    /// Always the lower bound (−5 m/s²).
    Brake,
    /// Always the upper bound (5 m/s²).
    Throttle,
    /// The lower or the upper bound at random per vehicle and step (seeded by `--seed`).
    Noise,
    /// The model's proposals, negated when ω ≥ 0.5.
    OmegaFlip,
}

impl AdversaryArg {
    fn name(self) -> &'static str {
        match self {
            AdversaryArg::Hold => "hold",
            AdversaryArg::Brake => "brake",
            AdversaryArg::Throttle => "throttle",
            AdversaryArg::Noise => "noise",
            AdversaryArg::OmegaFlip => "omega-flip",
        }
    }

    /// The policy `run` drives: an adversary, or `model` flipped.
    fn policy(self, model: AnyPolicy<'_>, seed: u64) -> AnyPolicy<'_> {
        let adversary = |a| AnyPolicy::Adversary(a);
        match self {
            AdversaryArg::Hold => adversary(Adversary::hold()),
            AdversaryArg::Brake => adversary(Adversary::brake()),
            AdversaryArg::Throttle => adversary(Adversary::throttle()),
            AdversaryArg::Noise => adversary(Adversary::noise(seed)),
            AdversaryArg::OmegaFlip => AnyPolicy::Flipped(Box::new(OmegaFlip::new(model))),
        }
    }
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
enum OnOff {
    On,
    Off,
}

/// The flags `run` and `eval` share, declared once so that both read them alike.
#[derive(clap::Args)]
struct SimArgs {
    /// Exported actor.
    #[arg(long, default_value = "onnx/pareto.onnx")]
    model: PathBuf,
    /// `paper` (continuous 1200 veh/h) or `reference` (4-vehicle episodes: one for `run`, `--episodes` per ω
    /// for `eval`).
    #[arg(long, value_enum, default_value_t = ScenarioName::Paper)]
    scenario: ScenarioName,
    /// Simulated seconds per run (paper scenario).
    #[arg(long, default_value_t = 300.0, allow_negative_numbers = true)]
    duration: f64,
    /// Total demand of the paper scenario, veh/h (Poisson, split equally over the 12 movements).
    #[arg(
        long,
        value_name = "VEH_PER_H",
        default_value_t = sim_harness::scenario::PAPER_VEHICLES_PER_HOUR,
        allow_negative_numbers = true
    )]
    demand: f64,
    /// Experiment seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Inference backend.
    #[arg(long, value_enum, default_value_t = Backend::Native)]
    backend: Backend,
    /// Safety shield.
    #[arg(long, value_enum, default_value_t = OnOff::On)]
    shield: OnOff,
    /// Watch it in sumo-gui (`eval` then runs its jobs one at a time and reruns finished ones).
    #[arg(long)]
    gui: bool,
    /// How to talk to SUMO: `traci` (a child process over TCP) or `libsumo` (SUMO inside this process, no
    /// socket, ~10 ms instead of ~200 ms to start one; `eval` then runs its jobs one at a time). Needs a build
    /// with `--features libsumo`. Same traffic either way.
    #[arg(long, value_enum, default_value_t = SumoCoupling::Traci)]
    sumo: SumoCoupling,
}

impl SimArgs {
    fn coupling(&self) -> Coupling {
        self.sumo.coupling()
    }

    /// Checks `--duration` and `--demand` (each must be a positive number).
    fn validate(&self) -> Result<(), String> {
        check_duration(self.duration)?;
        check_demand(self.demand)?;
        if self.scenario == ScenarioName::Reference && self.demand != sim_harness::scenario::PAPER_VEHICLES_PER_HOUR {
            return Err("--demand applies to the paper scenario (the reference runs 4-vehicle episodes)".into());
        }
        Ok(())
    }
}

/// Checks a `--duration`: a positive number of seconds.
fn check_duration(duration: f64) -> Result<(), String> {
    if duration.is_finite() && duration > 0.0 {
        Ok(())
    } else {
        Err(format!("--duration must be a positive number of seconds, got {duration}"))
    }
}

/// Checks a `--demand`: a positive number of vehicles per hour.
fn check_demand(demand: f64) -> Result<(), String> {
    if demand.is_finite() && demand > 0.0 {
        Ok(())
    } else {
        Err(format!("--demand must be a positive number of vehicles per hour, got {demand}"))
    }
}

impl Backend {
    /// The name recorded in reports and printed by `infer`.
    fn label(self) -> &'static str {
        match self {
            Backend::Native => "native",
            Backend::Tract => "tract",
        }
    }
}

/// A model file read once for one backend; [`LoadedPolicy::instance`] makes policies from it (one per
/// closed loop: `eval` needs one per job, on the job's own thread).
enum LoadedPolicy {
    Native(HostWeights),
    /// tract's plan is built from the file; the one built to validate it is handed out first.
    Tract {
        path: PathBuf,
        first: Mutex<Option<Box<TractPolicy>>>,
    },
}

/// The model's path and the start of its SHA-256: a retrained model at the same path is another model, and
/// `eval` must not reuse the jobs of the old one.
fn model_label(model: &Path) -> Result<String, String> {
    use sha2::Digest;
    let bytes = std::fs::read(model).map_err(|e| format!("{}: {e}", model.display()))?;
    let digest = sha2::Sha256::digest(&bytes);
    let hex: String = digest.iter().take(8).map(|b| format!("{b:02x}")).collect();
    Ok(format!("{} (sha256 {hex}…)", model.display()))
}

/// Reads `model` for `backend`, so that a bad file fails before any SUMO starts, with the file's name; says on
/// stderr when the model is untrained or was trained on another scenario than `scenario` (when one runs).
fn load_policy(model: &Path, backend: Backend, scenario: Option<ScenarioName>) -> Result<LoadedPolicy, String> {
    let named = |e: OnnxError| format!("{}: {e}", model.display());
    // The contract (parameter and declared input shapes) is checked alike for both backends.
    let file = sim_harness::model_file::check_contract(model)?;
    if let Some(scenario) = scenario {
        let name = match scenario {
            ScenarioName::Paper => "paper",
            ScenarioName::Reference => "reference",
        };
        for warning in sim_harness::model_file::provenance_warnings(&file.metadata, name) {
            eprintln!("sim-harness: warning: {}: {warning}", model.display());
        }
    }
    Ok(match backend {
        Backend::Native => LoadedPolicy::Native(file.weights().map_err(named)?),
        Backend::Tract => LoadedPolicy::Tract {
            path: model.to_path_buf(),
            first: Mutex::new(Some(Box::new(TractPolicy::from_path(model).map_err(named)?))),
        },
    })
}

impl LoadedPolicy {
    fn instance(&self) -> Result<AnyPolicy<'_>, String> {
        Ok(match self {
            LoadedPolicy::Native(weights) => AnyPolicy::Native(Box::new(NativeActor::new(weights.view()))),
            LoadedPolicy::Tract { path, first } => {
                let cached = first.lock().unwrap_or_else(|e| e.into_inner()).take();
                let policy = match cached {
                    Some(policy) => policy,
                    None => Box::new(TractPolicy::from_path(path).map_err(|e| format!("{}: {e}", path.display()))?),
                };
                AnyPolicy::Tract(policy)
            }
        })
    }
}

/// Either backend behind one type, so each command is written once. Boxed: the native actor's activations
/// are large for a thread's stack.
enum AnyPolicy<'w> {
    Native(Box<NativeActor<'w, N_MAX>>),
    Tract(Box<TractPolicy>),
    /// `run --adversary hold|brake|throttle|noise`.
    Adversary(Adversary),
    /// `run --adversary omega-flip`.
    Flipped(Box<OmegaFlip<AnyPolicy<'w>>>),
}

impl<const E: usize> Policy<N_MAX, E> for AnyPolicy<'_> {
    type Error = String;

    fn infer(&mut self, graph: &Graph<N_MAX, E>, out: &mut [f32; N_MAX]) -> Result<(), String> {
        match self {
            AnyPolicy::Native(actor) => {
                let Ok(()) = actor.infer(graph, out);
                Ok(())
            }
            AnyPolicy::Tract(policy) => policy.infer(graph, out).map_err(|e| format!("tract: {e:#}")),
            AnyPolicy::Adversary(policy) => {
                let Ok(()) = policy.infer(graph, out);
                Ok(())
            }
            AnyPolicy::Flipped(policy) => policy.infer(graph, out),
        }
    }

    fn bounds(&self) -> (f32, f32) {
        match self {
            AnyPolicy::Native(actor) => Policy::<N_MAX, E>::bounds(&**actor),
            AnyPolicy::Tract(policy) => Policy::<N_MAX, E>::bounds(&**policy),
            AnyPolicy::Adversary(policy) => Policy::<N_MAX, E>::bounds(policy),
            AnyPolicy::Flipped(policy) => Policy::<N_MAX, E>::bounds(&**policy),
        }
    }
}

#[derive(Subcommand)]
enum Command {
    /// Write the native runtime's weight blob from an ONNX file.
    Weights {
        /// Exported actor.
        #[arg(long, default_value = "onnx/pareto.onnx")]
        model: PathBuf,
        /// Blob to write.
        #[arg(long, default_value = "onnx/pareto.weights")]
        out: PathBuf,
    },
    /// Write the golden input scenes (dense tensor contract) built from vehicle reports.
    GoldenScenes {
        /// File to write.
        #[arg(long, default_value = "onnx/golden/scenes.json")]
        out: PathBuf,
    },
    /// One closed-loop run in real SUMO: every decision through the RSU runtime; writes DIR/run.json,
    /// DIR/trips.csv and DIR/steps.csv.
    Run {
        #[command(flatten)]
        sim: SimArgs,
        /// Trade-off weight ω ∈ [0, 1].
        #[arg(long, default_value_t = 0.5)]
        omega: f32,
        /// Output folder.
        #[arg(long, default_value = "results/run")]
        out: PathBuf,
        /// The RSU's liveness watcher and fallback (`off`: what the policy does alone).
        #[arg(long, value_enum, default_value_t = OnOff::On)]
        liveness: OnOff,
        /// Run an adversarial policy instead of the model (`hold`, `brake`, `throttle`, `noise`: they ignore
        /// `--model`), or the model with its sign flipped from ω 0.5 on (`omega-flip`).
        #[arg(long, value_enum)]
        adversary: Option<AdversaryArg>,
    },
    /// Print a policy's actions for one recorded scene (`{"omega": w, "reports": [...]}`) as JSON.
    Infer {
        /// Exported actor.
        #[arg(long, default_value = "onnx/pareto.onnx")]
        model: PathBuf,
        /// Scene file.
        #[arg(long)]
        scene: PathBuf,
        /// Inference backend.
        #[arg(long, value_enum, default_value_t = Backend::Native)]
        backend: Backend,
    },
    /// Build a scenario's SUMO network (netconvert) and write the intersection map made from its lane shapes.
    Map {
        /// Scenario.
        #[arg(long, value_enum)]
        scenario: ScenarioArg,
        /// Postcard map to write [default: <scenarios>/<scenario>/map.postcard].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Network to write [default: <scenarios>/<scenario>/<scenario>.net.xml].
        #[arg(long)]
        net: Option<PathBuf>,
        /// Directory holding the scenarios' plain-XML sources.
        #[arg(long, default_value = "sim-harness/scenarios")]
        scenarios: PathBuf,
        /// netconvert to run [default: $SUMO_HOME/bin, then a virtual environment's bin, then PATH].
        #[arg(long)]
        netconvert: Option<PathBuf>,
    },
    /// Evaluate a policy over an ω sweep in real SUMO; writes DIR/report.json, DIR/per_omega.csv and
    /// DIR/front.csv, keeps each finished job in DIR/jobs/ and reuses it on rerun.
    Eval {
        #[command(flatten)]
        sim: SimArgs,
        /// Number of ω values, linspace(0, 1, N).
        #[arg(long, default_value_t = 11)]
        omegas: usize,
        /// Episodes per ω (reference scenario).
        #[arg(long, default_value_t = 10, conflicts_with = "duration")]
        episodes: usize,
        /// Parallel SUMO runs [default: 2; with --gui, 1].
        #[arg(long)]
        jobs: Option<usize>,
        /// Output folder.
        #[arg(long, default_value = "results/eval")]
        out: PathBuf,
        /// Keep each job's SUMO files (DIR/sumo/<job>).
        #[arg(long)]
        keep: bool,
        /// Baselines to draw on the Pareto plot: a `baselines.json` written by `sim-harness baselines`.
        #[arg(long)]
        baselines: Option<PathBuf>,
        /// Print the summary as one JSON document on stdout (`sim_harness::eval::EvalSummary`) instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Compare an eval report with the paper's claims, the reference's numbers and `onnx/metrics.json`;
    /// exits 1 on a regression against `metrics.json`.
    Check {
        /// `report.json` written by `eval`.
        #[arg(long)]
        report: PathBuf,
        /// Committed expectations (skipped when the file does not exist).
        #[arg(long, default_value = "onnx/metrics.json")]
        metrics: PathBuf,
        /// First set the report's scenario's expectations in this file from the report (margins in
        /// `sim_harness::check`), keeping the other scenario's, then check against it.
        #[arg(long, value_name = "METRICS")]
        write_metrics: Option<PathBuf>,
        /// Print the verdict as one JSON document on stdout (`sim_harness::check::Verdict`) instead of text;
        /// the exit status is the same.
        #[arg(long)]
        json: bool,
    },
    /// Pick the fairest (smallest |Δ_F|) Pareto policy (paper definition) of an evaluation report whose mean
    /// petrol CO₂ and mean speed meet the limits; exits 2 when none does.
    Select {
        /// `report.json` written by `eval`.
        #[arg(long)]
        report: PathBuf,
        /// Largest mean petrol CO₂ rate, g/s.
        #[arg(long)]
        max_co2: f64,
        /// Smallest mean speed, m/s.
        #[arg(long)]
        min_speed: f64,
        /// Print the outcome as one JSON document on stdout (`sim_harness::eval::SelectSummary`; `selected` is
        /// null when none qualifies) instead of text; the exit status is the same.
        #[arg(long)]
        json: bool,
    },
    /// Run the baselines (SUMO priority, all-way stop, actuated traffic light; through the RSU with the shield
    /// on: FCFS reservations, and `shield_full_throttle`, the shield alone over a policy that always proposes
    /// full acceleration), print a table and write DIR/baselines.json (one row per baseline, each with the
    /// demand, duration and seed it ran at and the vehicles planned beside the trips completed).
    Baselines {
        /// `paper` only (continuous demand).
        #[arg(long, value_enum, default_value_t = ScenarioName::Paper)]
        scenario: ScenarioName,
        /// Simulated seconds.
        #[arg(long, default_value_t = 600.0, allow_negative_numbers = true)]
        duration: f64,
        /// Total demand of the paper scenario, veh/h (Poisson, split equally over the 12 movements), as for
        /// `run` and `eval`.
        #[arg(
            long,
            value_name = "VEH_PER_H",
            default_value_t = sim_harness::scenario::PAPER_VEHICLES_PER_HOUR,
            allow_negative_numbers = true
        )]
        demand: f64,
        /// Experiment seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Also run FCFS with the shield off.
        #[arg(long)]
        fcfs_no_shield: bool,
        /// Output folder.
        #[arg(long, default_value = "results/baselines")]
        out: PathBuf,
    },
    /// Plot the trainer's evaluation logs (CSV, one per seed; columns step, hypervolume, collisions,
    /// front_size): writes DIR/training_hypervolume.svg and DIR/training_crashes.svg, each seed faint, the mean
    /// over seeds at the steps all logs share and its 95 % confidence band.
    PlotTraining {
        /// A training log; repeat for each seed.
        #[arg(long = "log", required = true)]
        logs: Vec<PathBuf>,
        /// Steps between the points of the mean when the logs do not share their steps (each log is
        /// interpolated onto them) [default: the median spacing of the evaluations, to 2 digits].
        #[arg(long)]
        grid: Option<f64>,
        /// Output folder.
        #[arg(long, default_value = "results/training")]
        out: PathBuf,
    },
    /// Serve the closed loop to a learner over the binary protocol of sim-harness/PROTOCOL.md (length-prefixed
    /// postcard frames on stdin/stdout; logs on stderr).
    Serve {
        /// Speak the protocol on stdin/stdout (the only transport).
        #[arg(long)]
        stdio: bool,
        /// Folder for the episodes' scenario files and SUMO output [default: a fresh temporary folder,
        /// removed at exit].
        #[arg(long)]
        work_dir: Option<PathBuf>,
        /// Smallest acceleration an action may advise, m/s² (the exported actor's `rsu.a_min`).
        #[arg(long, default_value_t = -5.0, allow_negative_numbers = true)]
        a_min: f32,
        /// Largest acceleration an action may advise, m/s² (the exported actor's `rsu.a_max`).
        #[arg(long, default_value_t = 5.0, allow_negative_numbers = true)]
        a_max: f32,
        /// How to talk to SUMO, as for `run`: `traci` or `libsumo` (SUMO inside this process: a faster step and
        /// episode start; needs a build with `--features libsumo`; whatever SUMO prints on stdout is sent to
        /// stderr, away from the protocol).
        #[arg(long, value_enum, default_value_t = SumoCoupling::Traci)]
        sumo: SumoCoupling,
        /// Run every episode in sumo-gui (TraCI only), started at once and closed at each episode's end: how
        /// the Python env's `render_mode="human"` shows an episode.
        #[arg(long)]
        gui: bool,
    },
}

#[derive(Serialize)]
struct Action {
    vehicle_id: u32,
    /// The policy's raw output, m/s².
    policy_accel_mps2: f32,
    /// What the shield lets out: a number, or null for "use local planning".
    advised_accel_mps2: Option<f32>,
    /// Why the vehicle plans locally, if it does.
    local_planning: Option<String>,
}

#[derive(Serialize)]
struct InferOutput {
    backend: String,
    omega: f32,
    actions: Vec<Action>,
    /// Reports beyond capacity (farthest from the junction), told to plan locally.
    over_capacity: Vec<u32>,
}

fn run(cli: Cli) -> Result<(), String> {
    match cli.command {
        Command::Weights { model, out } => {
            let file = OnnxFile::read(&model).map_err(|e| format!("{}: {e}", model.display()))?;
            let weights = file.weights().map_err(|e| format!("{}: {e}", model.display()))?;
            let contract: u8 = file.number("rsu.contract_version").map_err(|e| e.to_string())?;
            let blob = weights.to_blob(contract);
            write_atomically(&out, &blob).map_err(|e| format!("writing {}: {e}", out.display()))?;
            eprintln!("wrote {} ({} bytes) from {}", out.display(), blob.len(), model.display());
        }
        Command::GoldenScenes { out } => {
            let golden = scenes::golden_scenes(&IntersectionMap::paper())?;
            let json = serde_json::to_string(&golden).map_err(|e| e.to_string())?;
            write_atomically(&out, json.as_bytes()).map_err(|e| format!("writing {}: {e}", out.display()))?;
            eprintln!("wrote {} scenes to {}", golden.scenes.len(), out.display());
        }
        Command::Run { sim, omega, out, liveness, adversary } => {
            if !(0.0..=1.0).contains(&omega) {
                return Err(format!("--omega must lie in [0, 1], got {omega}"));
            }
            sim.validate()?;
            let spec = match sim.scenario {
                ScenarioName::Paper => ScenarioSpec::paper_with(sim.duration, sim.demand),
                ScenarioName::Reference => ScenarioSpec::reference(),
            };
            let config = LoopConfig {
                spec,
                seed: sim.seed,
                omega,
                shield: sim.shield == OnOff::On,
                work_dir: out.join("sumo"),
                gui: sim.gui,
                coupling: sim.coupling(),
                liveness: liveness == OnOff::On,
            };
            let policy = load_policy(&sim.model, sim.backend, Some(sim.scenario))?;
            let instance = policy.instance()?;
            let instance = match adversary {
                Some(adversary) => adversary.policy(instance, sim.seed),
                None => instance,
            };
            let result = closed_loop::run(&config, instance)
                .map_err(|e| format!("run at ω {omega} (seed {}, {} veh/h): {e}", sim.seed, sim.demand))?;
            let demand = (sim.scenario == ScenarioName::Paper).then_some(sim.demand);
            write_run(&out, &result, demand, adversary.map(AdversaryArg::name))?;
            if let Some(t) = result.stalled_at_s {
                eprintln!(
                    "sim-harness: warning: the run stalled at t = {t:.1} s: no trip finished for {} s with {} vehicles \
                     in the network (their state and last advice: {})",
                    closed_loop::STALL_AFTER_S,
                    result.stall_forensics.len(),
                    out.join("stall.csv").display()
                );
            }
            println!(
                "{} steps in {:.1} s ({:.0} steps/s); {} planned, {} departed, {} trips, mean travel time {}, CO2 per petrol trip {}, Δ_F {}, {} collisions, {} liveness fallbacks; wrote {}",
                result.steps,
                result.wall_s,
                result.steps as f64 / result.wall_s.max(1e-9),
                result.planned,
                result.departed,
                result.trips.len(),
                fmt_opt(result.mean_travel_time_s(), "s"),
                fmt_opt(result.co2_per_petrol_trip_g(), "g"),
                fmt_opt(result.fairness_gap_s(), "s"),
                result.collisions,
                result.liveness_entries,
                out.display()
            );
        }
        Command::Infer { model, scene, backend } => {
            let text = std::fs::read_to_string(&scene).map_err(|e| format!("{}: {e}", scene.display()))?;
            let scene_value: scenes::Scene =
                serde_json::from_str(&text).map_err(|e| format!("{}: not a scene: {e}", scene.display()))?;
            let map = IntersectionMap::paper();
            let graph = scenes::scene_graph(&map, &scene_value).map_err(|e| format!("{}: {e}", scene.display()))?;
            let mut proposed = [0.0f32; N_MAX];
            let loaded = load_policy(&model, backend, None)?;
            let mut policy = loaded.instance()?;
            policy.infer(&graph, &mut proposed)?;
            let bounds = Policy::<N_MAX, E_MAX>::bounds(&policy);
            let mut shield =
                Box::new(Shield::<N_MAX>::new(ShieldConfig::new(map.speed_limit_mps(), bounds.0, bounds.1)));
            let mut verdicts = [Verdict::Advise(0.0); N_MAX];
            shield.check(&map, &graph, &proposed, &mut verdicts);
            let actions = graph
                .nodes()
                .iter()
                .enumerate()
                .map(|(slot, node)| Action {
                    vehicle_id: node.vehicle.id,
                    policy_accel_mps2: proposed[slot],
                    advised_accel_mps2: match verdicts[slot] {
                        Verdict::Advise(a) => Some(a),
                        Verdict::LocalPlanning(_) => None,
                    },
                    local_planning: match verdicts[slot] {
                        Verdict::Advise(_) => None,
                        Verdict::LocalPlanning(reason) => Some(format!("{reason:?}")),
                    },
                })
                .collect();
            let kept: Vec<u32> = graph.nodes().iter().map(|n| n.vehicle.id).collect();
            let over_capacity =
                scene_value.reports.iter().map(|r| r.vehicle_id).filter(|id| !kept.contains(id)).collect();
            let out =
                InferOutput { backend: backend.label().to_string(), omega: graph.omega(), actions, over_capacity };
            println!("{}", serde_json::to_string_pretty(&out).map_err(|e| e.to_string())?);
        }
        Command::Eval { sim, omegas, episodes, jobs, out, keep, baselines, json } => {
            if sim.gui {
                let ignored = jobs.filter(|&j| j > 1).map(|j| format!(" (--jobs {j} ignored)")).unwrap_or_default();
                eprintln!("[eval] --gui: the jobs run one at a time in sumo-gui, finished ones are rerun{ignored}");
            }
            sim.validate()?;
            let jobs = if sim.gui { 1 } else { jobs.unwrap_or(2) };
            let baselines = read_baselines(baselines.as_deref())?;
            // Rows without a recorded demand ran the paper's.
            let paper = sim_harness::scenario::PAPER_VEHICLES_PER_HOUR;
            let elsewhere: Vec<String> = baselines
                .iter()
                .filter(|b| b.demand_veh_h.unwrap_or(paper) != sim.demand)
                .map(|b| format!("{} at {} veh/h", b.name, b.demand_veh_h.unwrap_or(paper)))
                .collect();
            if sim.scenario == ScenarioName::Paper && !elsewhere.is_empty() {
                eprintln!(
                    "[eval] warning: the plotted baselines ran at another demand than this evaluation's {} veh/h: {}",
                    sim.demand,
                    elsewhere.join(", ")
                );
            }
            let config = EvalConfig {
                scenario: match sim.scenario {
                    ScenarioName::Paper => EvalScenario::Paper,
                    ScenarioName::Reference => EvalScenario::Reference,
                },
                omegas,
                episodes,
                duration_s: sim.duration,
                demand_veh_h: sim.demand,
                seed: sim.seed,
                backend: sim.backend.label().to_string(),
                model: model_label(&sim.model)?,
                shield: sim.shield == OnOff::On,
                jobs,
                out_dir: out.clone(),
                keep,
                gui: sim.gui,
                coupling: sim.coupling(),
            };
            let policy = load_policy(&sim.model, sim.backend, Some(sim.scenario))?;
            let report = eval::run_eval(&config, || policy.instance())?;
            for plot in eval::write_plots(&out, &report, &baselines)? {
                eprintln!("wrote {}", plot.display());
            }
            if json {
                let summary = eval::EvalSummary::new(&report, &out.join("report.json"));
                println!("{}", serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?);
                warn_stalled(&report);
            } else {
                print_eval_summary(&report, &out);
            }
        }
        Command::Check { report, metrics, write_metrics, json } => {
            let metrics = match write_metrics {
                Some(path) => {
                    let (report_value, _) = sim_harness::check::load(&report, &path)?;
                    let written = sim_harness::check::write_metrics(&path, &report_value)?;
                    let json = serde_json::to_string(&written).map_err(|e| e.to_string())?;
                    eprintln!("wrote {}: {json}", path.display());
                    path
                }
                None => metrics,
            };
            let (report_value, metrics_value) = sim_harness::check::load(&report, &metrics)?;
            let claims = sim_harness::check::check(&report_value, metrics_value.as_ref());
            let verdict = sim_harness::check::Verdict::new(&report, &metrics, metrics_value.is_some(), claims);
            if json {
                println!("{}", serde_json::to_string_pretty(&verdict).map_err(|e| e.to_string())?);
            } else {
                if !verdict.metrics_found {
                    println!("(no {}: only claims and reference numbers are checked)", metrics.display());
                }
                for c in &verdict.claims {
                    let guard = if c.regression_guard { " [regression guard]" } else { "" };
                    println!("{:<6} {}: {}{guard}", if c.holds { "holds" } else { "FAILS" }, c.claim, c.figure);
                }
            }
            let regressions = verdict.regressions;
            if regressions > 0 {
                return Err(format!("{regressions} regression(s) against {}", metrics.display()));
            }
        }
        Command::Select { report, max_co2, min_speed, json } => {
            let pareto = eval::read_pareto_records(&report)?;
            let outcome = eval::select(&pareto, max_co2, min_speed);
            if json {
                let summary = eval::SelectSummary::new(&pareto, max_co2, min_speed, &outcome);
                println!("{}", serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?);
                if outcome.is_err() {
                    std::process::exit(2);
                }
                return Ok(());
            }
            match outcome {
                Ok(selection) => {
                    let r = &selection.record;
                    println!(
                        "selected ω = {:.4}: mean speed {}, mean petrol CO2 {}, Δ_F {}, mean travel time {}, {} collisions",
                        r.omega,
                        fmt_opt(r.mean_speed_mps, "m/s"),
                        fmt_opt(r.mean_petrol_co2_g_s, "g/s"),
                        fmt_opt(r.fairness_gap_s, "s"),
                        fmt_opt(r.mean_travel_time_s, "s"),
                        r.collisions
                    );
                    println!(
                        "why: of {} Pareto policies, {} have mean petrol CO2 <= {max_co2} g/s and mean speed >= {min_speed} m/s; \
                         this one has the smallest |Δ_F| among them",
                        selection.considered, selection.qualified
                    );
                }
                Err(none) => {
                    eprintln!(
                        "no Pareto policy of {} has mean petrol CO2 <= {max_co2} g/s and mean speed >= {min_speed} m/s",
                        report.display()
                    );
                    if none.closest.is_empty() {
                        eprintln!("(the report's Pareto front is empty)");
                    } else {
                        eprintln!("closest misses:");
                    }
                    for (r, why) in &none.closest {
                        eprintln!("  ω = {:.4}: {why}", r.omega);
                    }
                    std::process::exit(2);
                }
            }
        }
        Command::Map { scenario, out, net, scenarios, netconvert } => {
            let scenario = Scenario::from(scenario);
            let netconvert = match netconvert {
                Some(path) => path,
                None => sumo_map::locate_netconvert().map_err(|e| e.to_string())?,
            };
            let out = out.unwrap_or_else(|| scenario.map(&scenarios));
            let net = net.unwrap_or_else(|| scenario.net(&scenarios));
            let built = sumo_map::build_scenario(&netconvert, &scenarios, scenario, &net).map_err(|e| e.to_string())?;
            let bytes = built.to_postcard().map_err(|e| e.to_string())?;
            write_atomically(&out, &bytes).map_err(|e| format!("writing {}: {e}", out.display()))?;
            print_map_summary(scenario, &built);
            eprintln!(
                "wrote {} and {} ({} bytes) with {}",
                net.display(),
                out.display(),
                bytes.len(),
                netconvert.display()
            );
        }
        Command::Baselines { scenario, duration, demand, seed, fcfs_no_shield, out } => {
            run_baselines(scenario, duration, demand, seed, fcfs_no_shield, &out)?;
        }
        Command::PlotTraining { logs, grid, out } => {
            let plots = sim_harness::training::plot_training(&logs, grid, &out)?;
            for note in &plots.notes {
                eprintln!("note: {note}");
            }
            for log in &plots.logs {
                let last = log.steps.len() - 1;
                println!(
                    "{}: {} evaluations, last at step {}: hypervolume {:.4}, {} collisions, front size {}",
                    log.path.display(),
                    log.steps.len(),
                    log.steps[last],
                    log.hypervolume[last],
                    log.collisions[last],
                    log.front_size[last]
                );
            }
            for path in &plots.written {
                eprintln!("wrote {}", path.display());
            }
        }
        Command::Serve { stdio, work_dir, a_min, a_max, sumo, gui } => {
            if !stdio {
                return Err("serve: only --stdio is supported".into());
            }
            if !(a_min.is_finite() && a_max.is_finite() && a_min < 0.0 && a_max > 0.0) {
                return Err(format!("serve: bounds [{a_min}, {a_max}] must be finite with a_min < 0 < a_max"));
            }
            if gui && sumo == SumoCoupling::Libsumo {
                return Err("serve: --gui needs --sumo traci (libsumo has no GUI)".into());
            }
            let coupling = sumo.coupling();
            let output = serve_output(coupling)?;
            let temporary = work_dir.is_none();
            let work_dir = work_dir
                .unwrap_or_else(|| std::env::temp_dir().join(format!("sim-harness-serve-{}", std::process::id())));
            let options = sim_harness::serve::ServeOptions { work_dir: work_dir.clone(), a_min, a_max, coupling, gui };
            let mut input = std::io::stdin().lock();
            let mut output = std::io::BufWriter::new(output);
            let served = sim_harness::serve::serve(&mut input, &mut output, &options);
            if temporary {
                let _ = std::fs::remove_dir_all(&work_dir);
            }
            served?;
        }
    }
    Ok(())
}

/// Where `serve --stdio` writes its frames: stdout itself over TraCI (SUMO is a child with its own output), the
/// original stdout with descriptor 1 sent to stderr when SUMO runs in this process (`libsumo::divert_stdout`).
fn serve_output(coupling: Coupling) -> Result<Box<dyn std::io::Write>, String> {
    match coupling {
        Coupling::Traci => Ok(Box::new(std::io::stdout().lock())),
        #[cfg(feature = "libsumo")]
        Coupling::Libsumo => sumo_traci::libsumo::divert_stdout()
            .map(|file| Box::new(file) as Box<dyn std::io::Write>)
            .map_err(|e| format!("serve: diverting stdout away from the protocol: {e}")),
        #[cfg(not(feature = "libsumo"))]
        Coupling::Libsumo => Err(format!("serve: {}", closed_loop::LIBSUMO_NOT_BUILT)),
    }
}

/// The `baselines` subcommand.
fn run_baselines(
    scenario: ScenarioName,
    duration: f64,
    demand: f64,
    seed: u64,
    fcfs_no_shield: bool,
    out: &std::path::Path,
) -> Result<(), String> {
    use sim_harness::baselines::{self, BaselineResult};
    use sim_harness::scenario::JunctionControl;
    if scenario != ScenarioName::Paper {
        return Err("baselines need the paper's continuous demand (--scenario paper)".into());
    }
    check_duration(duration)?;
    check_demand(demand)?;
    let spec = ScenarioSpec::paper_with(duration, demand);
    let mut rows: Vec<BaselineResult> = Vec::new();
    for control in [JunctionControl::Priority, JunctionControl::AllwayStop, JunctionControl::TrafficLightActuated] {
        rows.push(baselines::run_sumo_baseline(control, &spec, seed, &out.join(control.name()))?);
    }
    rows.push(baselines::run_fcfs_baseline(&spec, seed, true, &out.join("fcfs"))?);
    rows.push(baselines::run_shield_full_throttle_baseline(&spec, seed, &out.join("shield_full_throttle"))?);
    if fcfs_no_shield {
        rows.push(baselines::run_fcfs_baseline(&spec, seed, false, &out.join("fcfs_no_shield"))?);
    }
    let f = |v: Option<f64>| v.map_or_else(|| "n/a".to_string(), |v| format!("{v:.2}"));
    println!("paper scenario, {demand} veh/h, {duration} s, seed {seed}");
    println!(
        "{:<24} {:>7} {:>6} {:>7} {:>9} {:>9} {:>12} {:>11} {:>9} {:>8} {:>10}",
        "baseline",
        "planned",
        "trips",
        "served",
        "mean TT",
        "p95 TT",
        "CO2/petrol",
        "petrol g/s",
        "v m/s",
        "Δ_F s",
        "collisions"
    );
    for r in &rows {
        println!(
            "{:<24} {:>7} {:>6} {:>7} {:>9} {:>9} {:>12} {:>11} {:>9} {:>8} {:>10}",
            r.name,
            r.planned.map_or_else(|| "n/a".to_string(), |p| p.to_string()),
            r.trips,
            r.served().map_or_else(|| "n/a".to_string(), |s| format!("{:.1}%", 100.0 * s)),
            f(r.mean_travel_time_s),
            f(r.p95_travel_time_s),
            f(r.co2_per_petrol_trip_g),
            f(r.mean_petrol_co2_g_s),
            f(r.mean_speed_mps),
            f(r.fairness_gap_s),
            r.collisions
        );
    }
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let path = out.join("baselines.json");
    let json = serde_json::to_string_pretty(&rows).map_err(|e| e.to_string())?;
    write_atomically(&path, json.as_bytes()).map_err(|e| format!("writing {}: {e}", path.display()))?;
    eprintln!("wrote {}", path.display());
    Ok(())
}

fn print_map_summary(scenario: Scenario, built: &sumo_map::SumoMap) {
    let map = &built.map;
    println!("scenario {}: {} paths, speed limit {} m/s", scenario.name(), map.path_count(), map.speed_limit_mps());
    println!("path  from exit turn      entry_m  exit_m  length_m  lanes");
    for id in 0..map.path_count() as u8 {
        let Some(p) = map.path(id) else { continue };
        let lanes = built.lanes.get(id as usize).map(|l| l.join(" ")).unwrap_or_default();
        println!(
            "{id:>4}  {:>4} {:>4} {:<8} {:>8.2} {:>7.2} {:>9.2}  {lanes}",
            sumo_map::ARMS[p.approach as usize % 4],
            sumo_map::ARMS[p.exit as usize % 4],
            format!("{:?}", p.turn),
            p.entry_m,
            p.exit_m,
            p.length_m
        );
    }
    let crossings = map.conflicts().iter().filter(|c| c.kind == ConflictKind::Crossing).count();
    println!(
        "{} conflicts ({crossings} crossings, {} merges)",
        map.conflicts().len(),
        map.conflicts().len() - crossings
    );
    for c in map.conflicts() {
        let kind = format!("{:?}", c.kind);
        let shape = match c.kind {
            ConflictKind::Crossing => format!("angle {:>5.1}°", c.angle_rad.to_degrees()),
            ConflictKind::Merge => format!("bodies touch {:.1} m before", c.overlap_m),
        };
        println!("  {:>2} x {:>2}  {kind:<8}  s_a {:>7.2}  s_b {:>7.2}  {shape}", c.path_a, c.path_b, c.s_a_m, c.s_b_m);
    }
}

fn print_eval_summary(report: &eval::Report, out: &std::path::Path) {
    let front = &report.fronts.paper;
    println!(
        "{} ω, {} jobs run, {} reused, {:.1} s; paper front: {} policies, HV {:.4} (ref {:?}); reference front: {} policies, HV {:.4}",
        report.records.len(),
        report.jobs_run,
        report.jobs_reused,
        report.wall_s,
        front.indices.len(),
        front.hypervolume,
        front.hv_reference,
        report.fronts.reference.indices.len(),
        report.fronts.reference.hypervolume
    );
    for (rank, &i) in front.indices.iter().enumerate() {
        let r = &report.records[i];
        let cluster = report.clusters.labels.get(rank).and_then(|&l| report.clusters.names.get(l));
        println!(
            "  ω {:.3}: speed {}, petrol CO2 {}, Δ_F {}, {} collisions [{}]",
            r.omega,
            fmt_opt(r.mean_speed_mps, "m/s"),
            fmt_opt(r.mean_petrol_co2_g_s, "g/s"),
            fmt_opt(r.fairness_gap_s, "s"),
            r.collisions,
            cluster.map_or("", String::as_str)
        );
    }
    warn_stalled(report);
    println!("wrote {}", out.join("report.json").display());
}

/// Warns on stderr of every ω with stalled episodes.
fn warn_stalled(report: &eval::Report) {
    for r in report.records.iter().filter(|r| r.stalled_episodes > 0) {
        eprintln!(
            "sim-harness: warning: ω {:.3}: {} of {} episodes stalled (no trip finished for {} s with vehicles in the \
             network; `run` at that ω writes their state to stall.csv)",
            r.omega,
            r.stalled_episodes,
            r.episodes,
            closed_loop::STALL_AFTER_S
        );
    }
}

/// Reads a `baselines.json` (from `sim-harness baselines`), if one is given.
fn read_baselines(path: Option<&std::path::Path>) -> Result<Vec<sim_harness::baselines::BaselineResult>, String> {
    let Some(path) = path else { return Ok(Vec::new()) };
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    serde_json::from_str(&text).map_err(|e| format!("{}: not a baselines.json: {e}", path.display()))
}

fn fmt_opt(value: Option<f64>, unit: &str) -> String {
    value.map_or_else(|| "n/a".to_string(), |v| format!("{v:.2} {unit}"))
}

/// Writes run.json (summary and trips), trips.csv, steps.csv, collisions.csv (what the RSU told each
/// colliding vehicle over the 3 s before; only the header without a collision), stall.csv (every vehicle
/// in the network when the run stalled, if it did) and stall_history.csv (every decision from
/// [`closed_loop::STALL_LEAD_S`] before the last finished trip up to the stall), each atomically.
fn write_run(
    out: &std::path::Path,
    r: &closed_loop::RunResult,
    demand_veh_h: Option<f64>,
    adversary: Option<&str>,
) -> Result<(), String> {
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let summary = serde_json::json!({
        "omega": r.omega,
        "demand_veh_h": demand_veh_h,
        "shield": r.shield,
        "steps": r.steps,
        "wall_s": r.wall_s,
        "collisions": r.collisions,
        "stalled_at_s": r.stalled_at_s,
        "adversary": adversary,
        "planned": r.planned,
        "departed": r.departed,
        "trips": r.trips.len(),
        "mean_travel_time_s": r.mean_travel_time_s(),
        "co2_per_petrol_trip_g": r.co2_per_petrol_trip_g(),
        "fairness_gap_s": r.fairness_gap_s(),
        "advisories": {
            "advised": r.advised,
            "substituted_by_the_shield": r.substituted,
            "deferred_by_the_shield": r.deferred,
            "held_in_junction_by_the_shield": r.held_in_junction,
            "local_planning": r.local_planning,
        },
        "liveness": {
            "enabled": r.liveness,
            "fallback_entries": r.liveness_entries,
            "junction_stalls": r.liveness_junction_stalls,
            "fallback_vehicle_steps": r.liveness_vehicle_steps,
            "concerned_vehicle_steps": r.liveness_concerned_steps,
        },
        "mean_reward": {
            "efficiency": mean(r.step_records.iter().map(|s| s.reward.efficiency)),
            "environment": mean(r.step_records.iter().map(|s| s.reward.environment)),
            "safety": mean(r.step_records.iter().map(|s| s.reward.safety)),
            "omega": mean(r.step_records.iter().map(|s| s.reward_omega)),
        },
    });
    let write = |name: &str, text: String| write_output(out, name, &text);
    write("run.json", serde_json::to_string_pretty(&summary).map_err(|e| e.to_string())?)?;
    let trips = csv("vehicle,petrol,planned_depart_s,arrival_s,travel_time_s,co2_mg", &r.trips, |t| {
        format!(
            "{},{},{:.1},{:.1},{:.2},{:.1}",
            t.vehicle,
            t.petrol,
            t.planned_depart_s,
            t.arrival_s,
            t.travel_time_s(),
            t.co2_mg
        )
    });
    write("trips.csv", trips)?;
    // decision_us last: it is this machine's timing, every other column is the simulation's.
    let steps_header =
        "time_s,vehicles,advised,mean_speed_mps,petrol_co2_mg,collisions,r_eff,r_env,r_saf,r_omega,decision_us";
    let steps = csv(steps_header, &r.step_records, |s| {
        format!(
            "{:.1},{},{},{:.4},{:.2},{},{:.6},{:.6},{},{:.6},{:.1}",
            s.time_s,
            s.vehicles,
            s.advised,
            s.mean_speed_mps,
            s.petrol_co2_mg,
            s.collisions,
            s.reward.efficiency,
            s.reward.environment,
            s.reward.safety,
            s.reward_omega,
            s.decision_us
        )
    });
    write("steps.csv", steps)?;
    let control_header = "time_s,vehicle,lane,lane_position_m,speed_mps,accel_mps2,local_planning";
    let control_line = |c: &closed_loop::ControlRecord| {
        let accel = c.accel_mps2.map_or_else(String::new, |a| format!("{a:.3}"));
        let reason = c.local_planning.as_deref().unwrap_or("");
        format!("{:.1},{},{},{:.2},{:.2},{accel},{reason}", c.time_s, c.vehicle, c.lane, c.lane_position_m, c.speed_mps)
    };
    write("collisions.csv", csv(control_header, &r.collision_forensics, control_line))?;
    write("stall.csv", csv(control_header, &r.stall_forensics, control_line))?;
    write("stall_history.csv", csv(control_header, &r.stall_history, control_line))
}

fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    (n > 0).then(|| sum / n as f64)
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sim-harness: error: {e}");
            ExitCode::FAILURE
        }
    }
}
