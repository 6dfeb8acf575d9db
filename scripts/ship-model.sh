#!/usr/bin/env bash
# Ship a trained policy: choose the checkpoint of a finished paper-scenario run by the fixed rule on validation
# traffic, export it to onnx/pareto.onnx with its provenance in the metadata, and regenerate everything made
# from the model: the golden outputs, the native weight blob, the committed evaluation figures with the
# baselines (sim-harness/figures/), onnx/metrics.json, and the test sweep's claims (results/claims/claims.md,
# for the docs). The shipped model's own evidence (the selection, the claims' figures, the select example) is
# kept beside it in onnx/evidence/. The firmware's figures come from scripts/cross.sh (part of scripts/test.sh).
#
#   scripts/ship-model.sh RUN_DIR        # e.g. ~/rsu-runs/paper/seed1
#
# Stop the training worker first (scripts/train-plan.sh stop) so that the sweeps do not share the cores with it,
# and resume it after (scripts/train-plan.sh). Needs the release harness with libsumo
# (cargo build --release -p sim-harness --features libsumo, or $SIM_HARNESS naming one).
set -euo pipefail
cd "$(dirname "$0")/.."
run=${1:?usage: scripts/ship-model.sh RUN_DIR}
[ -f "$run/status.json" ] || { echo "ship-model: $run is not a training run directory (no status.json)" >&2; exit 1; }
harness=${SIM_HARNESS:-target/release/sim-harness}
py=.venv/bin/python

echo "== choose the checkpoint on validation traffic (model_export.select_checkpoint)"
$py -m model_export.select_checkpoint --run "$run" --harness "$harness" --out "$run/selection"
selection="$run/selection/selection.json"
read -r scenario seed step hv seeds < <($py - "$selection" <<'EOF'
import json, sys
d = json.load(open(sys.argv[1]))
print(d["scenario"], d["seed"], d["chosen_step"], f"{d['chosen_mean_hypervolume']:.4f}",
      ",".join(map(str, d["validation"]["seeds"])))
EOF
)
commit=$(git rev-parse HEAD)
training_commits=$($py - "$run/provenance.csv" <<'EOF'
import csv, sys
print(";".join(sorted({row["commit"][:12] for row in csv.DictReader(open(sys.argv[1]))})))
EOF
)

echo "== export step $step of $scenario seed $seed to onnx/pareto.onnx"
$py -m model_export.export --checkpoint "$run/selection/selected.onnx" \
  --source "train:$scenario:seed$seed:step$step" \
  --meta "rsu.train.scenario=$scenario" --meta "rsu.train.seed=$seed" --meta "rsu.train.step=$step" \
  --meta "rsu.train.commits=$training_commits" --meta "rsu.export.commit=$commit" \
  --meta "rsu.validation.seeds=$seeds" --meta "rsu.validation.hypervolume=$hv" \
  --meta "rsu.validation.rule=model_export.select_checkpoint.RULE"
$harness weights

echo "== figures: baselines and the ω sweep on the paper scenario (600 s, seed 1)"
$harness baselines --duration 600 --out results/ship/baselines
cp results/ship/baselines/baselines.json sim-harness/figures/baselines.json
$harness eval --model onnx/pareto.onnx --omegas 11 --duration 600 --sumo libsumo \
  --baselines sim-harness/figures/baselines.json --out results/ship/eval
cp results/ship/eval/report.json results/ship/eval/*.svg sim-harness/figures/
$harness check --report sim-harness/figures/report.json --write-metrics onnx/metrics.json

echo "== the claims on test traffic (model_export.claims: 1200, 1800, 2400 veh/h; seeds 2001-2003)"
$py -m model_export.claims --model onnx/pareto.onnx --harness "$harness" --out results/claims
echo "== the operator's rule on test traffic: the fairest Pareto policy with a CO2 rate at most the sweep's upper"
echo "   quartile and a speed at least its lower quartile (1200 veh/h, seed 2001, shield on)"
report=results/claims/demand1200/seed2001/shield-on/report.json
read -r cap floor < <($py - "$report" <<'EOF'
import json, statistics, sys
records = json.load(open(sys.argv[1]))["records"]
print(f"{statistics.quantiles([r['mean_petrol_co2_g_s'] for r in records], n=4)[2]:.3f}",
      f"{statistics.quantiles([r['mean_speed_mps'] for r in records], n=4)[0]:.3f}")
EOF
)
$harness select --report "$report" --max-co2 "$cap" --min-speed "$floor" | tee results/claims/select.txt
mkdir -p onnx/evidence
cp "$selection" onnx/evidence/selection.json
cp results/claims/claims.json results/claims/select.txt onnx/evidence/
echo "shipped step $step of $run; claims in results/claims/claims.md, the select example in results/claims/select.txt"
