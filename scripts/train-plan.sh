#!/usr/bin/env bash
# What a session starts with: build what training needs and continue every unfinished run of the committed
# training plan (training/plan.toml) in the background, from each run's last checkpoint (or from zero
# where its directory is gone, which the worker says). The runs live in $RSU_RUNS (default ~/rsu-runs);
# `plan status` tells where they stand, `plan collect` copies their logs into training/ to be committed.
#
#   scripts/train-plan.sh            # set up, build, start the worker (returns at once)
#   scripts/train-plan.sh status     # any other arguments go to `python -m model_export.plan`
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -gt 0 ]; then
  exec .venv/bin/python -m model_export.plan "$@"
fi
# With autogroup scheduling (Linux's default for desktop sessions) CPU time is shared between sessions before
# niceness counts, so a `nice -n 19` build started from another shell still takes half the cores from training.
if [ "$(cat /proc/sys/kernel/sched_autogroup_enabled 2>/dev/null || echo 0)" = 1 ]; then
  echo "train-plan: kernel.sched_autogroup_enabled is 1: nice'd jobs in other sessions compete with training as" \
    "equals; 'sysctl -w kernel.sched_autogroup_enabled=0' (as root) makes nice -n 19 yield to it" >&2
fi
scripts/setup.sh
# The training harness is built beside the runs, outside the work tree: a new session's checkout then reuses the
# compiled dependencies (only the workspace's own crates are rebuilt) and the worker's binary is not inside a
# tree that the next checkout replaces.
runs=${RSU_RUNS:-$HOME/rsu-runs}
export CARGO_TARGET_DIR="$runs/cargo-target"
cargo build --release -p sim-harness --features libsumo
exec .venv/bin/python -m model_export.plan resume --harness "$CARGO_TARGET_DIR/release/sim-harness"
