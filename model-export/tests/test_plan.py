"""Training plans: the plan file's checks, and real short runs carried by the worker: to the end, resumed when a
plan grows, restarted from zero when a run's directory is lost, one worker at a time, stopped and collected."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from model_export import plan

HARNESS = Path(__file__).resolve().parents[2] / "target" / "debug" / "sim-harness"
needs_harness = pytest.mark.skipif(not HARNESS.is_file(),
                                   reason=f"{HARNESS} not built (cargo test builds it before pytest runs)")

# As tests/test_train.py: reference scenario, 10 s episodes, an evaluation every 150 steps.
OPTIONS = ["--start-steps", "100", "--batch-size", "32", "--eval-every", "150", "--eval-omegas", "3",
           "--eval-episodes", "1", "--eval-jobs", "2", "--episode-duration", "10"]


def write_plan(path: Path, *runs: tuple[str, int, int]) -> Path:
    """A plan of (name, seed, steps) runs on the reference scenario with the short options."""
    options = ", ".join(json.dumps(o) for o in OPTIONS)
    text = f"[defaults]\noptions = [{options}]\n"
    for name, seed, steps in runs:
        text += f'\n[[run]]\nname = "{name}"\nscenario = "reference"\nseed = {seed}\nsteps = {steps}\n'
    path.write_text(text)
    return path


def provenance(directory: Path) -> list[dict[str, str]]:
    with open(directory / "provenance.csv", newline="") as file:
        return list(csv.DictReader(file))


def resume(plan_path: Path, runs: Path) -> int:
    threads = torch.get_num_threads()
    try:
        return plan.main(["resume", "--foreground", "--plan", str(plan_path), "--runs", str(runs),
                          "--harness", str(HARNESS)])
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize(("text", "message"), [
    ("", "no \\[\\[run\\]\\] entries"),
    ("[[run]\n", "not valid TOML"),
    ('[[run]]\nscenario = "city"\nseed = 1\nsteps = 5\n', "scenario must be 'paper' or 'reference'"),
    ('[[run]]\nscenario = "paper"\nseed = -1\nsteps = 5\n', "seed must be a non-negative integer"),
    ('[[run]]\nscenario = "paper"\nseed = 1\nsteps = 0\n', "steps must be a positive integer"),
    ('[[run]]\nscenario = "paper"\nseed = 1\nsteps = 5\nspeed = 2\n', "unknown keys \\['speed'\\]"),
    ('[[run]]\nscenario = "paper"\nseed = 1\nsteps = 5\noptions = ["--seed", "2"]\n', "set by the plan itself"),
    ('[[run]]\nscenario = "paper"\nseed = 1\nsteps = 5\noptions = ["--batch-size", "0"]\n',
     "--batch-size must be positive"),
    ('[[run]]\nscenario = "paper"\nseed = 1\nsteps = 5\noptions = ["--warp", "9"]\n', "unrecognized arguments"),
    ('[[run]]\nscenario = "paper"\nseed = 1\nsteps = 5\nname = "../x"\n', "relative path without '..'"),
    ('[[run]]\nscenario = "paper"\nseed = 1\nsteps = 5\n[[run]]\nscenario = "paper"\nseed = 1\nsteps = 9\n',
     "run names used twice: \\['paper/seed1'\\]"),
])
def test_a_bad_plan_is_refused_with_what_is_wrong(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "plan.toml"
    path.write_text(text)
    with pytest.raises(plan.PlanError, match=message):
        plan.load_plan(path)


def test_the_committed_plan_is_valid() -> None:
    runs = plan.load_plan(plan.DEFAULT_PLAN)
    # At least three seeds of the paper scenario to the paper's 300k steps (comparison runs may be shorter).
    assert len({r.seed for r in runs if r.scenario == "paper" and r.steps >= 300_000}) >= 3


def test_a_missing_plan_or_harness_is_named(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="plan file not found"):
        plan.main(["status", "--plan", str(tmp_path / "none.toml"), "--runs", str(tmp_path)])
    path = write_plan(tmp_path / "plan.toml", ("a", 1, 10))
    with pytest.raises(SystemExit, match="sim-harness binary not found"):
        plan.main(["resume", "--plan", str(path), "--runs", str(tmp_path), "--harness", str(tmp_path / "none")])


@needs_harness
def test_the_worker_carries_a_plan_across_growth_and_a_lost_directory(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    runs = tmp_path / "runs"
    path = write_plan(tmp_path / "plan.toml", ("short/seed3", 3, 150))
    assert resume(path, runs) == 0
    directory = runs / "short" / "seed3"
    status = json.loads((directory / "status.json").read_text())
    assert status["finished"] and status["step"] >= 150
    first_end = status["step"]
    rows = provenance(directory)
    assert len(rows) == 1 and rows[0]["resumed"] == "0" and "starting from zero" in rows[0]["note"]
    assert len(rows[0]["commit"]) == 40 or rows[0]["commit"] == "unknown"

    # A finished plan starts nothing.
    assert resume(path, runs) == 0
    assert len(provenance(directory)) == 1

    # The plan grows: the run resumes from its checkpoint (and, below, ends where the same plan run from zero
    # without a break does).
    write_plan(path, ("short/seed3", 3, 300))
    assert resume(path, runs) == 0
    rows = provenance(directory)
    assert rows[-1]["resumed"] == "1" and rows[-1]["from_step"] == str(first_end)
    resumed_actor = torch.load(directory / "actor.pt", weights_only=True)
    resumed_episodes = (directory / "episodes.csv").read_text()

    # status says where it stands, as text and as JSON.
    capsys.readouterr()
    assert plan.main(["status", "--plan", str(path), "--runs", str(runs), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["worker_pid"] is None
    assert [(r["name"], r["state"]) for r in report["runs"]] == [("short/seed3", "finished")]
    assert report["runs"][0]["steps_per_s"] > 0 and report["runs"][0]["eta_s"] is None

    # The logs go into the repository's folder; checkpoints and replay buffers do not.
    into = tmp_path / "collected"
    assert plan.main(["collect", "--plan", str(path), "--runs", str(runs), "--into", str(into)]) == 0
    assert sorted(p.name for p in (into / "short" / "seed3").iterdir()) == sorted(plan.COLLECTED)

    # The run's directory is lost (a new machine): the worker starts it again from zero and says so.
    import shutil
    shutil.rmtree(directory)
    assert resume(path, runs) == 0
    rows = provenance(directory)
    assert len(rows) == 1 and "directory is gone" in rows[0]["note"]
    assert "directory is gone" in (runs / plan.LOG_NAME).read_text()
    # That restart ran the grown plan's 300 steps without a break: the interrupted and resumed run equals it.
    assert (directory / "episodes.csv").read_text() == resumed_episodes
    for name, tensor in torch.load(directory / "actor.pt", weights_only=True).items():
        assert torch.equal(tensor, resumed_actor[name]), name


def test_the_worker_reads_the_plan_again_before_each_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The scheduler alone (training replaced by a stand-in that marks a run finished): a run added to the plan
    while the first one trains is run next; a plan that stops reading is logged and the last one kept."""
    path = write_plan(tmp_path / "plan.toml", ("a", 1, 10))
    runs = tmp_path / "runs"
    order: list[str] = []

    def finish(run: plan.PlannedRun, runs: Path, harness: Path, stream: object) -> str:
        order.append(run.name)
        assert (runs / plan.CURRENT_NAME).read_text() == run.name
        directory = run.directory(runs)
        (directory / "checkpoint").mkdir(parents=True)
        (directory / "checkpoint" / "state.pt").write_bytes(b"")
        (directory / "status.json").write_text(json.dumps({"step": run.steps}))
        if run.name == "a":
            write_plan(path, ("a", 1, 10), ("b", 2, 10))
        elif run.name == "b":
            path.write_text("[[run]\n")  # broken: the worker keeps the plan it read
        return "finished"

    monkeypatch.setattr(plan, "run_one", finish)
    with open(tmp_path / "log", "w") as stream:
        assert plan.run_plan(path, runs, Path("/bin/true"), stream) == {"a": "finished", "b": "finished"}
    assert order == ["a", "b"]
    assert not (runs / plan.CURRENT_NAME).exists()
    assert "the plan no longer reads" in (tmp_path / "log").read_text()


def test_one_worker_at_a_time(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write_plan(tmp_path / "plan.toml", ("a", 1, 10))
    with plan.worker_lock(tmp_path) as held:
        assert held
        assert plan.worker_pid(tmp_path) is not None
        with plan.worker_lock(tmp_path) as second:
            assert not second
        assert plan.start_worker(path, tmp_path, Path("/bin/true")) == 0
        assert "already running" in capsys.readouterr().out
        assert plan.work(path, tmp_path, Path("/bin/true")) == 0
        assert "already running" in capsys.readouterr().err
    assert plan.worker_pid(tmp_path) is None
    assert not (tmp_path / "a").exists()  # nothing ran


@needs_harness
def test_a_background_worker_is_started_and_stopped(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`resume` returns at once with the worker in its own session; `stop` ends it and its training, and the
    run resumes later from its checkpoint."""
    runs = tmp_path / "runs"
    path = write_plan(tmp_path / "plan.toml", ("long", 5, 1_000_000))
    started = subprocess.run([sys.executable, "-m", "model_export.plan", "resume", "--plan", str(path),
                              "--runs", str(runs), "--harness", str(HARNESS)], capture_output=True, text=True,
                             timeout=60, check=True)
    assert "plan worker started" in started.stdout
    deadline = time.monotonic() + 120
    while not (runs / "long" / "status.json").is_file():  # the step-0 evaluation's checkpoint
        assert time.monotonic() < deadline, (runs / plan.LOG_NAME).read_text()
        time.sleep(0.5)
    pid = plan.worker_pid(runs)
    assert pid is not None and pid > 0
    capsys.readouterr()
    assert plan.main(["status", "--plan", str(path), "--runs", str(runs), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["runs"][0]["state"] == "training"
    assert plan.main(["stop", "--runs", str(runs)]) == 0
    assert plan.worker_pid(runs) is None
    assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text().lower()
    assert plan.has_checkpoint(runs / "long")
