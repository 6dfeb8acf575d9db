#!/usr/bin/env bash
# Every test of the project: formatting and lints, the Rust workspace (unit, property and golden tests),
# the Python package, and the ARM builds (thumbv7em image, aarch64 tests under qemu-user).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh

echo "== cargo fmt --check"
cargo fmt --all -- --check
echo "== cargo clippy (all targets, all features, -D warnings)"
cargo clippy --workspace --all-targets --all-features -- -D warnings
echo "== cargo test --workspace"
cargo test --workspace
echo "== pytest model-export"
.venv/bin/python -m pytest model-export -q
echo "== ARM: thumbv7em-none-eabihf image and aarch64 tests under qemu"
scripts/cross.sh
echo "all tests passed"
