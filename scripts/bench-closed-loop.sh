#!/usr/bin/env bash
# Closed-loop steps per second: `sim-harness run` (Rust TraCI client, native policy, shield on) against the
# Python peer sim-harness/bench/python_traci_loop.py (TraCI + onnxruntime, no shield) on the same SUMO
# configuration (paper scenario, same seed and demand), back to back, REPEATS times each, then the medians and
# their ratio (this machine is noisy: one pair of runs can differ by 30 %).
#   scripts/bench-closed-loop.sh [DURATION_S=600] [REPEATS=5]
set -euo pipefail
cd "$(dirname "$0")/.."
duration=${1:-600}
repeats=${2:-5}
out=results/bench-closed-loop
cargo build --release -q -p sim-harness
mkdir -p "$out"
lines=$out/runs.jsonl
: > "$lines"
for i in $(seq "$repeats"); do
  target/release/sim-harness run --scenario paper --duration "$duration" --seed 1 --omega 0.5 \
    --out "$out/rust" >/dev/null
  .venv/bin/python - "$out/rust" <<'PY'
import csv, json, sys
run = json.load(open(f"{sys.argv[1]}/run.json"))
rows = list(csv.DictReader(open(f"{sys.argv[1]}/steps.csv")))
mean_vehicles = sum(int(r["vehicles"]) for r in rows) / len(rows)
print(json.dumps({"loop": "rust (sim-harness run, native, shield on)", "steps": run["steps"],
                  "wall_s": round(run["wall_s"], 3), "steps_per_s": round(run["steps"] / run["wall_s"], 1),
                  "mean_vehicles": round(mean_vehicles, 2)}))
PY
  .venv/bin/python sim-harness/bench/python_traci_loop.py --config "$out/rust/sumo/paper.sumocfg" \
    --model onnx/pareto.onnx --omega 0.5 2>/dev/null
done | tee "$lines"
.venv/bin/python - "$lines" <<'PY'
import json, statistics, sys
runs = [json.loads(line) for line in open(sys.argv[1]) if line.startswith("{")]  # traci prints its retries
rate = {kind: [r["steps_per_s"] for r in runs if r["loop"].startswith(kind)] for kind in ("rust", "python")}
if not all(rate.values()):
    sys.exit("bench-closed-loop: a loop produced no result")
median = {kind: statistics.median(v) for kind, v in rate.items()}
print(json.dumps({"summary": "median steps/s", "rust": median["rust"], "python": median["python"],
                  "ratio": round(median["rust"] / median["python"], 2),
                  "ratio_range": [round(min(rate["rust"]) / max(rate["python"]), 2),
                                  round(max(rate["rust"]) / min(rate["python"]), 2)]}))
PY
