#!/usr/bin/env bash
# Soak test: long ω sweeps in real SUMO with the release binary, shield on at 1200, 1800 and 2400 veh/h and
# shield off at 1200 veh/h, and the adversarial policies (the model's decoder edited to always hold, brake,
# throttle, or saturate: python -m model_export.adversarial) at 1200 and 2400 veh/h behind the shield; then a
# table of collisions per run (one run = one ω) and per simulated hour, and of runs that stalled (gridlock: no
# trip finished for 120 s).
#   scripts/soak.sh [HOURS=10] [OMEGAS=11] [SWEEPS="1200:on 1800:on 2400:on 1200:off 1200:on:hold …"]
# A sweep is DEMAND:on|off (veh/h, shield) for the model's ω sweep, or DEMAND:on|off:ADVERSARY with ADVERSARY one
# of hold, brake, throttle, saturated: one run of HOURS (an edited model does not depend on ω).
# $SOAK_MODEL names the model (default onnx/pareto.onnx), $SIM_HARNESS a harness binary to use instead of building
# target/release/sim-harness, and $SOAK_SUMO (traci, the default, or libsumo with a harness built with
# --features libsumo) how it talks to SUMO.
# Each sweep is `sim-harness eval --duration HOURS*3600 --omegas OMEGAS --shield on|off --demand D` into
# $SOAK_OUT/<demand>_shield_<on|off>[_<adversary>]/ (log beside it; $SOAK_OUT defaults to results/soak, and a soak
# longer than a session belongs outside the work tree, e.g. SOAK_OUT=~/rsu-runs/soak); rerunning resumes from the
# finished jobs. The table is printed and written to $SOAK_OUT/summary.txt. Exits 1 if a sweep failed (the others
# still run).
set -euo pipefail
cd "$(dirname "$0")/.."
hours=${1:-10}
omegas=${2:-11}
adversaries="hold brake throttle saturated"
default_sweeps="1200:on 1800:on 2400:on 1200:off"
for a in $adversaries; do default_sweeps+=" 1200:on:$a 2400:on:$a"; done
sweep_list=${3:-$default_sweeps}
model=${SOAK_MODEL:-onnx/pareto.onnx}
if ! duration=$(awk -v h="$hours" 'BEGIN { if (h !~ /^[0-9]*\.?[0-9]+$/ || h + 0 <= 0) exit 1; printf "%g", h * 3600 }'); then
  echo "soak.sh: HOURS must be a positive number, got '$hours'" >&2
  exit 2
fi
if ! [[ "$omegas" =~ ^[1-9][0-9]*$ ]]; then
  echo "soak.sh: OMEGAS must be a positive integer, got '$omegas'" >&2
  exit 2
fi
for run in $sweep_list; do
  if ! [[ "$run" =~ ^[1-9][0-9]*:(on|off)(:(hold|brake|throttle|saturated))?$ ]]; then
    echo "soak.sh: a sweep is DEMAND:on|off[:hold|brake|throttle|saturated] (veh/h, shield, adversary), got '$run'" >&2
    exit 2
  fi
done
python=python3
[[ -x .venv/bin/python ]] && python=.venv/bin/python
export PATH="$PWD/.venv/bin:$PATH"
out=${SOAK_OUT:-results/soak}
mkdir -p "$out"
if [[ -n "${SIM_HARNESS:-}" ]]; then
  bin=$SIM_HARNESS
  [[ -x "$bin" ]] || { echo "soak.sh: SIM_HARNESS=$bin is not an executable" >&2; exit 2; }
else
  cargo build --release -q -p sim-harness
  bin=target/release/sim-harness
fi
sumo=${SOAK_SUMO:-traci}
if ! [[ "$sumo" =~ ^(traci|libsumo)$ ]]; then
  echo "soak.sh: SOAK_SUMO must be traci or libsumo, got '$sumo'" >&2
  exit 2
fi

failed=0
sweeps=()
made=0
for run in $sweep_list; do
  IFS=: read -r demand shield adversary <<<"$run"
  name="${demand}_shield_${shield}"
  sweep_model=$model
  sweep_omegas=$omegas
  if [[ -n "$adversary" ]]; then
    if [[ $made == 0 ]]; then
      "$python" -m model_export.adversarial make --model "$model" --out "$out/adversarial" >&2
      made=1
    fi
    name+="_$adversary"
    sweep_model="$out/adversarial/$adversary.onnx"
    sweep_omegas=1
  fi
  sweeps+=("$name")
  echo "== $name: eval --model $sweep_model --duration $duration --omegas $sweep_omegas --shield $shield" \
    "--demand $demand --sumo $sumo" >&2
  if ! "$bin" eval --model "$sweep_model" --duration "$duration" --omegas "$sweep_omegas" --shield "$shield" \
      --demand "$demand" --sumo "$sumo" --out "$out/$name" >"$out/$name.log" 2>&1; then
    echo "soak.sh: $name failed; see $out/$name.log:" >&2
    tail -n 5 "$out/$name.log" >&2
    failed=1
  fi
done

SOAK_MODEL_LINE="$model (sha256 $(sha256sum "$model" | cut -c1-16))" \
  "$python" - "$out" "$hours" "$omegas" "${sweeps[@]}" <<'PY'
import json, os, sys

out, hours, omegas, names = sys.argv[1], float(sys.argv[2]), int(sys.argv[3]), sys.argv[4:]
head = f"{'sweep':<24} {'veh/h':>6} {'shield':>6} {'runs':>5} {'sim h':>7} {'trips':>8} {'collisions':>10} " \
       f"{'per run':>8} {'max/run':>8} {'per sim h':>10} {'stalled':>8}"
lines = [f"soak: {omegas} ω (adversaries: 1) x {hours:g} simulated h per sweep; model {os.environ['SOAK_MODEL_LINE']}",
         head]
for name in names:
    path = os.path.join(out, name, "report.json")
    try:
        report = json.load(open(path))
    except (OSError, ValueError) as e:
        lines.append(f"{name:<24} no report ({e})")
        continue
    config, records = report["config"], report["records"]
    runs = len(records)
    sim_h = runs * config["duration_s"] / 3600.0
    collisions = [r["collisions"] for r in records]
    total = sum(collisions)
    lines.append(
        f"{name:<24} {config.get('demand_veh_h', 1200):>6g} {('on' if config['shield'] else 'off'):>6} {runs:>5} "
        f"{sim_h:>7.2f} {sum(r['trips'] for r in records):>8} {total:>10} {total / runs:>8.2f} "
        f"{max(collisions):>8} {total / sim_h:>10.3f} {sum(r.get('stalled_episodes', 0) for r in records):>8}"
    )
text = "\n".join(lines) + "\n"
print(text, end="")
tmp = os.path.join(out, f".summary.txt.tmp-{os.getpid()}")
with open(tmp, "w") as f:
    f.write(text)
    f.flush()
    os.fsync(f.fileno())
os.replace(tmp, os.path.join(out, "summary.txt"))
PY
echo "wrote $out/summary.txt" >&2
exit "$failed"
