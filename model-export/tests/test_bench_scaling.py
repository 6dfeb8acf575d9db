"""The scaling figure is built from measurement files only, and refuses incomplete ones by name."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from model_export import bench_scaling


def write_criterion(root: Path, group: str, times_ns: dict[int, float]) -> None:
    for n, t in times_ns.items():
        path = root / group / "native" / str(n) / "new" / "estimates.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps({"mean": {"point_estimate": t}}))


def write_run(root: Path, demand: int, steps: int, wall_s: float, decisions: list[float]) -> None:
    d = root / f"d{demand}"
    d.mkdir(parents=True)
    (d / "run.json").write_text(json.dumps({"steps": steps, "wall_s": wall_s}))
    rows = ["time_s,vehicles,decision_us"] + [f"{0.1 * i:.1f},{i % 5},{t}" for i, t in enumerate(decisions)]
    (d / "steps.csv").write_text("\n".join(rows) + "\n")


def test_figure_and_table_come_from_the_measurements(tmp_path: Path) -> None:
    write_criterion(tmp_path / "criterion", "per_step_recorded", {1: 1500.0, 4: 6000.0, 32: 87000.0})
    write_criterion(tmp_path / "criterion", "per_step_complete", {1: 1500.0, 4: 10000.0, 32: 124000.0})
    write_run(tmp_path / "runs", 600, 3000, 0.5, [10.0] * 99 + [50.0])
    write_run(tmp_path / "runs", 2400, 3000, 1.5, [20.0] * 100)
    write_run(tmp_path / "runs" / "libsumo", 600, 3000, 0.25, [10.0] * 100)
    assert bench_scaling.main(["--criterion", str(tmp_path / "criterion"), "--runs", str(tmp_path / "runs"),
                               "--out", str(tmp_path / "out")]) == 0
    table = (tmp_path / "out" / "scaling.md").read_text()
    assert "| recorded paper-scenario graphs, µs | 1.5 | 6.0 | 87.0 |" in table
    assert "| 600 veh/h | traci | 3000 | 0.5 s | 6000 | 2.0 | 10.4 µs | 10.0 µs |" in table
    assert "| 2400 veh/h | traci | 3000 | 1.5 s | 2000 |" in table
    assert "| 600 veh/h | libsumo | 3000 | 0.2 s | 12000 |" in table
    figure = (tmp_path / "out" / "scaling.svg").read_text()
    # Two inference curves, and one closed-loop curve per SUMO coupling.
    assert figure.startswith("<svg") and figure.count("<polyline") == 4


def test_a_run_without_decision_times_is_refused(tmp_path: Path) -> None:
    write_criterion(tmp_path / "criterion", "per_step_recorded", {1: 1.0})
    write_criterion(tmp_path / "criterion", "per_step_complete", {1: 1.0})
    d = tmp_path / "runs" / "d1200"
    d.mkdir(parents=True)
    (d / "run.json").write_text(json.dumps({"steps": 1, "wall_s": 1.0}))
    (d / "steps.csv").write_text("time_s,vehicles\n0.1,1\n")
    with pytest.raises(SystemExit, match="no decision_us column"):
        bench_scaling.main(["--criterion", str(tmp_path / "criterion"), "--runs", str(tmp_path / "runs"),
                            "--out", str(tmp_path / "out")])


def test_missing_criterion_results_are_named(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="per_step_recorded/native missing"):
        bench_scaling.main(["--criterion", str(tmp_path), "--runs", str(tmp_path), "--out", str(tmp_path)])
