#!/usr/bin/env bash
# Issue 6 inference benchmark: native rsu-runtime and tract (criterion, `benches/inference.rs`), then onnxruntime
# (`python -m model_export.bench_ort`, one thread), on the same ONNX file and the same recorded scenes
# (`rsu-runtime/benches/scenes/paper.json`), back to back; prints one table.
#
#   scripts/bench-inference.sh [criterion filter]
#
# Runs under `nice -n 19` (the machine is shared); set NICE= to run at normal priority.
set -euo pipefail
cd "$(dirname "$0")/.."
nice_cmd=${NICE-nice -n 19}
python=${PYTHON:-.venv/bin/python}
out=target/bench-inference
mkdir -p "$out"
$nice_cmd cargo bench -p rsu-runtime --features tract --bench inference -- "$@" 2> >(tee "$out/bench.log" >&2)
$nice_cmd env PYTHONPATH=model-export "$python" -m model_export.bench_ort bench \
    --scenes rsu-runtime/benches/scenes/paper.json --model onnx/pareto.onnx --json "$out/onnxruntime.json"
PYTHONPATH=model-export "$python" -m model_export.bench_ort report \
    --criterion target/criterion --native "$out/inputs.json" --ort "$out/onnxruntime.json" | tee "$out/table.md"
