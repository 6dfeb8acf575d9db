//! The command line: one module per subcommand, each with its flags (`Args`) and its `run`; the flags several
//! subcommands share ([`args`]) and the model loading ([`policy`]) are written once. Errors are strings here
//! only: [`main`] prints them as `sim-harness: error: …` and exits 1.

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

#[derive(Parser)]
#[command(name = "sim-harness", version, about = "Closed-loop harness and host tools for the RSU runtime")]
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
    /// exits 1 on a regression against `metrics.json`.
    Check(check::Args),
    /// Pick the fairest (smallest |Δ_F|) Pareto policy (paper definition) of an evaluation report whose mean
    /// petrol CO₂ and mean speed meet the limits; exits 2 when none does.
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

fn run(cli: Cli) -> Result<(), String> {
    match cli.command {
        Command::Weights(args) => weights::run(args),
        Command::GoldenScenes(args) => golden_scenes::run(args),
        Command::Run(args) => run::run(args),
        Command::Infer(args) => infer::run(args),
        Command::Map(args) => map::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Check(args) => check::run(args),
        Command::Select(args) => select::run(args),
        Command::Baselines(args) => baselines::run(args),
        Command::PlotTraining(args) => plot_training::run(args),
        Command::Serve(args) => serve::run(args),
    }
}

/// Parses the command line and runs the subcommand; an error is printed on stderr and exits 1.
pub fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sim-harness: error: {e}");
            ExitCode::FAILURE
        }
    }
}
