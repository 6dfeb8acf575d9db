//! The command line: one module per subcommand, each with its flags (`Args`) and its `run`; the flags several
//! subcommands share ([`args`]) and the model loading ([`policy`]) are written once. Errors are strings here
//! only: [`main`] prints them as `sim-harness: error: …` and exits with the status [`Failure`] names.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod args;
mod baselines;
mod check;
mod eval;
mod golden_scenes;
mod infer;
mod map;
mod plot_training;
mod policy;
mod run;
mod select;
mod serve;
mod weights;

/// The exit statuses, as `--help` lists them.
const EXIT_STATUS_HELP: &str = "\
Exit status:
  0  success
  1  an error: bad input or options, a model that breaks the contract, SUMO that failed or died
  2  a bad command line (unknown option, missing or malformed value)
  3  check: a regression guard against metrics.json fails (with --require-claims, also a claim)
  4  select: no Pareto policy meets the limits

ω is the trade-off weight of R_ω = ω·R_eff + (1−ω)·R_env + R_saf: ω = 1 drives for speed (performance end),
ω = 0 for low petrol CO₂ (emission end); one model serves every ω.";

/// Why a subcommand did not succeed, and so the status the process exits with ([`EXIT_STATUS_HELP`]).
pub(crate) enum Failure {
    /// Bad input, a failed simulation, …: exit 1, the message printed as an error.
    Error(String),
    /// `check`: a checked claim fails: exit 3, the message printed.
    Regression(String),
    /// `select`: nothing qualifies (the command has said why): exit 4.
    NothingQualifies,
}

impl From<String> for Failure {
    fn from(message: String) -> Self {
        Failure::Error(message)
    }
}

#[derive(Parser)]
#[command(
    name = "sim-harness",
    version,
    about = "Closed-loop harness and host tools for the RSU runtime",
    after_help = EXIT_STATUS_HELP
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write the native runtime's weight blob from an ONNX file.
    Weights(weights::Args),
    /// Write the golden input scenes (dense tensor contract) built from vehicle reports.
    GoldenScenes(golden_scenes::Args),
    /// One closed-loop run in real SUMO: every decision through the RSU runtime; writes DIR/run.json,
    /// DIR/trips.csv and DIR/steps.csv.
    Run(run::Args),
    /// Print a policy's actions for one recorded scene (`{"omega": w, "reports": [...]}`) as JSON.
    Infer(infer::Args),
    /// Build a scenario's SUMO network (netconvert) and write the intersection map made from its lane shapes.
    Map(map::Args),
    /// Evaluate a policy over an ω sweep in real SUMO; writes DIR/report.json, DIR/per_omega.csv and
    /// DIR/front.csv, keeps each finished job in DIR/jobs/ and reuses it on rerun.
    Eval(eval::Args),
    /// Compare an eval report with the paper's claims, the reference's numbers and `onnx/metrics.json`;
    /// exits 3 on a regression against `metrics.json` (with `--require-claims`, also on a failing claim).
    Check(check::Args),
    /// Pick the fairest (smallest |Δ_F|) Pareto policy (paper definition) of an evaluation report whose mean
    /// petrol CO₂ and mean speed meet the limits; exits 4 when none does.
    Select(select::Args),
    /// Run the baselines (SUMO priority, all-way stop, actuated traffic light; through the RSU with the shield
    /// on: FCFS reservations, and `shield_full_throttle`, the shield alone over a policy that always proposes
    /// full acceleration), print a table and write DIR/baselines.json (one row per baseline, each with the
    /// demand, duration and seed it ran at and the vehicles planned beside the trips completed).
    Baselines(baselines::Args),
    /// Plot the trainer's evaluation logs (CSV, one per seed; columns step, hypervolume, collisions,
    /// front_size): writes DIR/training_hypervolume.svg and DIR/training_crashes.svg, each seed faint, the mean
    /// over seeds at the steps all logs share and its 95 % confidence band.
    PlotTraining(plot_training::Args),
    /// Serve the closed loop to a learner over the binary protocol of sim-harness/PROTOCOL.md (length-prefixed
    /// postcard frames on stdin/stdout; logs on stderr).
    Serve(serve::Args),
}

fn run(cli: Cli) -> Result<(), Failure> {
    match cli.command {
        Command::Weights(args) => Ok(weights::run(args)?),
        Command::GoldenScenes(args) => Ok(golden_scenes::run(args)?),
        Command::Run(args) => Ok(run::run(args)?),
        Command::Infer(args) => Ok(infer::run(args)?),
        Command::Map(args) => Ok(map::run(args)?),
        Command::Eval(args) => Ok(eval::run(args)?),
        Command::Check(args) => check::run(args),
        Command::Select(args) => select::run(args),
        Command::Baselines(args) => Ok(baselines::run(args)?),
        Command::PlotTraining(args) => Ok(plot_training::run(args)?),
        Command::Serve(args) => Ok(serve::run(args)?),
    }
}

/// Parses the command line and runs the subcommand; a failure is printed on stderr and exits with its status
/// ([`EXIT_STATUS_HELP`]; clap exits 2 on a bad command line).
pub fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure::Error(e)) => {
            eprintln!("sim-harness: error: {e}");
            ExitCode::from(1)
        }
        Err(Failure::Regression(e)) => {
            eprintln!("sim-harness: {e}");
            ExitCode::from(3)
        }
        Err(Failure::NothingQualifies) => ExitCode::from(4),
    }
}
