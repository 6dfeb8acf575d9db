//! Golden-output tests tying torch, onnxruntime, tract and the native runtime together on the committed
//! model and scenes (`onnx/`). Regenerate the files with the commands in `onnx/README.md`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use rsu_runtime::graph::{E_MAX, N_MAX};
use rsu_runtime::map::IntersectionMap;
use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor, Policy};
use rsu_runtime::onnx::OnnxFile;
use rsu_runtime::tensor::DenseInputs;
use rsu_runtime::tract::TractPolicy;
use serde::Deserialize;
use sha2::{Digest, Sha256};
use sim_harness::scenes::{GoldenScenes, Scene, golden_scenes, scene_graph};

/// Agreement between any two of torch, onnxruntime, tract and native, m/s². Each backend sums in its own order,
/// so float32 rounding grows with the activations of a trained actor: native and tract differ by 1.03e-5 on the
/// shipped model's over-capacity scene (the trainer's own ONNX checks met 1.4e-5 on random scenes). A wrong
/// export (a weight, a bias, a relation) is orders of magnitude above this.
const TOLERANCE: f32 = 5e-5;

fn onnx_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../onnx")
}

#[derive(Deserialize)]
struct Outputs {
    model_sha256: String,
    torch: BTreeMap<String, Vec<f32>>,
    onnxruntime: BTreeMap<String, Vec<f32>>,
}

fn committed_scenes() -> GoldenScenes {
    let text = std::fs::read_to_string(onnx_dir().join("golden/scenes.json")).expect("onnx/golden/scenes.json");
    serde_json::from_str(&text).expect("scenes.json parses")
}

fn committed_outputs() -> Outputs {
    let text = std::fs::read_to_string(onnx_dir().join("golden/outputs.json")).expect("onnx/golden/outputs.json");
    serde_json::from_str(&text).expect("outputs.json parses")
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn golden_outputs_belong_to_the_committed_model() {
    let bytes = std::fs::read(onnx_dir().join("pareto.onnx")).unwrap();
    let digest: String = Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect();
    assert_eq!(committed_outputs().model_sha256, digest, "outputs.json is stale: rerun python -m model_export.export");
}

#[test]
fn committed_weight_blob_is_the_onnx_files_parameters() {
    let file = OnnxFile::read(&onnx_dir().join("pareto.onnx")).unwrap();
    let weights = file.weights().unwrap();
    let blob = std::fs::read(onnx_dir().join("pareto.weights")).unwrap();
    assert!(blob == weights.to_blob(1), "onnx/pareto.weights is stale: run `cargo run -p sim-harness -- weights`");
    assert_eq!(weights.view().params()[..], EMBEDDED_WEIGHTS.view().params()[..], "embedded weights differ");
    assert_eq!((EMBEDDED_WEIGHTS.a_min, EMBEDDED_WEIGHTS.a_max), file.bounds().unwrap());
}

#[test]
fn scenes_are_what_the_rust_graph_builder_makes() {
    // The committed tensors must equal what the graph builder produces now, or the contract drifted.
    let fresh = golden_scenes(&IntersectionMap::paper()).unwrap();
    let committed = committed_scenes();
    assert_eq!(fresh.scenes.len(), committed.scenes.len());
    for (a, b) in fresh.scenes.iter().zip(&committed.scenes) {
        assert_eq!(a.name, b.name);
        assert_eq!(a.node_features, b.node_features, "{}", a.name);
        assert_eq!(a.node_mask, b.node_mask, "{}", a.name);
        assert_eq!(a.adjacency, b.adjacency, "{}", a.name);
        assert_eq!(a.edge_features, b.edge_features, "{}", a.name);
    }
    let names: Vec<&str> = committed.scenes.iter().map(|s| s.name.as_str()).collect();
    for required in ["empty", "single_vehicle", "full_capacity", "dense_crossing"] {
        assert!(names.contains(&required), "golden set lacks {required}");
    }
}

#[test]
fn torch_onnxruntime_tract_and_native_agree_on_every_scene() {
    let map = IntersectionMap::paper();
    let outputs = committed_outputs();
    let mut tract = TractPolicy::from_path(&onnx_dir().join("pareto.onnx")).unwrap();
    let mut native = Box::new(NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view()));
    let scenes = committed_scenes();
    assert!(!scenes.scenes.is_empty());
    let mut worst = 0.0f32;
    for golden in &scenes.scenes {
        let torch = &outputs.torch[&golden.name];
        let ort = &outputs.onnxruntime[&golden.name];
        // Native: from the reports, through the graph builder, as the RSU runs.
        let scene = Scene { omega: golden.omega, reports: golden.reports.clone() };
        let graph = scene_graph(&map, &scene).unwrap();
        let mut native_out = [0.0f32; N_MAX];
        let Ok(()) = Policy::<N_MAX, E_MAX>::infer(&mut *native, &graph, &mut native_out);
        // tract: on the same graph through the tensor contract.
        let mut tract_out = [0.0f32; N_MAX];
        tract.infer(&graph, &mut tract_out).unwrap();
        let mut dense = Box::new(DenseInputs::<N_MAX>::new());
        dense.fill(&graph);
        for (name, a, b) in [
            ("torch vs onnxruntime", &torch[..], &ort[..]),
            ("native vs tract", &native_out[..], &tract_out[..]),
            ("native vs torch", &native_out[..], &torch[..]),
            ("tract vs torch", &tract_out[..], &torch[..]),
        ] {
            let d = max_abs_diff(a, b);
            worst = worst.max(d);
            assert!(d <= TOLERANCE, "scene {}: {name} differ by {d:e}", golden.name);
        }
        // Padding slots are exactly zero everywhere.
        let n = graph.nodes().len();
        assert!(native_out[n..].iter().chain(&tract_out[n..]).chain(&torch[n..]).all(|&a| a == 0.0));
        if n > 0 {
            assert!(native_out[..n].iter().any(|&a| a != 0.0), "scene {}: all-zero actions", golden.name);
        }
    }
    eprintln!("worst difference over {} scenes: {worst:e}", scenes.scenes.len());
}

#[test]
fn corrupt_models_give_clear_errors() {
    let bytes = std::fs::read(onnx_dir().join("pareto.onnx")).unwrap();
    let truncated = TractPolicy::from_bytes(&bytes[..bytes.len() / 3]).err().expect("truncated model loads");
    assert!(truncated.to_string().contains("ONNX"), "{truncated}");
    let garbage = OnnxFile::parse(b"definitely not protobuf").err().expect("garbage parses");
    assert!(!garbage.to_string().is_empty());
    let missing = TractPolicy::from_path(std::path::Path::new("/nonexistent/model.onnx")).err().unwrap();
    assert!(missing.to_string().contains("/nonexistent/model.onnx"), "{missing}");
}
