#!/usr/bin/env bash
# Closed-loop steps per second: `sim-harness run` (native policy, shield on) with SUMO over TraCI and with SUMO
# in-process through libsumo, against the Python peer sim-harness/bench/python_traci_loop.py (TraCI +
# onnxruntime, no shield) on the same SUMO configuration (paper scenario, same seed and demand), interleaved,
# REPEATS times each, then the medians and their ratios (this machine is noisy: one pair of runs can differ by
# 30 %).
#   scripts/bench-closed-loop.sh [DURATION_S=600] [REPEATS=5]
set -euo pipefail
cd "$(dirname "$0")/.."
duration=${1:-600}
repeats=${2:-5}
out=results/bench-closed-loop
cargo build --release -q -p sim-harness --features libsumo
mkdir -p "$out"
lines=$out/runs.jsonl
: > "$lines"
for i in $(seq "$repeats"); do
  for coupling in traci libsumo; do
    target/release/sim-harness run --scenario paper --duration "$duration" --seed 1 --omega 0.5 \
      --sumo "$coupling" --out "$out/rust-$coupling" >/dev/null 2>"$out/rust-$coupling.stderr"
    .venv/bin/python - "$out/rust-$coupling" "$coupling" <<'PY'
import csv, json, sys
run = json.load(open(f"{sys.argv[1]}/run.json"))
rows = list(csv.DictReader(open(f"{sys.argv[1]}/steps.csv")))
mean_vehicles = sum(int(r["vehicles"]) for r in rows) / len(rows)
print(json.dumps({"loop": f"rust-{sys.argv[2]} (sim-harness run --sumo {sys.argv[2]}, native, shield on)",
                  "steps": run["steps"], "wall_s": round(run["wall_s"], 3),
                  "steps_per_s": round(run["steps"] / run["wall_s"], 1), "mean_vehicles": round(mean_vehicles, 2)}))
PY
  done
  .venv/bin/python sim-harness/bench/python_traci_loop.py --config "$out/rust-traci/sumo/paper.sumocfg" \
    --model onnx/pareto.onnx --omega 0.5 2>/dev/null
done | tee "$lines"
.venv/bin/python - "$lines" <<'PY'
import json, statistics, sys
runs = [json.loads(line) for line in open(sys.argv[1]) if line.startswith("{")]  # traci prints its retries
kinds = ("rust-traci", "rust-libsumo", "python")
rate = {kind: [r["steps_per_s"] for r in runs if r["loop"].startswith(kind)] for kind in kinds}
if not all(rate.values()):
    sys.exit("bench-closed-loop: a loop produced no result")
median = {kind: statistics.median(v) for kind, v in rate.items()}
summary = {"summary": "median steps/s", **median}
for kind in ("rust-traci", "rust-libsumo"):
    summary[f"ratio {kind} / python"] = round(median[kind] / median["python"], 2)
    summary[f"ratio range {kind} / python"] = [round(min(rate[kind]) / max(rate["python"]), 2),
                                               round(max(rate[kind]) / min(rate["python"]), 2)]
print(json.dumps(summary))
PY
