#!/usr/bin/env bash
# Issue 6 scaling: native per-step inference at N = 1..32 (criterion, `benches/inference.rs` groups
# per_step_*), and closed-loop `sim-harness run` (paper scenario, native policy, shield on, seed 1, ω = 0.5) at
# 600, 1200, 1800 and 2400 veh/h, with SUMO over TraCI and in-process (libsumo), one after the other; then the
# figure and table
# (`python -m model_export.bench_scaling`).
#   scripts/bench-scaling.sh [DURATION_S=1800]
set -euo pipefail
cd "$(dirname "$0")/.."
duration=${1:-1800}
out=results/bench-scaling
python=${PYTHON:-.venv/bin/python}
cargo bench -p rsu-runtime --features std --bench inference -- per_step
cargo build --release -q -p sim-harness --features libsumo
for demand in 600 1200 1800 2400; do
  target/release/sim-harness run --scenario paper --duration "$duration" --seed 1 --omega 0.5 \
    --demand "$demand" --out "$out/d$demand" >/dev/null
  target/release/sim-harness run --scenario paper --duration "$duration" --seed 1 --omega 0.5 \
    --demand "$demand" --sumo libsumo --out "$out/libsumo/d$demand" >/dev/null 2>"$out/libsumo-d$demand.stderr"
done
PYTHONPATH=model-export "$python" -m model_export.bench_scaling --criterion target/criterion --runs "$out" \
    --out sim-harness/figures
