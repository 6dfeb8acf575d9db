"""Choosing and testing a model to ship, end to end on a tiny real paper-scenario run: the checkpoint rule on
validation seeds (`select_checkpoint`), its refusal of test or training seeds, and the test sweep with its
summary (`claims`), all through the real debug `sim-harness` and SUMO."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch

from model_export import claims, select_checkpoint, train

HARNESS = Path(__file__).resolve().parents[2] / "target" / "debug" / "sim-harness"
pytestmark = pytest.mark.skipif(not HARNESS.is_file(),
                                reason=f"{HARNESS} not built (cargo test builds it before pytest runs)")


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A paper-scenario run of 10 s episodes with three in-training evaluations (3 ω × 10 s)."""
    out = tmp_path_factory.mktemp("paper-run")
    threads = torch.get_num_threads()
    try:
        train.train(train.parse_args([
            "--scenario", "paper", "--seed", "5", "--harness", str(HARNESS), "--steps", "200", "--start-steps",
            "100", "--batch-size", "16", "--eval-every", "100", "--eval-omegas", "3", "--eval-duration", "10",
            "--eval-jobs", "2", "--episode-duration", "10", "--out", str(out)]))
    finally:
        torch.set_num_threads(threads)
    return out


def test_the_rule_picks_the_best_validation_hypervolume_among_the_candidates(paper_run: Path) -> None:
    rows = list(csv.DictReader(open(paper_run / "training.csv")))
    assert len(rows) >= 3
    out = paper_run / "selection"
    assert select_checkpoint.main(["--run", str(paper_run), "--harness", str(HARNESS), "--candidates", "1",
                                   "--seeds", "101", "102", "--duration", "10", "--omegas", "3",
                                   "--sumo", "traci"]) == 0
    document = json.loads((out / "selection.json").read_text())
    steps = [c["step"] for c in document["candidates"]]
    learned = [r for r in rows if int(r["updates"]) > 0]
    assert learned and int(rows[0]["updates"]) == 0
    best_training = max(learned, key=lambda r: (float(r["hypervolume"]), -int(r["collisions"]), int(r["step"])))
    # The top in-training evaluation of a learned actor and the last one; each validated on both seeds.
    assert set(steps) == {int(best_training["step"]), int(rows[-1]["step"])}
    assert all(len(c["hypervolumes"]) == 2 for c in document["candidates"])
    chosen = max(document["candidates"],
                 key=lambda c: (c["mean_hypervolume"], -sum(c["collisions"]), c["step"]))
    assert document["chosen_step"] == chosen["step"]
    assert (out / "selected.onnx").read_bytes() == (
        paper_run / "evals" / f"step{chosen['step']:07d}" / "actor.onnx").read_bytes()
    report = json.loads((out / f"step{chosen['step']:07d}" / "seed101" / "report.json").read_text())
    assert report["config"]["seed"] == 101 and report["config"]["shield"] is True


def test_evaluations_of_the_untrained_actor_are_never_candidates(tmp_path: Path) -> None:
    (tmp_path / "training.csv").write_text(
        "step,hypervolume,collisions,updates\n0,688.2,25,0\n5809,688.2,25,0\n")
    with pytest.raises(select_checkpoint.SelectError, match="no evaluation of a learned actor"):
        select_checkpoint.candidates(tmp_path, 10)


@pytest.mark.parametrize(("seeds", "message"), [
    (["2001"], "are test seeds"),
    ([str(train.EVAL_SEED)], "in-training evaluation seed"),
])
def test_validation_seeds_must_be_unseen(paper_run: Path, seeds: list[str], message: str) -> None:
    with pytest.raises(SystemExit, match=message):
        select_checkpoint.main(["--run", str(paper_run), "--harness", str(HARNESS), "--seeds", *seeds])


def test_a_training_seed_is_refused_as_validation(paper_run: Path) -> None:
    trained = next(csv.DictReader(open(paper_run / "episodes.csv")))["seed"]
    with pytest.raises(SystemExit, match="were training episode seeds"):
        select_checkpoint.main(["--run", str(paper_run), "--harness", str(HARNESS), "--seeds", trained])


def test_spearman() -> None:
    assert select_checkpoint.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert select_checkpoint.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert select_checkpoint.spearman([1, 2, 2, 3], [1, 2, 3, 4]) == pytest.approx(0.9486833)  # average ranks
    assert select_checkpoint.spearman([1, 2], [1, 2]) is None
    assert select_checkpoint.spearman([1, 1, 1], [1, 2, 3]) is None


def test_interval_is_students_over_seeds() -> None:
    i = claims.interval([1.0, 2.0, 3.0])
    assert i is not None
    assert i["mean"] == 2.0 and i["half_width"] == pytest.approx(4.303 * 1.0 / 3 ** 0.5)
    one = claims.interval([5.0])
    assert one is not None and one["half_width"] is None


def test_the_sweep_and_its_summary(paper_run: Path, tmp_path: Path) -> None:
    """Two test seeds at one demand, short: every baseline and both shield settings run, the summary pairs the
    policy's ends with each baseline on the same seeds, and the claims table says what holds."""
    model = paper_run / "best.onnx"
    out = tmp_path / "claims"
    common = ["--model", str(model), "--harness", str(HARNESS), "--seeds", "2001", "2002", "--demands", "1200",
              "--duration", "40", "--omegas", "3", "--sumo", "traci", "--out", str(out)]
    assert claims.main(common) == 0
    summary = json.loads((out / "claims.json").read_text())[0]
    names = {b["baseline"] for b in summary["baselines"]}
    assert {"priority", "allway_stop", "traffic_light_actuated", "fcfs", "shield_full_throttle"} <= names
    assert summary["collisions_shield_on"] == 0
    for b in summary["baselines"]:
        assert b["planned"]["mean"] >= b["trips"]["mean"] > 0
    fcfs = next(b for b in summary["baselines"] if b["baseline"] == "fcfs")
    assert fcfs["travel_time_difference_s"]["n"] == 2
    assert [row["omega"] for row in summary["per_omega"]] == [0.0, 0.5, 1.0]
    assert all(row["against"] == summary["per_omega"][0]["against"] and row["co2_difference_g"]["n"] == 2
               for row in summary["per_omega"])
    text = (out / "claims.md").read_text()
    assert "| 0 collisions with the shield | yes |" in text
    assert "performance end quicker than fcfs" in text
    # --summary-only runs nothing at all.
    report = out / "demand1200" / "seed2001" / "shield-on" / "report.json"
    first_model = json.loads(report.read_text())["config"]["model"]
    mtime = report.stat().st_mtime
    assert claims.main([*common, "--summary-only"]) == 0
    assert report.stat().st_mtime == mtime
    # Rerun with another model: its evaluations are its own, not the first model's reused.
    other = next(actor for actor in sorted((paper_run / "evals").glob("step*/actor.onnx"))
                 if actor.read_bytes() != model.read_bytes())
    assert claims.main([*common[:1], str(other), *common[2:]]) == 0
    assert json.loads(report.read_text())["config"]["model"] != first_model
