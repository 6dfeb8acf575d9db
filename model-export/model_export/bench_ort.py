"""onnxruntime's side of the inference benchmark (issue 6), and the recorder of its scenes.

    python -m model_export.bench_ort record --harness target/release/sim-harness \
        --out rsu-runtime/benches/scenes/paper.json
    python -m model_export.bench_ort bench [--scenes FILE] [--model onnx/pareto.onnx] [--sizes 4,8,16,32] [--json OUT]
    python -m model_export.bench_ort report --criterion target/criterion --native FILE --ort FILE

`record` drives `sim-harness serve --stdio` (the paper scenario, real SUMO, the RSU's own graph builder) and keeps,
for every vehicle count N = 1..32, one observed graph: the step whose edge count is the median of all steps with N
vehicles. Two runs feed it, both seed 1, shield on: *free flow* (600 s, every vehicle on local planning, i.e. SUMO's
own driving; at 1200 veh/h this gives up to ~11 vehicles) and *held* (300 s; from t = 20 s every vehicle between
40 m and 3 m before its stop line is told to brake at 4 m/s², so queues build up on all approaches and the RSU's
32 slots fill, as at a red light). A count seen at least 20 times in free flow is taken from free flow. The file is
the compact graph the harness sends over the wire (`sim-harness/PROTOCOL.md`): node features `[s, v, ã, k]` and
edges `(source, target, relation, 1/d, χ/π)`, sorted by (target, relation, source); floats are written as the
shortest text that reads back as the same f32.

`bench` times onnxruntime 1.31 (one intra-op and one inter-op thread, sequential execution, all graph
optimisations) on the same ONNX file and the same scenes as `cargo bench --bench inference`: each recorded
scene, and the *complete* graph on the same nodes (every ordered pair connected; [`complete_edges`], the same rule
as `complete` in `rsu-runtime/benches/inference.rs`). Each figure is the median over 25 samples of the mean time of
a batch of calls sized to take about 2 ms, after warm-up.

`report` merges criterion's estimates (median), the FLOP counts and matmul bound the Rust bench wrote, and the
onnxruntime figures into one table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from model_export import contract

DEFAULT_SCENES = Path("rsu-runtime/benches/scenes/paper.json")
HOLD_FROM_S = 20.0
HOLD_WINDOW_M = (-40.0, -3.0)
HOLD_ACCEL = -4.0
FREE_FLOW_MIN_STEPS = 20


def _f32(x: float) -> float:
    """The shortest decimal that reads back as the same f32 (as a Python float, which json writes exactly)."""
    return float(str(np.float32(x)))


def _record_run(harness: str, duration_s: float, hold: bool) -> list[tuple[float, Any]]:
    from model_export.serve_client import ServeClient

    graphs = []
    with ServeClient(harness) as client:
        obs = client.reset("paper", seed=1, omega=0.5, duration_s=duration_s, shield=True)
        while True:
            graphs.append((obs.time_s, obs.graph))
            s_m = obs.graph.nodes[:, 0] * 100.0
            actions = []
            for slot, vehicle in enumerate(obs.vehicles):
                held = hold and obs.time_s >= HOLD_FROM_S and HOLD_WINDOW_M[0] < s_m[slot] < HOLD_WINDOW_M[1]
                actions.append((int(vehicle), HOLD_ACCEL if held else float("nan")))
            tr = client.step(actions)
            obs = tr.observation
            if tr.terminated or tr.truncated:
                break
    return graphs


def record(harness: str, out: Path) -> None:
    runs = {"free flow": _record_run(harness, 600.0, hold=False), "held": _record_run(harness, 300.0, hold=True)}
    by_n: dict[str, dict[int, list[tuple[float, Any]]]] = {name: defaultdict(list) for name in runs}
    for name, graphs in runs.items():
        for t, g in graphs:
            by_n[name][g.num_nodes].append((t, g))
    scenes: list[dict[str, Any]] = []
    for n in range(1, contract.N_MAX + 1):
        source = "free flow" if len(by_n["free flow"][n]) >= FREE_FLOW_MIN_STEPS else "held"
        candidates = sorted(by_n[source][n], key=lambda tg: (tg[1].num_edges, tg[0]))
        if not candidates:
            print(f"no step with {n} vehicles", file=sys.stderr)
            continue
        t, g = candidates[len(candidates) // 2]
        scenes.append({
            "n": n,
            "source": source,
            "time_s": round(t, 1),
            "steps_with_n": len(candidates),
            "omega": _f32(g.omega),
            "nodes": [[_f32(x) for x in row] for row in g.nodes],
            "edges": [[int(e["src"]), int(e["dst"]), int(e["rel"]), _f32(e["feat"][0]), _f32(e["feat"][1])]
                      for e in g.edges],
        })
    counts = {name: dict(sorted(Counter(g.num_nodes for _, g in graphs).items())) for name, graphs in runs.items()}
    doc = {
        "about": "Paper-scenario graphs recorded by `python -m model_export.bench_ort record` (see its docstring): "
                 "one per vehicle count, the median-edge-count step; edges are [source, target, relation, 1/d, "
                 "chi/pi].",
        "steps_per_vehicle_count": counts,
        "scenes": scenes,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, separators=(",", ":")) + "\n")
    print(f"wrote {out}: " + ", ".join(f"N={s['n']} ({len(s['edges'])} edges, {s['source']})" for s in scenes))


def complete_edges(nodes: np.ndarray) -> list[tuple[int, int, int, float, float]]:
    """Every ordered pair j → i, i ≠ j: kind (i + j) mod 2 (0 same lane, 1 crossing), relation
    4·kind + 2·k_j + k_i, features [1/(1 + 7.5·|i − j|), (j − i)/n]; sorted by (target, relation, source)."""
    n = nodes.shape[0]
    k = [round(float(x)) for x in nodes[:, 3]]
    edges = []
    for i in range(n):
        row = []
        for j in range(n):
            if i != j:
                rel = 4 * ((i + j) % 2) + 2 * k[j] + k[i]
                row.append((j, i, rel, float(np.float32(1.0) / np.float32(1.0 + 7.5 * abs(i - j))),
                            float(np.float32(j - i) / np.float32(n))))
        row.sort(key=lambda e: (e[2], e[0]))
        edges.extend(row)
    return edges


def dense(nodes: np.ndarray, edges: list, omega: float) -> dict[str, np.ndarray]:
    """The five inputs of the tensor contract (onnx/README.md) for one compact graph."""
    x = {name: np.zeros(shape, np.float32) for name, shape in contract.INPUT_SHAPES.items()}
    n = nodes.shape[0]
    x["node_features"][0, :n] = nodes
    x["node_mask"][0, :n] = 1.0
    for src, dst, rel, f0, f1 in edges:
        x["adjacency"][0, int(rel), int(dst), int(src)] = 1.0
        x["edge_features"][0, int(dst), int(src)] = (f0, f1)
    x["omega"][0, 0] = omega
    return x


def _time(run, target_s: float = 2e-3, samples: int = 25) -> float:
    for _ in range(20):
        run()
    t0 = time.perf_counter()
    run()
    once = max(time.perf_counter() - t0, 1e-7)
    batch = max(1, int(target_s / once))
    means = []
    for _ in range(samples):
        t0 = time.perf_counter()
        for _ in range(batch):
            run()
        means.append((time.perf_counter() - t0) / batch)
    return statistics.median(means)


def bench(scenes_path: Path, model: Path, sizes: list[int]) -> list[dict[str, Any]]:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
    scenes = {s["n"]: s for s in json.loads(scenes_path.read_text())["scenes"]}
    rows = []
    for n in sizes:
        scene = scenes[n]
        nodes = np.asarray(scene["nodes"], np.float32)
        for kind, edges in (("recorded", scene["edges"]), ("complete", complete_edges(nodes))):
            feeds = dense(nodes, edges, scene["omega"])
            seconds = _time(lambda feeds=feeds: session.run(None, feeds))
            rows.append({"backend": "onnxruntime", "input": kind, "n": n, "edges": len(edges), "seconds": seconds})
            print(f"onnxruntime {kind:8} N={n:2} ({len(edges):3} edges): {seconds * 1e6:8.1f} µs", file=sys.stderr)
    return rows


def _criterion_median(root: Path, group: str, bench_id: str) -> float | None:
    path = root / group / bench_id / "new" / "estimates.json"
    if not path.exists():
        return None
    return json.loads(path.read_text())["median"]["point_estimate"] * 1e-9


def report(criterion: Path, native: Path, ort_rows: Path) -> None:
    facts = json.loads(native.read_text())
    ort_times = {(r["input"], r["n"]): r["seconds"] for r in json.loads(ort_rows.read_text())}
    print(f"matmul bound: {facts['peak']['what']}")
    print("| M rows | " + " | ".join(f"K={k}" for k in facts["peak"]["k"]) + " |")
    print("|---:|" + "---:|" * len(facts["peak"]["k"]))
    for m, rates in zip(facts["peak"]["m"], facts["peak"]["gflops"], strict=True):
        print(f"| {m} | " + " | ".join(f"{r:.1f} GFLOP/s" for r in rates) + " |")
    print()
    print("| backend | input | N | edges | (target, relation) pairs | time | MFLOP | GFLOP/s | × bound |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for row in facts["inputs"]:
        kind, n = row["input"], row["n"]
        for backend in ("native", "native_baseline", "tract", "onnxruntime"):
            if backend == "onnxruntime":
                t = ort_times.get((kind, n))
            else:
                t = _criterion_median(criterion, f"inference_{kind}", f"{backend}/{n}")
            if t is None:
                continue
            print(f"| {backend} | {kind} | {n} | {row['edges']} | {row['pairs']} | {t * 1e6:.1f} µs | "
                  f"{row['flops'] / 1e6:.3f} | {row['flops'] / t / 1e9:.2f} | {t / row['bound_seconds']:.1f} |")
    medians = [(n, _criterion_median(criterion, "per_step_recorded", f"native/{n}")) for n in range(1, 33)]
    sweep = [(n, t) for n, t in medians if t is not None]
    if sweep:
        print()
        print("per-step native inference, recorded scenes: " + ", ".join(f"{n}: {t * 1e6:.1f}" for n, t in sweep)
              + " (N: µs)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="record the paper-scenario scenes through sim-harness serve")
    rec.add_argument("--harness", default="target/release/sim-harness")
    rec.add_argument("--out", type=Path, default=DEFAULT_SCENES)
    b = sub.add_parser("bench", help="time onnxruntime on the scenes")
    b.add_argument("--scenes", type=Path, default=DEFAULT_SCENES)
    b.add_argument("--model", type=Path, default=Path("onnx/pareto.onnx"))
    b.add_argument("--sizes", default="4,8,16,32")
    b.add_argument("--json", type=Path, help="write the rows here as JSON")
    rep = sub.add_parser("report", help="print the merged table")
    rep.add_argument("--criterion", type=Path, default=Path("target/criterion"))
    rep.add_argument("--native", type=Path, default=Path("target/bench-inference/inputs.json"))
    rep.add_argument("--ort", type=Path, default=Path("target/bench-inference/onnxruntime.json"))
    args = parser.parse_args()
    if args.command == "record":
        record(args.harness, args.out)
    elif args.command == "bench":
        rows = bench(args.scenes, args.model, [int(n) for n in args.sizes.split(",")])
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(rows, indent=1) + "\n")
    else:
        report(args.criterion, args.native, args.ort)
    return 0


if __name__ == "__main__":
    sys.exit(main())
