"""Choose the checkpoint of a training run to ship, on validation traffic, by a rule fixed in advance.

    python -m model_export.select_checkpoint --run DIR [--harness PATH] [--candidates 10]
        [--seeds 101 102 103] [--duration 300] [--omegas 11] [--out DIR/selection]

The rule (`RULE`), written down before any test evaluation and applied as written:

1. Candidates: among the in-training evaluations of a learned actor (at least one update done: those of the
   start steps all evaluate the untrained initialisation), the `--candidates` with the highest hypervolume
   (ties: fewer collisions, then the later step), and the run's last evaluation; each is the ONNX file that
   evaluation exported (`DIR/evals/step<N>/actor.onnx`).
2. Each candidate runs `sim-harness eval` on the run's scenario at every validation seed: `--omegas` ω ×
   `--duration` s, the shield on (as the RSU ships), the native runtime. Validation seeds are used neither in
   training (the run's episode seeds are read from its `episodes.csv` and must not contain them; nor the
   in-training evaluation seed) nor in the test sweep (`TEST_SEEDS`), which this module refuses as validation.
3. The chosen candidate has the highest mean validation hypervolume (the scenario's own objective definition)
   over the seeds; ties go to fewer validation collisions, then to the later step.

Writes `selection.json` (the rule, the seeds, every candidate's in-training and validation figures, the choice,
and how well the in-training hypervolume predicted the validation one: Spearman's ρ over the candidates) and the
chosen `selected.onnx` into `--out`; each candidate's reports stay in `--out/step<N>/seed<S>/`. Finished
evaluations are reused when the command is rerun (the harness keeps its jobs)."""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from model_export import export, train

VALIDATION_SEEDS = (101, 102, 103)
"""Default validation seeds of a paper-scenario run."""
TEST_SEEDS = (2001, 2002, 2003)
"""The test sweep's seeds: never used to choose anything."""
RULE = ("highest mean validation hypervolume (shield on) over the validation seeds among the top in-training "
        "evaluations by hypervolume of a learned actor (updates > 0) and the last one; ties: fewer validation "
        "collisions, then the later step")


class SelectError(RuntimeError):
    """The selection cannot be made as the rule says; the message says why."""


@dataclass(frozen=True)
class Candidate:
    step: int
    model: Path
    training_hypervolume: float
    training_collisions: int


@dataclass
class Validated:
    step: int
    training_hypervolume: float
    training_collisions: int
    hypervolumes: list[float]
    collisions: list[int]
    mean_speed_mps: list[list[float]]
    mean_petrol_co2_g_s: list[list[float]]

    @property
    def mean_hypervolume(self) -> float:
        return sum(self.hypervolumes) / len(self.hypervolumes)

    def rank(self) -> tuple[float, int, int]:
        """The rule as a sort key (smaller is better)."""
        return (-self.mean_hypervolume, sum(self.collisions), -self.step)


def read_rows(path: Path) -> list[dict[str, str]]:
    try:
        with open(path, newline="") as file:
            return list(csv.DictReader(file))
    except FileNotFoundError:
        raise SelectError(f"{path} not found: is {path.parent} a training run directory?") from None


def candidates(run: Path, count: int) -> list[Candidate]:
    """Rule step 1."""
    rows = read_rows(run / "training.csv")
    if not rows:
        raise SelectError(f"{run / 'training.csv'} has no evaluation")

    def of(row: dict[str, str]) -> Candidate:
        step = int(row["step"])
        model = run / "evals" / f"step{step:07d}" / "actor.onnx"
        return Candidate(step, model, float(row["hypervolume"]), int(row["collisions"]))

    learned = [of(row) for row in rows if int(row["updates"] or 0) > 0]
    if not learned:
        raise SelectError(f"{run / 'training.csv'} has no evaluation of a learned actor (no update done yet)")
    every = learned
    ranked = sorted(every, key=lambda c: (-c.training_hypervolume, c.training_collisions, -c.step))
    chosen = {c.step: c for c in ranked[:count]}
    chosen.setdefault(every[-1].step, every[-1])
    missing = [str(c.model) for c in chosen.values() if not c.model.is_file()]
    if missing:
        raise SelectError(f"candidate models missing: {', '.join(missing)}")
    return sorted(chosen.values(), key=lambda c: c.step)


def check_seeds(run: Path, seeds: Sequence[int]) -> None:
    """Rule step 2's separation of validation traffic from training and test traffic."""
    if not seeds:
        raise SelectError("no validation seeds")
    test = sorted(set(seeds) & set(TEST_SEEDS))
    if test:
        raise SelectError(f"validation seeds {test} are test seeds (TEST_SEEDS): choose others")
    if train.EVAL_SEED in seeds:
        raise SelectError(f"validation seed {train.EVAL_SEED} is the in-training evaluation seed")
    trained = {int(row["seed"]) for row in read_rows(run / "episodes.csv")}
    seen = sorted(set(seeds) & trained)
    if seen:
        raise SelectError(f"validation seeds {seen} were training episode seeds of {run}")


def spearman(xs: Sequence[float], ys: Sequence[float]) -> float | None:
    """Spearman's rank correlation (average ranks for ties); None with fewer than 3 points or no spread."""
    def ranks(values: Sequence[float]) -> list[float]:
        order = sorted(range(len(values)), key=lambda i: values[i])
        result = [0.0] * len(values)
        i = 0
        while i < len(order):
            j = i
            while j + 1 < len(order) and values[order[j + 1]] == values[order[i]]:
                j += 1
            for k in range(i, j + 1):
                result[order[k]] = (i + j) / 2.0
            i = j + 1
        return result

    if len(xs) < 3:
        return None
    rx, ry = ranks(xs), ranks(ys)
    mx, my = sum(rx) / len(rx), sum(ry) / len(ry)
    sxy = sum((a - mx) * (b - my) for a, b in zip(rx, ry, strict=True))
    sxx, syy = sum((a - mx) ** 2 for a in rx), sum((b - my) ** 2 for b in ry)
    return sxy / math.sqrt(sxx * syy) if sxx > 0 and syy > 0 else None


def validate(candidate: Candidate, scenario: str, seeds: Sequence[int], args: argparse.Namespace,
             harness: Path) -> Validated:
    """Rule step 2 for one candidate."""
    result = Validated(candidate.step, candidate.training_hypervolume, candidate.training_collisions, [], [], [], [])
    for seed in seeds:
        out = args.out / f"step{candidate.step:07d}" / f"seed{seed}"
        command = [str(harness), "eval", "--model", str(candidate.model), "--scenario", scenario,
                   "--omegas", str(args.omegas), "--duration", str(args.duration), "--seed", str(seed),
                   "--shield", "on", "--sumo", args.sumo, "--out", str(out)]
        completed = subprocess.run(command, stdin=subprocess.DEVNULL, capture_output=True, text=True, check=False)
        if completed.returncode != 0:
            raise SelectError(f"validation of step {candidate.step} at seed {seed} failed "
                              f"(exit {completed.returncode}): {' '.join(command)}\n{completed.stderr[-2000:]}")
        report = json.loads((out / "report.json").read_text())
        result.hypervolumes.append(float(report["fronts"][scenario]["hypervolume"]))
        result.collisions.append(sum(int(r["collisions"]) for r in report["records"]))
        result.mean_speed_mps.append([float(r["mean_speed_mps"]) for r in report["records"]])
        result.mean_petrol_co2_g_s.append([float(r["mean_petrol_co2_g_s"]) for r in report["records"]])
        print(f"[select] step {candidate.step} seed {seed}: hypervolume {result.hypervolumes[-1]:.3f}, "
              f"collisions {result.collisions[-1]}", file=sys.stderr)
    return result


def select(args: argparse.Namespace) -> dict[str, Any]:
    run: Path = args.run
    status = json.loads((run / "status.json").read_text()) if (run / "status.json").is_file() else {}
    scenario = status.get("scenario", "paper")
    if scenario != "paper":
        raise SelectError(f"{run} trained the {scenario} scenario; this rule's sweep is the paper scenario's")
    check_seeds(run, args.seeds)
    harness = train.resolve_harness(args.harness)
    validated = [validate(c, scenario, args.seeds, args, harness) for c in candidates(run, args.candidates)]
    chosen = min(validated, key=Validated.rank)
    export.atomic_write_bytes(args.out / "selected.onnx",
                              (run / "evals" / f"step{chosen.step:07d}" / "actor.onnx").read_bytes())
    document = {
        "rule": RULE, "run": str(run), "scenario": scenario, "seed": status.get("seed"),
        "validation": {"seeds": list(args.seeds), "omegas": args.omegas, "duration_s": args.duration,
                       "shield": "on", "demand_veh_h": 1200},
        "test_seeds_reserved": list(TEST_SEEDS),
        "candidates": [{**asdict(v), "mean_hypervolume": v.mean_hypervolume} for v in validated],
        "chosen_step": chosen.step,
        "chosen_mean_hypervolume": chosen.mean_hypervolume,
        "spearman_training_vs_validation": spearman([v.training_hypervolume for v in validated],
                                                    [v.mean_hypervolume for v in validated]),
    }
    export.atomic_write_bytes(args.out / "selection.json", (json.dumps(document, indent=2) + "\n").encode())
    print(f"[select] chosen: step {chosen.step}, mean validation hypervolume {chosen.mean_hypervolume:.3f} "
          f"over seeds {list(args.seeds)}; Spearman ρ (training vs validation) "
          f"{document['spearman_training_vs_validation']}; wrote {args.out / 'selection.json'}", file=sys.stderr)
    return document


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m model_export.select_checkpoint",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="training run directory")
    parser.add_argument("--harness", type=Path, default=None,
                        help="sim-harness binary (default $SIM_HARNESS, else target/release/sim-harness)")
    parser.add_argument("--candidates", type=int, default=10, help="top in-training evaluations to validate")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(VALIDATION_SEEDS))
    parser.add_argument("--duration", type=float, default=300.0, help="simulated s per ω and seed")
    parser.add_argument("--omegas", type=int, default=11)
    parser.add_argument("--sumo", choices=("traci", "libsumo"), default="libsumo")
    parser.add_argument("--out", type=Path, default=None, help="default RUN/selection")
    args = parser.parse_args(argv)
    if args.candidates <= 0 or args.omegas < 2 or not args.duration > 0:
        parser.error("--candidates must be positive, --omegas at least 2 and --duration positive")
    if args.out is None:
        args.out = args.run / "selection"
    return args


def main(argv: Sequence[str] | None = None) -> int:
    try:
        select(parse_args(argv))
    except (SelectError, train.TrainError) as error:
        raise SystemExit(f"model_export.select_checkpoint: error: {error}") from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
