//! Golden input scenes: vehicle report sets turned into the dense tensor contract by the Rust graph builder,
//! so that torch, onnxruntime, tract and the native runtime are compared on exactly the RSU's inputs.

use rsu_runtime::graph::{N_MAX, RELATIONS, RsuGraph, Vehicle};
use rsu_runtime::map::{IntersectionMap, paper_paths};
use rsu_runtime::message::{Powertrain, VehicleReport};
use rsu_runtime::tensor::{CONTRACT_VERSION, DenseInputs};
use serde::{Deserialize, Serialize};

/// One recorded scene: what vehicles reported and the ω in force.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Scene {
    /// Trade-off weight.
    pub omega: f32,
    /// Vehicle reports.
    pub reports: Vec<VehicleReport>,
}

/// A golden scene in the file: the reports and the dense tensors built from them.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct GoldenScene {
    /// Scene name.
    pub name: String,
    /// The ω.
    pub omega: f32,
    /// The reports the tensors were built from.
    pub reports: Vec<VehicleReport>,
    /// `[32][4]`
    pub node_features: Vec<[f32; 4]>,
    /// `[32]`
    pub node_mask: Vec<f32>,
    /// `[8][32][32]`
    pub adjacency: Vec<Vec<Vec<f32>>>,
    /// `[32][32][2]`
    pub edge_features: Vec<Vec<[f32; 2]>>,
}

/// `onnx/golden/scenes.json`.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct GoldenScenes {
    /// Contract version.
    pub contract_version: u32,
    /// Slots.
    pub n_max: usize,
    /// Relations.
    pub relations: usize,
    /// The scenes.
    pub scenes: Vec<GoldenScene>,
}

/// Builds the graph of a scene (reports validated and selected as the RSU does).
pub fn scene_graph(map: &IntersectionMap, scene: &Scene) -> Result<Box<RsuGraph>, String> {
    let mut vehicles = Vec::new();
    for r in &scene.reports {
        r.validate().map_err(|field| format!("vehicle {}: invalid {field:?}", r.vehicle_id))?;
        vehicles.push(Vehicle::from_report(r));
    }
    let mut kept: heapless::Vec<Vehicle, N_MAX> = heapless::Vec::new();
    let mut dropped: heapless::Vec<u32, 4096> = heapless::Vec::new();
    if vehicles.len() > 4096 {
        return Err(format!("{} vehicles in one scene; at most 4096", vehicles.len()));
    }
    rsu_runtime::graph::select_nearest(map, &vehicles, &mut kept, &mut dropped);
    let mut graph = Box::new(RsuGraph::new());
    graph.build(map, &kept, scene.omega).map_err(|e| e.to_string())?;
    Ok(graph)
}

/// The dense tensors of a graph in the file's layout.
pub fn golden_scene(name: &str, scene: &Scene, graph: &RsuGraph) -> GoldenScene {
    let mut dense = Box::new(DenseInputs::<N_MAX>::new());
    dense.fill(graph);
    GoldenScene {
        name: name.to_string(),
        omega: scene.omega,
        reports: scene.reports.clone(),
        node_features: dense.node_features.to_vec(),
        node_mask: dense.node_mask.to_vec(),
        adjacency: dense.adjacency.iter().map(|r| r.iter().map(|row| row.to_vec()).collect()).collect(),
        edge_features: dense.edge_features.iter().map(|row| row.to_vec()).collect(),
    }
}

/// Dense inputs back from a golden scene.
pub fn dense_from_golden(g: &GoldenScene) -> Result<Box<DenseInputs<N_MAX>>, String> {
    let bad = |what: &str| format!("scene {}: {what} has the wrong shape", g.name);
    let mut d = Box::new(DenseInputs::<N_MAX>::new());
    d.omega = g.omega;
    if g.node_features.len() != N_MAX || g.node_mask.len() != N_MAX {
        return Err(bad("node_features or node_mask"));
    }
    d.node_features.copy_from_slice(&g.node_features);
    d.node_mask.copy_from_slice(&g.node_mask);
    if g.adjacency.len() != RELATIONS {
        return Err(bad("adjacency"));
    }
    for (r, rows) in g.adjacency.iter().enumerate() {
        if rows.len() != N_MAX || rows.iter().any(|row| row.len() != N_MAX) {
            return Err(bad("adjacency"));
        }
        for (i, row) in rows.iter().enumerate() {
            d.adjacency[r][i].copy_from_slice(row);
        }
    }
    if g.edge_features.len() != N_MAX || g.edge_features.iter().any(|row| row.len() != N_MAX) {
        return Err(bad("edge_features"));
    }
    for (i, row) in g.edge_features.iter().enumerate() {
        d.edge_features[i].copy_from_slice(row);
    }
    Ok(d)
}

/// A report for a vehicle at `s` along a paper-scenario path, with the pose from the centre-line.
fn on_path(id: u32, path: u8, s_m: f32, speed_mps: f32, accel_mps2: f32, powertrain: Powertrain) -> VehicleReport {
    let geometry = paper_paths();
    let (xy, heading) = geometry[path as usize].pose_at(s_m);
    VehicleReport {
        vehicle_id: id,
        timestamp_ms: 0,
        path,
        position_m: s_m,
        x_m: xy[0],
        y_m: xy[1],
        heading_rad: heading,
        speed_mps,
        accel_mps2,
        powertrain,
    }
}

fn fuel(i: u32) -> Powertrain {
    if i.is_multiple_of(2) { Powertrain::Petrol } else { Powertrain::Electric }
}

/// The golden scene set: empty, single vehicle, a two-vehicle crossing, a platoon, a merge, a dense
/// crossing at the junction, full capacity and over capacity (40 reports, 32 kept).
pub fn golden_set() -> Vec<(&'static str, Scene)> {
    let mut set = vec![
        ("empty", Scene { omega: 0.5, reports: vec![] }),
        ("single_vehicle", Scene { omega: 0.8, reports: vec![on_path(7, 1, 60.0, 11.0, 0.5, Powertrain::Petrol)] }),
        (
            "two_vehicle_crossing",
            Scene {
                omega: 0.3,
                reports: vec![
                    on_path(1, 1, 90.0, 10.0, 0.0, Powertrain::Petrol),
                    on_path(2, 4, 80.0, 9.0, -1.0, Powertrain::Electric),
                ],
            },
        ),
        (
            "platoon",
            Scene {
                omega: 0.1,
                reports: (0..5).map(|i| on_path(10 + i, 7, 95.0 - 9.0 * i as f32, 8.0, 0.2, fuel(i))).collect(),
            },
        ),
        (
            "merge",
            Scene {
                omega: 0.6,
                reports: vec![
                    on_path(1, 0, 110.0, 6.0, 1.0, Powertrain::Electric),
                    on_path(2, 10, 95.0, 9.0, 0.0, Powertrain::Petrol),
                    on_path(3, 8, 104.0, 7.0, -0.5, Powertrain::Petrol),
                ],
            },
        ),
    ];
    // Dense crossing: one vehicle on each of the 12 movements, 0–12 m before or inside the junction.
    let dense: Vec<VehicleReport> = (0..12u32)
        .map(|p| on_path(100 + p, p as u8, 94.0 + (p % 5) as f32 * 3.0, 5.0 + p as f32 * 0.5, 0.0, fuel(p)))
        .collect();
    set.push(("dense_crossing", Scene { omega: 0.45, reports: dense }));
    // Full capacity: 32 vehicles spread over the movements and along the approaches.
    let full: Vec<VehicleReport> = (0..32u32)
        .map(|i| on_path(200 + i, (i % 12) as u8, 40.0 + (i / 12) as f32 * 25.0 + (i % 3) as f32, 12.0, -0.3, fuel(i)))
        .collect();
    set.push(("full_capacity", Scene { omega: 0.9, reports: full }));
    let over: Vec<VehicleReport> = (0..40u32)
        .map(|i| {
            on_path(300 + i, (i % 12) as u8, 5.0 + (i / 12) as f32 * 30.0 + (i % 4) as f32, 13.0, 0.0, fuel(i / 3))
        })
        .collect();
    set.push(("over_capacity", Scene { omega: 0.0, reports: over }));
    set.push(("omega_one", Scene { omega: 1.0, reports: vec![on_path(5, 5, 100.5, 4.0, 2.0, Powertrain::Electric)] }));
    set
}

/// The golden file's contents.
pub fn golden_scenes(map: &IntersectionMap) -> Result<GoldenScenes, String> {
    let mut scenes = Vec::new();
    for (name, scene) in golden_set() {
        let graph = scene_graph(map, &scene)?;
        scenes.push(golden_scene(name, &scene, &graph));
    }
    Ok(GoldenScenes { contract_version: CONTRACT_VERSION, n_max: N_MAX, relations: RELATIONS, scenes })
}
