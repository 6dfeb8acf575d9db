#!/usr/bin/env bash
# Every test of the project: formatting and lints (Rust code and docs; ruff and mypy on the Python package),
# the Rust workspace (unit, property, golden and doc tests), the Python package, the ARM builds (thumbv7em
# image, aarch64 tests under qemu-user), and a bounded fuzz run of each cargo-fuzz target (FUZZ_SECONDS,
# default 60).
set -euo pipefail
cd "$(dirname "$0")/.."

# The disk is shared with other machines and its free space varies (seen: 287 MB to 80 GB); a clean run
# of this script writes about 12 GB (venv 6 GB, target/debug 3.5 GB, the ARM, firmware and fuzz builds).
# Say what there is, so a "no space left" failure explains itself. CI builds each crate once, so it skips
# incremental state, and its debug builds keep line tables only (backtraces still name file and line): full
# debuginfo makes every test binary several times larger, and linking them is a large part of the build.
echo "== disk: $(df -h --output=avail . | tail -1 | tr -d ' ') free in $(df --output=target . | tail -1)"
if [ "${CI:-}" = true ]; then export CARGO_INCREMENTAL=0 CARGO_PROFILE_DEV_DEBUG=line-tables-only; fi
# stage NAME CMD...: runs CMD under a "== NAME" header and records its wall time; the table of every stage's
# time is printed at the end, on failure too, so a slow or failing stage names itself.
# shellcheck source=scripts/timed.sh
source scripts/timed.sh
stage() {
  echo "== $1"
  timed "$@"
}
report() {
  local rc=$?
  printf '\n== stage times (total %ss)\n' "$SECONDS"
  printf '%s\n' "${timings[@]}"
  [ "$rc" -eq 0 ] && echo "all tests passed"
}
trap report EXIT

stage "setup (scripts/setup.sh)" scripts/setup.sh
stage "cargo fmt --check" cargo fmt --all -- --check
lint_python() { (cd model-export && ../.venv/bin/ruff check model_export tests && ../.venv/bin/mypy); }
stage "ruff and mypy (model-export; configured in its pyproject.toml)" lint_python
stage "cargo clippy (all targets, all features, -D warnings)" \
  cargo clippy --workspace --all-targets --all-features -- -D warnings
# -D warnings: broken or private intra-doc links, bad HTML.
stage "cargo doc (no deps, all features, -D warnings)" \
  env RUSTDOCFLAGS="-D warnings" cargo doc --no-deps --workspace --all-features
stage "cargo test --workspace" cargo test --workspace
# libsumo: sumo-traci's in-process backend, and the harness's same traffic as over TraCI.
stage "libsumo: sumo-traci" cargo test -p sumo-traci --features libsumo
stage "libsumo: the harness against TraCI" \
  cargo test -p sim-harness --features libsumo --test libsumo -- libsumo both_couplings
stage "pytest model-export" .venv/bin/python -m pytest model-export -q
stage "ARM: thumbv7em-none-eabihf image and aarch64 tests under qemu" scripts/cross.sh
stage "fuzz: each cargo-fuzz target for ${FUZZ_SECONDS:-60}s (nightly)" scripts/fuzz.sh "${FUZZ_SECONDS:-60}"
