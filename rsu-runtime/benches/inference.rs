//! Native vs tract inference latency on the same ONNX file, at N = 4, 16 and 32 vehicles.
//!
//! `cargo bench -p rsu-runtime --features tract --bench inference`
//! Scenes: N vehicles spread over the 12 movements of the paper map, within 60 m of the junction, so the
//! graphs carry the crossing and same-lane structure of real traffic at that density.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use rsu_runtime::graph::{E_MAX, N_MAX, RsuGraph, Vehicle};
use rsu_runtime::map::{IntersectionMap, paper_paths};
use rsu_runtime::message::Powertrain;
use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor, Policy};
use rsu_runtime::shield::{Shield, ShieldConfig, Verdict};
use rsu_runtime::tract::TractPolicy;

fn scene(n: usize) -> Box<RsuGraph> {
    let map = IntersectionMap::paper();
    let paths = paper_paths();
    let vehicles: Vec<Vehicle> = (0..n)
        .map(|i| {
            let path = (i * 5 % 12) as u8;
            let s = 112.0 - (i / 12) as f32 * 18.0 - (i % 3) as f32 * 4.0;
            let (xy, heading) = paths[path as usize].pose_at(s);
            Vehicle {
                id: i as u32,
                path,
                s_m: s,
                xy_m: xy,
                heading_rad: heading,
                speed_mps: 9.0,
                accel_mps2: 0.0,
                powertrain: if i.is_multiple_of(2) { Powertrain::Petrol } else { Powertrain::Electric },
            }
        })
        .collect();
    let mut graph = Box::new(RsuGraph::new());
    graph.build(&map, &vehicles, 0.5).expect("valid scene");
    graph
}

fn inference(c: &mut Criterion) {
    let onnx = concat!(env!("CARGO_MANIFEST_DIR"), "/../onnx/pareto.onnx");
    let mut tract = TractPolicy::from_path(std::path::Path::new(onnx)).expect("onnx/pareto.onnx loads");
    let mut native = Box::new(NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view()));
    let map = IntersectionMap::paper();
    let mut shield = Box::new(Shield::<N_MAX>::new(ShieldConfig::new(map.speed_limit_mps(), -5.0, 5.0)));
    let mut group = c.benchmark_group("inference");
    for n in [4usize, 16, 32] {
        let graph = scene(n);
        eprintln!("N = {n}: {} edges", graph.edges().len());
        let mut out = [0.0f32; N_MAX];
        group.bench_with_input(BenchmarkId::new("native", n), &graph, |b, g| {
            b.iter(|| {
                let Ok(()) = Policy::<N_MAX, E_MAX>::infer(&mut *native, g, &mut out);
                out[0]
            })
        });
        group.bench_with_input(BenchmarkId::new("tract", n), &graph, |b, g| {
            b.iter(|| {
                tract.infer(g, &mut out).expect("tract runs");
                out[0]
            })
        });
        let mut verdicts = [Verdict::Advise(0.0); N_MAX];
        group.bench_with_input(BenchmarkId::new("shield", n), &graph, |b, g| {
            b.iter(|| {
                shield.check(&map, g, &out, &mut verdicts);
                verdicts[0]
            })
        });
        let vehicles: Vec<Vehicle> = graph.nodes().iter().map(|node| node.vehicle).collect();
        let mut rebuilt = Box::new(RsuGraph::new());
        group.bench_with_input(BenchmarkId::new("graph_build", n), &vehicles, |b, v| {
            b.iter(|| rebuilt.build(&map, v, 0.5).map(|_| rebuilt.edges().len()))
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(3));
    targets = inference
}
criterion_main!(benches);
