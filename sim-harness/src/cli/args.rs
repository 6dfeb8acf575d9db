//! The flags and value types that several subcommands share, declared once so that they read them alike.

use std::path::PathBuf;

use clap::ValueEnum;
use sim_harness::closed_loop::Coupling;
use sim_harness::eval::EvalScenario;
use sim_harness::scenario::{PAPER_VEHICLES_PER_HOUR, ScenarioSpec};
use sim_harness::sumo_map::Scenario;

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum Backend {
    /// The no_std runtime's own RGCN.
    Native,
    /// The ONNX file through tract.
    Tract,
}

impl Backend {
    /// The name recorded in reports and printed by `infer`.
    pub fn label(self) -> &'static str {
        match self {
            Backend::Native => "native",
            Backend::Tract => "tract",
        }
    }
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum ScenarioArg {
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
pub enum ScenarioName {
    /// The paper's setting.
    Paper,
    /// The reference code's setting.
    Reference,
}

impl ScenarioName {
    /// The name a model's provenance records.
    pub fn name(self) -> &'static str {
        match self {
            ScenarioName::Paper => "paper",
            ScenarioName::Reference => "reference",
        }
    }
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum SumoCoupling {
    /// SUMO as a child process over TraCI.
    Traci,
    /// SUMO in this process through libsumo.
    Libsumo,
}

impl SumoCoupling {
    pub fn coupling(self) -> Coupling {
        match self {
            SumoCoupling::Traci => Coupling::Traci,
            SumoCoupling::Libsumo => Coupling::Libsumo,
        }
    }
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Eq, Debug)]
pub enum OnOff {
    On,
    Off,
}

// `--model` (`weights`, `infer`, `run`, `eval`). Plain comments on these flattened structs: a doc comment
// would become the subcommand's about text.
#[derive(clap::Args)]
pub struct ModelArg {
    /// Exported actor.
    #[arg(long, default_value = "onnx/pareto.onnx")]
    pub model: PathBuf,
}

// `--backend` (`infer`, `run`, `eval`).
#[derive(clap::Args)]
pub struct BackendArg {
    /// Inference backend.
    #[arg(long, value_enum, default_value_t = Backend::Native)]
    pub backend: Backend,
}

// `--seed` (`run`, `eval`, `baselines`).
#[derive(clap::Args)]
pub struct SeedArg {
    /// Experiment seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

// The flags `run` and `eval` share.
#[derive(clap::Args)]
pub struct SimArgs {
    #[command(flatten)]
    pub model: ModelArg,
    /// `paper` (continuous 1200 veh/h) or `reference` (4-vehicle episodes: one for `run`, `--episodes` per ω
    /// for `eval`).
    #[arg(long, value_enum, default_value_t = ScenarioName::Paper)]
    pub scenario: ScenarioName,
    /// Simulated seconds per run (paper scenario).
    #[arg(long, default_value_t = 300.0, allow_negative_numbers = true)]
    pub duration: f64,
    /// Total demand of the paper scenario, veh/h (Poisson, split equally over the 12 movements).
    #[arg(long, value_name = "VEH_PER_H", default_value_t = PAPER_VEHICLES_PER_HOUR, allow_negative_numbers = true)]
    pub demand: f64,
    #[command(flatten)]
    pub seed: SeedArg,
    #[command(flatten)]
    pub backend: BackendArg,
    /// Safety shield.
    #[arg(long, value_enum, default_value_t = OnOff::On)]
    pub shield: OnOff,
    /// Watch it in sumo-gui (`eval` then runs its jobs one at a time and reruns finished ones).
    #[arg(long)]
    pub gui: bool,
    /// How to talk to SUMO: `traci` (a child process over TCP) or `libsumo` (SUMO inside this process, no
    /// socket, ~10 ms instead of ~200 ms to start one; `eval` then runs its jobs one at a time). Needs a build
    /// with `--features libsumo`. Same traffic either way.
    #[arg(long, value_enum, default_value_t = SumoCoupling::Traci)]
    pub sumo: SumoCoupling,
}

impl SimArgs {
    pub fn coupling(&self) -> Coupling {
        self.sumo.coupling()
    }

    pub fn shield(&self) -> bool {
        self.shield == OnOff::On
    }

    /// Checks `--duration` and `--demand` (each must be a positive number).
    pub fn validate(&self) -> Result<(), String> {
        check_duration(self.duration)?;
        check_demand(self.demand)?;
        if self.scenario == ScenarioName::Reference && self.demand != PAPER_VEHICLES_PER_HOUR {
            return Err("--demand applies to the paper scenario (the reference runs 4-vehicle episodes)".into());
        }
        Ok(())
    }

    /// The scenario one `run` drives.
    pub fn spec(&self) -> ScenarioSpec {
        match self.scenario {
            ScenarioName::Paper => ScenarioSpec::paper_with(self.duration, self.demand),
            ScenarioName::Reference => ScenarioSpec::reference(),
        }
    }

    /// The scenario an `eval` sweeps.
    pub fn eval_scenario(&self) -> EvalScenario {
        match self.scenario {
            ScenarioName::Paper => EvalScenario::Paper,
            ScenarioName::Reference => EvalScenario::Reference,
        }
    }
}

/// Checks a `--duration`: a positive number of seconds.
pub fn check_duration(duration: f64) -> Result<(), String> {
    if duration.is_finite() && duration > 0.0 {
        Ok(())
    } else {
        Err(format!("--duration must be a positive number of seconds, got {duration}"))
    }
}

/// Checks a `--demand`: a positive number of vehicles per hour.
pub fn check_demand(demand: f64) -> Result<(), String> {
    if demand.is_finite() && demand > 0.0 {
        Ok(())
    } else {
        Err(format!("--demand must be a positive number of vehicles per hour, got {demand}"))
    }
}

/// A figure with its unit, or `n/a`.
pub fn fmt_opt(value: Option<f64>, unit: &str) -> String {
    value.map_or_else(|| "n/a".to_string(), |v| format!("{v:.2} {unit}"))
}
