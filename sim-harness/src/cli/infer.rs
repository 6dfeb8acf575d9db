//! `infer`: a policy's actions for one recorded scene, as JSON.

use std::path::PathBuf;

use rsu_runtime::graph::{E_MAX, N_MAX};
use rsu_runtime::map::IntersectionMap;
use rsu_runtime::model::Policy;
use rsu_runtime::shield::{Shield, ShieldConfig, Verdict};
use serde::Serialize;
use sim_harness::scenes;

use super::args::{BackendArg, ModelArg};
use super::policy::load_policy;

// The subcommand's about text is the doc comment of its `Command` variant.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    model: ModelArg,
    /// Scene file.
    #[arg(long)]
    scene: PathBuf,
    #[command(flatten)]
    backend: BackendArg,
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

pub fn run(args: Args) -> Result<(), String> {
    let Args { model: ModelArg { model }, scene, backend: BackendArg { backend } } = args;
    let text = std::fs::read_to_string(&scene).map_err(|e| format!("{}: {e}", scene.display()))?;
    let scene_value: scenes::Scene =
        serde_json::from_str(&text).map_err(|e| format!("{}: not a scene: {e}", scene.display()))?;
    let map = IntersectionMap::paper();
    let graph = scenes::scene_graph(&map, &scene_value).map_err(|e| format!("{}: {e}", scene.display()))?;
    let mut proposed = [0.0f32; N_MAX];
    let loaded = load_policy(&model, backend, None)?;
    let mut policy = loaded.policy.instance()?;
    policy.infer(&graph, &mut proposed)?;
    let bounds = Policy::<N_MAX, E_MAX>::bounds(&policy);
    let mut shield = Box::new(Shield::<N_MAX>::new(ShieldConfig::new(map.speed_limit_mps(), bounds.0, bounds.1)));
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
    let over_capacity = scene_value.reports.iter().map(|r| r.vehicle_id).filter(|id| !kept.contains(id)).collect();
    let out = InferOutput { backend: backend.label().to_string(), omega: graph.omega(), actions, over_capacity };
    println!("{}", serde_json::to_string_pretty(&out).map_err(|e| e.to_string())?);
    Ok(())
}
