//! Inference benchmark of issue 6: native vs tract on the same ONNX file, on recorded paper-scenario graphs and
//! on complete graphs, with each input's FLOP count and this machine's single-core f32 matmul bound.
//!
//! `cargo bench -p rsu-runtime --features tract --bench inference` (without `--features tract`: native only,
//! e.g. to compare `RUSTFLAGS="-C target-cpu=native"`); `scripts/bench-inference.sh` adds onnxruntime and prints
//! the table.
//!
//! Inputs (`benches/scenes/paper.json`, written by `python -m model_export.bench_ort record`): for each N = 1..32
//! the compact graph of one step of the paper scenario in SUMO, as the RSU built it; and `complete`, the same
//! nodes with every ordered pair connected (relation `4·((i + j) mod 2) + 2·k_j + k_i`, so each target has
//! incoming edges of both kinds from both powertrains: the most (target, relation) pairs a graph can have).
//!
//! Before criterion runs, the bench writes `target/bench-inference/inputs.json`: per input its FLOPs (see
//! [`work`]), and the time those FLOPs would take at the f32 matmul rate measured here, now, on one core
//! ([`measure_peak`]). Groups: `inference_recorded` and `inference_complete` (native, tract at N = 4, 8, 16, 32),
//! `per_step_recorded` and `per_step_complete` (native at every N), `pipeline` (shield and graph build on the
//! synthetic scenes of the README figure).

use std::hint::black_box;
use std::path::Path;
use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use rsu_runtime::graph::{E_MAX, Edge, N_MAX, RELATIONS, Relation, RsuGraph, Vehicle};
use rsu_runtime::map::{IntersectionMap, paper_paths};
use rsu_runtime::message::Powertrain;
use rsu_runtime::model::{EMBEDDED_WEIGHTS, NativeActor};
use rsu_runtime::shield::{Shield, ShieldConfig, Verdict};
use serde::Deserialize;

const SIZES: [usize; 4] = [4, 8, 16, 32];
const HIDDEN: usize = 64;
const EDGE_HIDDEN: usize = 32;

#[derive(Deserialize)]
struct SceneFile {
    scenes: Vec<RecordedScene>,
}

#[derive(Deserialize)]
struct RecordedScene {
    n: usize,
    omega: f32,
    nodes: Vec<[f32; 4]>,
    edges: Vec<(u8, u8, u8, f32, f32)>,
}

/// One benchmark input: a compact graph.
struct Input {
    kind: &'static str,
    n: usize,
    nodes: Vec<[f32; 4]>,
    edges: Vec<Edge>,
    omega: f32,
}

fn recorded() -> Vec<Input> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/scenes/paper.json");
    let text = std::fs::read_to_string(path).expect("benches/scenes/paper.json");
    let file: SceneFile = serde_json::from_str(&text).expect("scene file parses");
    file.scenes
        .into_iter()
        .map(|s| Input {
            kind: "recorded",
            n: s.n,
            edges: s
                .edges
                .iter()
                .map(|&(source, target, r, f0, f1)| Edge { source, target, relation: Relation(r), features: [f0, f1] })
                .collect(),
            nodes: s.nodes,
            omega: s.omega,
        })
        .collect()
}

/// The complete graph on `input`'s nodes (the rule of `complete_edges` in `model_export/bench_ort.py`).
fn complete(input: &Input) -> Input {
    let n = input.n;
    let k: Vec<u8> = input.nodes.iter().map(|f| f[3].round() as u8).collect();
    let mut edges = Vec::with_capacity(n * n);
    for i in 0..n {
        let mut row: Vec<Edge> = (0..n)
            .filter(|&j| j != i)
            .map(|j| Edge {
                source: j as u8,
                target: i as u8,
                relation: Relation(4 * ((i + j) % 2) as u8 + 2 * k[j] + k[i]),
                features: [1.0 / (1.0 + 7.5 * i.abs_diff(j) as f32), (j as f32 - i as f32) / n as f32],
            })
            .collect();
        row.sort_by_key(|e| (e.relation.0, e.source));
        edges.extend(row);
    }
    Input { kind: "complete", n, nodes: input.nodes.clone(), edges, omega: input.omega }
}

/// Number of non-empty (target, relation) pairs.
fn pairs(edges: &[Edge]) -> usize {
    let mut seen = [[false; RELATIONS]; N_MAX];
    for e in edges {
        seen[e.target as usize][e.relation.0 as usize] = true;
    }
    seen.iter().flatten().filter(|&&s| s).count()
}

/// One term of the useful work: `flops` of a product with `rows` rows and inner dimension `k`.
struct Term {
    flops: f64,
    rows: usize,
    k: usize,
}

/// The useful work of the network on a graph: 2 FLOPs per multiply-add of every linear layer over the real
/// vehicles (node encoder, self and root transforms, FF head, decoder), the edge encoder over the real edges,
/// one 96 → 64 (layer 1) and one 64 → 64 (layer 2) product per non-empty (target, relation) pair, and one add per
/// element for summing neighbours (96 per edge in layer 1, 64 in layer 2). The ω encoder and the ω half of the
/// head are computed once. Biases, ReLU, the mean's scaling and tanh are not counted.
fn work(input: &Input) -> Vec<Term> {
    let (n, m, p) = (input.n, input.edges.len(), pairs(&input.edges));
    let mac = |rows: usize, k: usize, out: usize| 2.0 * (rows * k * out) as f64;
    let h = HIDDEN;
    vec![
        Term { flops: mac(n, 4, h), rows: n, k: 4 },                // node encoder
        Term { flops: mac(1, 2, h) + mac(1, h, h), rows: 1, k: h }, // ω encoder, ω half of the head
        Term { flops: mac(m, 2, EDGE_HIDDEN), rows: m, k: 2 },      // edge encoder
        Term { flops: (m * (h + EDGE_HIDDEN) + m * h) as f64, rows: n, k: h }, // neighbour sums, both layers
        Term { flops: mac(p, h + EDGE_HIDDEN, h), rows: p, k: h + EDGE_HIDDEN }, // W1_r
        Term { flops: mac(p, h, h), rows: p, k: h },                // W2_r
        Term { flops: 3.0 * mac(n, h, h) + mac(n, h, 1), rows: n, k: h }, // W_0, W_root, head, decoder
    ]
}

// ---- matmul bound ---------------------------------------------------------------------------------------------

/// Rows and inner dimensions at which the matmul rate is measured (output width 64 throughout).
const PEAK_ROWS: [usize; 6] = [4, 8, 16, 32, 64, 128];
const PEAK_K: [usize; 2] = [64, 96];

/// `C[M×64] = A[M×K] · B[K×64]`, row-major, in blocks of `RB` rows × `CB` columns held in a local
/// accumulator (the compiler keeps it in registers when it fits). `FUSED`: `mul_add` (only where FMA is enabled).
#[inline(always)]
fn gemm_body<const K: usize, const RB: usize, const CB: usize, const FUSED: bool>(
    a: &[[f32; K]],
    b: &[[f32; 64]; K],
    c: &mut [[f32; 64]],
) {
    for (a_block, c_block) in a.chunks_exact(RB).zip(c.chunks_exact_mut(RB)) {
        for col in (0..64).step_by(CB) {
            let mut acc = [[0.0f32; CB]; RB];
            for kk in 0..K {
                let b_row: &[f32; CB] = b[kk][col..col + CB].try_into().expect("CB divides 64");
                for r in 0..RB {
                    let x = a_block[r][kk];
                    for (acc, &w) in acc[r].iter_mut().zip(b_row) {
                        *acc = if FUSED { x.mul_add(w, *acc) } else { *acc + x * w };
                    }
                }
            }
            for r in 0..RB {
                c_block[r][col..col + CB].copy_from_slice(&acc[r]);
            }
        }
    }
}

type Gemm<const K: usize> = fn(&[[f32; K]], &[[f32; 64]; K], &mut [[f32; 64]]);

macro_rules! gemm_variants {
    ($k:literal, $($rb:literal x $cb:literal),*) => {{
        let mut v: Vec<(String, Gemm<$k>)> = Vec::new();
        $(
            v.push((format!("baseline {}x{}", $rb, $cb), |a, b, c| gemm_body::<$k, $rb, $cb, false>(a, b, c)));
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                fn avx2(a: &[[f32; $k]], b: &[[f32; 64]; $k], c: &mut [[f32; 64]]) {
                    gemm_body::<$k, $rb, $cb, true>(a, b, c)
                }
                #[target_feature(enable = "avx512f,fma")]
                fn avx512(a: &[[f32; $k]], b: &[[f32; 64]; $k], c: &mut [[f32; 64]]) {
                    gemm_body::<$k, $rb, $cb, true>(a, b, c)
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU has the features the function was compiled for (checked just above).
                    v.push((format!("avx2+fma {}x{}", $rb, $cb), |a, b, c| unsafe { avx2(a, b, c) }));
                }
                if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: as above.
                    v.push((format!("avx512f {}x{}", $rb, $cb), |a, b, c| unsafe { avx512(a, b, c) }));
                }
            }
        )*
        v
    }};
}

/// Median over 15 samples of the time per call, each sample a batch of calls taking ≈ 1 ms.
fn time_per_call(mut f: impl FnMut()) -> f64 {
    for _ in 0..50 {
        f();
    }
    let t0 = Instant::now();
    f();
    let once = t0.elapsed().as_secs_f64().max(1e-8);
    let batch = ((1e-3 / once) as usize).max(1);
    let mut samples: Vec<f64> = (0..15)
        .map(|_| {
            let t0 = Instant::now();
            for _ in 0..batch {
                f();
            }
            t0.elapsed().as_secs_f64() / batch as f64
        })
        .collect();
    samples.sort_by(f64::total_cmp);
    samples[samples.len() / 2]
}

/// Best rate over the kernel variants of one (K), at each row count; returns GFLOP/s per row count and the name
/// of the winning variant per row count.
fn peak_for<const K: usize>(variants: &[(String, Gemm<K>)]) -> Vec<(f64, String)> {
    let b: Box<[[f32; 64]; K]> =
        Box::new(core::array::from_fn(|k| core::array::from_fn(|j| ((k * 7 + j) % 13) as f32 * 0.01)));
    PEAK_ROWS
        .iter()
        .map(|&m| {
            let a: Vec<[f32; K]> = (0..m).map(|i| core::array::from_fn(|k| ((i + k) % 11) as f32 * 0.1)).collect();
            let mut c = vec![[0.0f32; 64]; m];
            let mut best = (0.0, String::new());
            for (name, gemm) in variants {
                if m % block_rows(name) != 0 {
                    continue;
                }
                let t = time_per_call(|| {
                    gemm(black_box(a.as_slice()), black_box(&*b), black_box(c.as_mut_slice()));
                });
                let gflops = 2.0 * (m * K * 64) as f64 / t / 1e9;
                if gflops > best.0 {
                    best = (gflops, name.clone());
                }
            }
            best
        })
        .collect()
}

fn block_rows(name: &str) -> usize {
    name.rsplit(' ').next().and_then(|b| b.split('x').next()).and_then(|r| r.parse().ok()).unwrap_or(1)
}

/// The measured bound: GFLOP/s at each (rows, K) of [`PEAK_ROWS`] × [`PEAK_K`].
struct Peak {
    gflops: Vec<[f64; 2]>,
    winners: Vec<[String; 2]>,
}

fn measure_peak() -> Peak {
    let k64 = peak_for::<64>(&gemm_variants!(64, 4 x 16, 4 x 32, 2 x 64, 8 x 16));
    let k96 = peak_for::<96>(&gemm_variants!(96, 4 x 16, 4 x 32, 2 x 64, 8 x 16));
    Peak {
        gflops: k64.iter().zip(&k96).map(|(a, b)| [a.0, b.0]).collect(),
        winners: k64.into_iter().zip(k96).map(|(a, b)| [a.1, b.1]).collect(),
    }
}

impl Peak {
    /// Rate for a product of `rows` rows and inner dimension `k`: the measured rate at the next measured row count
    /// (the largest one above it) and K = 96 for k > 64, else K = 64.
    fn rate(&self, rows: usize, k: usize) -> f64 {
        let i = PEAK_ROWS.iter().position(|&m| m >= rows).unwrap_or(PEAK_ROWS.len() - 1);
        self.gflops[i][usize::from(k > 64)] * 1e9
    }

    /// The time `terms` take at the measured rates.
    fn bound(&self, terms: &[Term]) -> f64 {
        terms.iter().filter(|t| t.flops > 0.0).map(|t| t.flops / self.rate(t.rows, t.k)).sum()
    }
}

fn write_inputs(peak: &Peak, inputs: &[&Input]) {
    let out = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/bench-inference");
    std::fs::create_dir_all(&out).expect("target/bench-inference");
    let rows: Vec<serde_json::Value> = inputs
        .iter()
        .map(|input| {
            let terms = work(input);
            serde_json::json!({
                "input": input.kind,
                "n": input.n,
                "edges": input.edges.len(),
                "pairs": pairs(&input.edges),
                "flops": terms.iter().map(|t| t.flops).sum::<f64>(),
                "bound_seconds": peak.bound(&terms),
            })
        })
        .collect();
    let doc = serde_json::json!({
        "peak": {
            "what": "best of hand-blocked f32 gemm C[M×64] = A[M×K]·B[K×64] (B in L1, row-major; register blocks \
                     4×16, 4×32, 2×64, 8×16; baseline x86-64, and avx2+fma / avx512f where the CPU has them), one \
                     core, median of 15 batches of ≈ 1 ms",
            "m": PEAK_ROWS,
            "k": PEAK_K,
            "gflops": peak.gflops,
            "winners": peak.winners,
        },
        "inputs": rows,
    });
    std::fs::write(out.join("inputs.json"), serde_json::to_string_pretty(&doc).expect("json")).expect("write");
}

// ---- the benchmark --------------------------------------------------------------------------------------------

fn native_infer(actor: &mut NativeActor<'_, N_MAX>, input: &Input, out: &mut [f32; N_MAX]) {
    let Ok(()) = actor.infer_parts(&input.nodes, &input.edges, input.omega, out) else {
        panic!("{} N = {}: invalid compact graph", input.kind, input.n)
    };
}

#[cfg(feature = "tract")]
fn dense(input: &Input) -> Box<rsu_runtime::tensor::DenseInputs<N_MAX>> {
    let mut d = Box::new(rsu_runtime::tensor::DenseInputs::<N_MAX>::new());
    d.omega = input.omega;
    for (slot, f) in input.nodes.iter().enumerate() {
        d.node_features[slot] = *f;
        d.node_mask[slot] = 1.0;
    }
    for e in &input.edges {
        let (i, j) = (e.target as usize, e.source as usize);
        d.adjacency[e.relation.0 as usize][i][j] = 1.0;
        d.edge_features[i][j] = e.features;
    }
    d
}

fn inference(c: &mut Criterion) {
    let recorded = recorded();
    let complete: Vec<Input> = recorded.iter().map(complete).collect();
    let at = |set: &'static [Input], n: usize| set.iter().find(|s| s.n == n).expect("a scene per size");
    let recorded: &'static [Input] = Box::leak(recorded.into_boxed_slice());
    let complete: &'static [Input] = Box::leak(complete.into_boxed_slice());

    let peak = measure_peak();
    for (m, (g, w)) in PEAK_ROWS.iter().zip(peak.gflops.iter().zip(&peak.winners)) {
        eprintln!("matmul M = {m:3}: K=64 {:6.1} GFLOP/s ({}), K=96 {:6.1} GFLOP/s ({})", g[0], w[0], g[1], w[1]);
    }
    let table: Vec<&Input> = SIZES.iter().flat_map(|&n| [at(recorded, n), at(complete, n)]).collect();
    write_inputs(&peak, &table);

    let mut native = Box::new(NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view()));
    #[cfg(feature = "tract")]
    let mut tract = {
        let onnx = concat!(env!("CARGO_MANIFEST_DIR"), "/../onnx/pareto.onnx");
        rsu_runtime::tract::TractPolicy::from_path(Path::new(onnx)).expect("onnx/pareto.onnx loads")
    };
    let mut out = [0.0f32; N_MAX];
    for (set, group_name) in [(recorded, "inference_recorded"), (complete, "inference_complete")] {
        let mut group = c.benchmark_group(group_name);
        for n in SIZES {
            let input = at(set, n);
            let terms = work(input);
            let flops: f64 = terms.iter().map(|t| t.flops).sum();
            eprintln!(
                "{} N = {n}: {} edges, {} (target, relation) pairs, {:.3} MFLOP, bound {:.2} µs",
                input.kind,
                input.edges.len(),
                pairs(&input.edges),
                flops / 1e6,
                peak.bound(&terms) * 1e6
            );
            group.bench_with_input(BenchmarkId::new("native", n), input, |b, input| {
                b.iter(|| {
                    native_infer(&mut native, input, &mut out);
                    out[0]
                })
            });
            #[cfg(feature = "tract")]
            {
                let d = dense(input);
                native_infer(&mut native, input, &mut out);
                let t = tract.run_dense(&d).expect("tract runs");
                let diff = out.iter().zip(&t).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
                eprintln!("  native vs tract: max |Δ| = {diff:.2e}");
                assert!(diff < 1e-4, "native and tract disagree on {} N = {n}", input.kind);
                group.bench_with_input(BenchmarkId::new("tract", n), &d, |b, d| {
                    b.iter(|| tract.run_dense(d).expect("tract runs")[0])
                });
            }
        }
        group.finish();
    }

    for (set, group_name) in [(recorded, "per_step_recorded"), (complete, "per_step_complete")] {
        let mut group = c.benchmark_group(group_name);
        group.sample_size(10).warm_up_time(Duration::from_millis(300)).measurement_time(Duration::from_millis(700));
        for input in set {
            group.bench_with_input(BenchmarkId::new("native", input.n), input, |b, input| {
                b.iter(|| {
                    native_infer(&mut native, input, &mut out);
                    out[0]
                })
            });
        }
        group.finish();
    }
}

/// Synthetic scene of the README's pipeline figure: N vehicles spread over the 12 movements within 60 m.
fn synthetic(n: usize) -> Box<RsuGraph> {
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

fn pipeline(c: &mut Criterion) {
    use rsu_runtime::model::Policy;
    let map = IntersectionMap::paper();
    let mut shield = Box::new(Shield::<N_MAX>::new(ShieldConfig::new(map.speed_limit_mps(), -5.0, 5.0)));
    let mut native = Box::new(NativeActor::<N_MAX>::new(EMBEDDED_WEIGHTS.view()));
    let mut group = c.benchmark_group("pipeline");
    for n in [4usize, 16, 32] {
        let graph = synthetic(n);
        let mut out = [0.0f32; N_MAX];
        let Ok(()) = Policy::<N_MAX, E_MAX>::infer(&mut *native, &graph, &mut out);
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
    config = Criterion::default().sample_size(30).measurement_time(Duration::from_secs(3));
    targets = inference, pipeline
}
criterion_main!(benches);
