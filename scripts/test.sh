#!/usr/bin/env bash
# Every test of the project: formatting and lints (Rust code and docs; ruff and mypy on the Python package),
# the Rust workspace (unit, property, golden and doc tests), the Python package, the ARM builds (thumbv7em
# image, aarch64 tests under qemu-user), and a bounded fuzz run of each cargo-fuzz target (FUZZ_SECONDS,
# default 60).
set -euo pipefail
cd "$(dirname "$0")/.."

# The disk is shared with other machines and its free space varies (seen: 287 MB to 80 GB); a clean run
# of this script writes about 12 GB (venv 6 GB, target/debug 3.5 GB, the ARM, firmware and fuzz builds).
# Say what there is, so a "no space left" failure explains itself; CI builds each crate once, so it skips
# incremental state.
echo "== disk: $(df -h --output=avail . | tail -1 | tr -d ' ') free in $(df --output=target . | tail -1)"
if [ "${CI:-}" = true ]; then export CARGO_INCREMENTAL=0; fi
scripts/setup.sh

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== ruff and mypy (model-export; configured in its pyproject.toml)"
(cd model-export && ../.venv/bin/ruff check model_export tests && ../.venv/bin/mypy)
echo "== cargo clippy (all targets, all features, -D warnings)"
cargo clippy --workspace --all-targets --all-features -- -D warnings
echo "== cargo doc (no deps, all features, -D warnings: broken or private intra-doc links, bad HTML)"
RUSTDOCFLAGS="-D warnings" cargo doc --no-deps --workspace --all-features
echo "== cargo test --workspace"
cargo test --workspace
echo "== libsumo (SUMO in-process): sumo-traci's backend, and the harness's same traffic as over TraCI"
cargo test -p sumo-traci --features libsumo
cargo test -p sim-harness --features libsumo --test libsumo -- libsumo both_couplings
echo "== pytest model-export"
.venv/bin/python -m pytest model-export -q
echo "== ARM: thumbv7em-none-eabihf image and aarch64 tests under qemu"
scripts/cross.sh
echo "== fuzz: each cargo-fuzz target for a bounded time (nightly)"
scripts/fuzz.sh "${FUZZ_SECONDS:-60}"
echo "all tests passed"
