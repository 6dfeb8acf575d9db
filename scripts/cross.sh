#!/usr/bin/env bash
# ARM builds of the project, with sizes and timings:
#   1. rsu-runtime for thumbv7em-none-eabihf (Cortex-M7), with and without its default features: the
#      no_std build must never pull in std;
#   2. the firmware image (firmware/, STM32H743-like, weights in flash): fmt and clippy, release
#      build, section sizes at opt-level 3 and "s", and, where qemu-system-arm is installed, a run under
#      QEMU's mps2-an500 (Cortex-M7) that reports the stack high-water mark and fails above the 64 KiB RAM budget;
#   3. rsu-runtime for aarch64-unknown-linux-gnu: release build, and its tests under qemu-user
#      (linker and runner in .cargo/config.toml);
#   4. with FULL=1 only: the sim-harness release binary for aarch64 (pulls in tract: ~8 min cold).
# Installs nothing except missing rustup targets; the Debian packages (gcc-aarch64-linux-gnu,
# libc6-dev-arm64-cross, qemu-user; optionally qemu-system-arm) come from scripts/setup.sh or CI.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD

THUMB=thumbv7em-none-eabihf
AARCH64=aarch64-unknown-linux-gnu
FULL=${FULL:-0}

for target in "$THUMB" "$AARCH64"; do
  rustup target list --installed | grep -qx "$target" || rustup target add "$target"
done
for tool in aarch64-linux-gnu-gcc qemu-aarch64 readelf; do
  command -v "$tool" >/dev/null || { echo "cross.sh: $tool is missing (run scripts/setup.sh)" >&2; exit 1; }
done

# shellcheck source=scripts/timed.sh
source scripts/timed.sh
header() { printf '\n======== %s\n' "$*"; }

# sizes ELF: the allocated sections (`size -A` style, decimal bytes) and their totals. From
# readelf's section headers, so it needs no ARM binutils: PROGBITS read-only -> text (flash),
# PROGBITS writable -> data (flash load image and RAM), NOBITS -> bss (RAM).
sizes() {
  local elf=$1 name type addr off size es flags rest bytes text=0 data=0 bss=0
  printf '  %-22s %10s  %s\n' section bytes address
  while read -r name type addr off size es flags rest; do
    [[ $flags == *A* ]] || continue
    bytes=$((16#$size))
    printf '  %-22s %10d  0x%s\n' "$name" "$bytes" "$addr"
    if [[ $type == NOBITS ]]; then
      bss=$((bss + bytes))
    elif [[ $flags == *W* ]]; then
      data=$((data + bytes))
    else
      text=$((text + bytes))
    fi
  done < <(readelf -SW "$elf" | sed -nE 's/^ *\[ *[0-9]+\] +//p')
  printf '  totals: text+rodata %d B, data %d B, bss %d B\n' "$text" "$data" "$bss"
  SIZE_TEXT=$text SIZE_DATA=$data SIZE_BSS=$bss
}

# symbol_size ELF NAME: the size of the first symbol whose name contains NAME.
symbol_size() {
  # awk reads to the end: an early `exit` would SIGPIPE readelf and fail the pipeline.
  readelf -sW "$1" | awk -v n="$2" '!found && index($8, n) { print $3; found = 1 }'
}

header "1. rsu-runtime for $THUMB (no_std)"
timed "rsu-runtime $THUMB --no-default-features" \
  cargo build -p rsu-runtime --no-default-features --target "$THUMB"
timed "rsu-runtime $THUMB (default: embedded-model)" \
  cargo build -p rsu-runtime --target "$THUMB"

header "2. firmware image for $THUMB (firmware/)"
cd "$root/firmware"
timed "firmware fmt --check" cargo fmt --check
timed "firmware clippy -D warnings" cargo clippy --release -- -D warnings
timed "firmware clippy --features qemu -D warnings" cargo clippy --release --features qemu -- -D warnings
for profile in release release-size; do
  timed "firmware build --profile $profile" cargo build --profile "$profile"
  elf=target/$THUMB/$profile/rsu-firmware
  echo "-- $elf ($([[ $profile == release ]] && echo 'opt-level 3' || echo 'opt-level "s"'))"
  sizes "$elf"
  weights=$(symbol_size "$elf" EMBEDDED_WEIGHTS)
  printf '  flash %d B (of which weights %d B), static RAM %d B\n' \
    $((SIZE_TEXT + SIZE_DATA)) "${weights:-0}" $((SIZE_DATA + SIZE_BSS))
done
if command -v qemu-system-arm >/dev/null; then
  echo "-- under qemu-system-arm -machine mps2-an500 (Cortex-M7): ticks, RAM and stack high-water"
  # Its own profile directory, so the hardware image above stays where it is.
  qemu_log=$(mktemp)
  timed "firmware run under QEMU" bash -c "set -o pipefail; timeout 300 cargo run --profile qemu --features qemu 2>&1 | tee $qemu_log"
  # Issue 6's RAM budget at N_MAX = 32: static RAM plus the deepest stack (start-up or loop) under 64 KiB.
  static_ram=$(sed -nE 's/^ram: .*static ([0-9]+) B.*/\1/p' "$qemu_log")
  read -r stack_init stack_loop < <(sed -nE 's/^stack: high-water ([0-9]+) B in start-up \+ init, ([0-9]+) B in the loop.*/\1 \2/p' "$qemu_log")
  rm -f "$qemu_log"
  if [[ -z $static_ram || -z $stack_loop ]]; then
    echo "cross.sh: the QEMU run printed no RAM / stack report" >&2
    exit 1
  fi
  worst=$((static_ram + (stack_init > stack_loop ? stack_init : stack_loop)))
  echo "  RAM at the worst moment: $worst B (static $static_ram + stack max($stack_init, $stack_loop)); budget 65536 B"
  if ((worst > 65536)); then
    echo "cross.sh: the firmware needs $worst B of RAM at its worst moment, over the 64 KiB budget" >&2
    exit 1
  fi
else
  echo "-- qemu-system-arm not installed: skipping the QEMU run (stack high-water mark)"
fi
cd "$root"

header "3. rsu-runtime for $AARCH64"
timed "rsu-runtime $AARCH64 --release" cargo build -p rsu-runtime --target "$AARCH64" --release
timed "rsu-runtime tests under qemu-aarch64" cargo test -p rsu-runtime --features std --target "$AARCH64"

header "4. sim-harness release binary for $AARCH64"
if [[ $FULL == 1 ]]; then
  timed "sim-harness $AARCH64 --release" cargo build -p sim-harness --release --target "$AARCH64"
  elf=target/$AARCH64/release/sim-harness
  sizes "$elf"
  stripped=$(mktemp)
  aarch64-linux-gnu-strip -o "$stripped" "$elf"
  printf '  file %d B with debug info, %d B stripped\n' "$(stat -c %s "$elf")" "$(stat -c %s "$stripped")"
  rm -f "$stripped"
else
  echo "skipped (FULL=1 builds it; it pulls in tract)"
fi

header "timings"
printf '%s\n' "${timings[@]}"
echo "cross.sh done"
