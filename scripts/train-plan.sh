#!/usr/bin/env bash
# What a session starts with: build what training needs and continue every unfinished run of the committed
# training plan (onnx/training/plan.toml) in the background, from each run's last checkpoint (or from zero
# where its directory is gone, which the worker says). The runs live in $RSU_RUNS (default ~/rsu-runs);
# `plan status` tells where they stand, `plan collect` copies their logs into onnx/training/ to be committed.
#
#   scripts/train-plan.sh            # set up, build, start the worker (returns at once)
#   scripts/train-plan.sh status     # any other arguments go to `python -m model_export.plan`
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -gt 0 ]; then
  exec .venv/bin/python -m model_export.plan "$@"
fi
scripts/setup.sh
cargo build --release -p sim-harness --features libsumo
exec .venv/bin/python -m model_export.plan resume --harness target/release/sim-harness
