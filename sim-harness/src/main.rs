//! `sim-harness`: host tools around the RSU runtime.
//!
//! - `weights`: copy the actor's parameters out of an ONNX file into the postcard blob that firmware embeds;
//! - `golden-scenes`: write the golden input scenes, built by the Rust graph builder;
//! - `infer`: run a policy on one recorded scene and print its actions as JSON.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use rsu_runtime::graph::N_MAX;
use rsu_runtime::map::IntersectionMap;
use rsu_runtime::model::{NativeActor, Policy};
use rsu_runtime::onnx::{OnnxFile, write_atomically};
use rsu_runtime::shield::{Shield, ShieldConfig, Verdict};
use rsu_runtime::tract::TractPolicy;
use serde::Serialize;

use sim_harness::scenes;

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
        Command::Infer { model, scene, backend } => {
            let text = std::fs::read_to_string(&scene).map_err(|e| format!("{}: {e}", scene.display()))?;
            let scene_value: scenes::Scene =
                serde_json::from_str(&text).map_err(|e| format!("{}: not a scene: {e}", scene.display()))?;
            let map = IntersectionMap::paper();
            let graph = scenes::scene_graph(&map, &scene_value).map_err(|e| format!("{}: {e}", scene.display()))?;
            let mut proposed = [0.0f32; N_MAX];
            let bounds = match backend {
                Backend::Native => {
                    let file = OnnxFile::read(&model).map_err(|e| format!("{}: {e}", model.display()))?;
                    let weights = file.weights().map_err(|e| format!("{}: {e}", model.display()))?;
                    let mut actor = Box::new(NativeActor::<N_MAX>::new(weights.view()));
                    let Ok(()) = actor.infer(&graph, &mut proposed);
                    Policy::<N_MAX, { rsu_runtime::graph::E_MAX }>::bounds(&*actor)
                }
                Backend::Tract => {
                    let mut policy = TractPolicy::from_path(&model).map_err(|e| format!("{}: {e}", model.display()))?;
                    policy.infer(&graph, &mut proposed).map_err(|e| format!("tract: {e:#}"))?;
                    Policy::<N_MAX, { rsu_runtime::graph::E_MAX }>::bounds(&policy)
                }
            };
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
            let out = InferOutput {
                backend: format!("{backend:?}").to_lowercase(),
                omega: graph.omega(),
                actions,
                over_capacity,
            };
            println!("{}", serde_json::to_string_pretty(&out).map_err(|e| e.to_string())?);
        }
    }
    Ok(())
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
