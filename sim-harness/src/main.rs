//! `sim-harness`: host tools around the RSU runtime.
//!
//! - `weights`: copy the actor's parameters out of an ONNX file into the postcard blob that firmware embeds;
//! - `golden-scenes`: write the golden input scenes, built by the Rust graph builder;
//! - `infer`: run a policy on one recorded scene and print its actions as JSON;
//! - `map`: build a scenario's SUMO network with netconvert and write its intersection map (postcard);
//! - `run`: one closed-loop run in real SUMO, every decision through the RSU runtime;
//! - `eval`: evaluate a policy over an ω sweep in real SUMO (Pareto fronts, hypervolumes, clusters, Δ_F trend);
//! - `select`: pick the fairest Pareto policy of an evaluation report within CO₂ and speed limits;
//! - `check`: a report against the paper's claims and `onnx/metrics.json` (`--write-metrics` sets it from a report);
//! - `baselines`: SUMO's junction controls and the RSU's FCFS and shield-only baselines;
//! - `plot-training`: the trainer's per-seed evaluation logs as curves with the mean and its 95 % band;
//! - `serve --stdio`: the closed loop as a learner's environment over the protocol of `PROTOCOL.md`.
//!
//! Each subcommand is a module of `cli/`.

use std::process::ExitCode;

mod cli;

fn main() -> ExitCode {
    cli::main()
}
