#!/usr/bin/env bash
# Installs everything the project needs on a fresh Debian machine with rustup and Python 3.11:
# Debian packages for the ARM cross builds, the ARM Rust targets, and the project-local venv (.venv) with
# the pinned Python packages. Idempotent: steps already done are skipped.
set -euo pipefail
cd "$(dirname "$0")/.."

need_apt=()
command -v qemu-aarch64 >/dev/null || need_apt+=(qemu-user)
command -v aarch64-linux-gnu-gcc >/dev/null || need_apt+=(gcc-aarch64-linux-gnu libc6-dev-arm64-cross)
# qemu-system-arm runs the Cortex-M7 firmware image (mps2-an500) to measure its peak stack.
command -v qemu-system-arm >/dev/null || need_apt+=(qemu-system-arm)
# Xvfb gives sumo-gui a display in the test of the env's render_mode="human" (skipped without one).
command -v Xvfb >/dev/null || need_apt+=(xvfb)
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "== apt: ${need_apt[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

for target in thumbv7em-none-eabihf aarch64-unknown-linux-gnu; do
  rustup target list --installed | grep -qx "$target" || rustup target add "$target"
done

if [ ! -x .venv/bin/python ]; then
  echo "== venv: .venv"
  python3 -m venv .venv
fi
# SUMO (netconvert, sumo, sumo-gui) comes from the eclipse-sumo package, pinned as model-export's `sumo` extra;
# the harness finds it in .venv/bin. `test` adds pytest and MO-Gymnasium, `lint` ruff and mypy.
EXTRAS="sumo,test,lint,bench"
# The stamp skips the (large) torch install when the pinned requirements have not changed.
stamp=.venv/.setup.stamp
want=$(cat model-export/pyproject.toml <(echo "$EXTRAS") | sha256sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "== pip: model-export[$EXTRAS] and its pinned dependencies"
  .venv/bin/pip install -q --disable-pip-version-check -e "model-export[$EXTRAS]"
  echo "$want" > "$stamp"
fi
# The packed trunk's C++ half, compiled once into torch's extension cache (~30 s; a no-op when unchanged).
.venv/bin/python -c "from model_export import native; native.main()"
echo "setup done"
