"""Training plans: a committed list of runs that a background worker carries across sessions.

    python -m model_export.plan resume  [--plan training/plan.toml] [--runs DIR] [--harness PATH] [--foreground]
    python -m model_export.plan status  [--plan ...] [--runs DIR] [--json]
    python -m model_export.plan stop    [--runs DIR]
    python -m model_export.plan collect [--plan ...] [--runs DIR] [--into training]

A plan (TOML) names runs: scenario, seed, steps and the options of `model_export.train`; each run lives in
`<runs>/<name>` (`<runs>`: `--runs`, else `$RSU_RUNS`, else `~/rsu-runs`; `<name>` defaults to
`<scenario>/seed<S>`), outside the work tree, so it survives the checkout it was started from.

- `resume` starts one worker in the background (a new session, detached from the shell) and returns; the worker
  runs the plan's unfinished runs one after another (on two cores one run owns the machine), reading the plan
  again before each run (an edited plan takes effect at the next run), each continued
  from its last checkpoint with `--resume`, or from zero where its directory has no checkpoint (gone with a
  machine, or killed before the first) — which it says, in its log and in the run's `provenance.csv`. A second
  `resume` while a worker lives says so and starts nothing (a lock file, `<runs>/plan.lock`, held by the worker).
  A run whose training exits with an error is retried from its checkpoint up to `ATTEMPTS` times, then the
  worker moves on to the next run and `status` shows it failed.
- `status` tells where each run stands (steps, last evaluation, best checkpoint, whether a worker runs it).
- `stop` ends the worker and its training process (the runs resume from their checkpoints).
- `collect` copies each run's logs (`training.csv`, `episodes.csv`, `provenance.csv`, `status.json`) into the
  repository (`training/<name>/`), to be committed; never checkpoints or replay buffers.

Each (re)start of a run appends a row to its `provenance.csv`: the step it starts from, the code commit of the
work tree and whether that tree had uncommitted changes, so that every stretch of a run names the code that
trained it. The worker's own log is `<runs>/plan.log`; each run's training output is appended to
`<runs>/<name>/train.log`.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import fcntl
import io
import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from model_export import export, train

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_PLAN = REPO_ROOT / "training" / "plan.toml"
DEFAULT_COLLECT = REPO_ROOT / "training"
ATTEMPTS = 3
"""Training processes started for one run in one worker before it gives up on the run."""
LOCK_NAME = "plan.lock"
LOG_NAME = "plan.log"
CURRENT_NAME = "plan.current"
"""The name of the run the worker is training (written by the worker, read by `status`)."""
PROVENANCE_COLUMNS = ("started", "from_step", "commit", "dirty", "resumed", "note")
COLLECTED = ("training.csv", "episodes.csv", "provenance.csv", "status.json")
# Options the plan sets itself; a run's `options` must not repeat them.
OWNED_OPTIONS = ("--scenario", "--seed", "--steps", "--out", "--resume", "--harness")


class PlanError(RuntimeError):
    """The plan cannot be read or carried out; the message says why."""


@dataclass(frozen=True)
class PlannedRun:
    name: str
    scenario: str
    seed: int
    steps: int
    options: tuple[str, ...]

    def directory(self, runs: Path) -> Path:
        return runs / self.name

    def train_args(self, runs: Path, harness: Path, resume: bool) -> list[str]:
        args = ["--scenario", self.scenario, "--seed", str(self.seed), "--steps", str(self.steps),
                "--out", str(self.directory(runs)), "--harness", str(harness), *self.options]
        return [*args, "--resume"] if resume else args


def load_plan(path: Path) -> list[PlannedRun]:
    """The runs of a plan file, checked: known scenarios, positive steps, unique names, options that
    `model_export.train` accepts."""
    try:
        document = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise PlanError(f"plan file not found: {path}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise PlanError(f"{path}: not valid TOML: {error}") from None
    defaults = document.get("defaults", {})
    entries = document.get("run", [])
    if not isinstance(entries, list) or not entries:
        raise PlanError(f"{path}: no [[run]] entries")
    runs: list[PlannedRun] = []
    for index, entry in enumerate(entries):
        where = f"{path}: run {index + 1}"
        unknown = set(entry) - {"name", "scenario", "seed", "steps", "options"}
        if unknown:
            raise PlanError(f"{where}: unknown keys {sorted(unknown)}")
        scenario, seed, steps = entry.get("scenario"), entry.get("seed"), entry.get("steps", defaults.get("steps"))
        if scenario not in ("paper", "reference"):
            raise PlanError(f"{where}: scenario must be 'paper' or 'reference', got {scenario!r}")
        if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
            raise PlanError(f"{where}: seed must be a non-negative integer, got {seed!r}")
        if not isinstance(steps, int) or isinstance(steps, bool) or steps <= 0:
            raise PlanError(f"{where}: steps must be a positive integer, got {steps!r}")
        options = entry.get("options", defaults.get("options", []))
        if not isinstance(options, list) or not all(isinstance(o, str) for o in options):
            raise PlanError(f"{where}: options must be a list of strings")
        owned = [o for o in options if o.split("=")[0] in OWNED_OPTIONS]
        if owned:
            raise PlanError(f"{where}: options {owned} are set by the plan itself")
        name = entry.get("name", f"{scenario}/seed{seed}")
        if not isinstance(name, str) or not name or name.startswith("/") or ".." in Path(name).parts:
            raise PlanError(f"{where}: name must be a relative path without '..', got {name!r}")
        run = PlannedRun(name, scenario, seed, steps, tuple(options))
        try:  # the training CLI's own checks, so a bad option fails now, not hours later in the background
            with contextlib.redirect_stderr(io.StringIO()) as errors:
                train.parse_args(run.train_args(Path("/nonexistent"), Path("/nonexistent"), False))
        except SystemExit:
            message = errors.getvalue().strip().splitlines()
            raise PlanError(f"{where} ({name}): {message[-1] if message else 'options refused'}") from None
        runs.append(run)
    names = [r.name for r in runs]
    duplicated = sorted({n for n in names if names.count(n) > 1})
    if duplicated:
        raise PlanError(f"{path}: run names used twice: {duplicated}")
    return runs


# ----- a run's state on disk -------------------------------------------------------------------------------


def read_status(directory: Path) -> dict[str, Any] | None:
    """The run's `status.json` (written with each checkpoint), or None where there is none or it is unreadable."""
    try:
        return json.loads((directory / "status.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
        return None


def has_checkpoint(directory: Path) -> bool:
    return (directory / "checkpoint" / "state.pt").is_file()


def is_finished(run: PlannedRun, runs: Path) -> bool:
    status = read_status(run.directory(runs))
    return status is not None and has_checkpoint(run.directory(runs)) and int(status["step"]) >= run.steps


def code_version() -> tuple[str, bool]:
    """The work tree's commit and whether it has uncommitted changes ('unknown' outside a git checkout)."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(REPO_ROOT), *args], capture_output=True, text=True,
                              check=True).stdout.strip()
    try:
        return git("rev-parse", "HEAD"), bool(git("status", "--porcelain", "--untracked-files=no"))
    except (OSError, subprocess.CalledProcessError):
        return "unknown", False


def append_provenance(directory: Path, row: dict[str, Any]) -> None:
    """One row per (re)start of the run; rewritten whole and atomically like every log of a run."""
    path = directory / "provenance.csv"
    rows = []
    if path.is_file():
        with open(path, newline="") as file:
            rows = list(csv.DictReader(file))
    train.atomic_write_csv(path, PROVENANCE_COLUMNS, [*rows, row])


# ----- the worker ------------------------------------------------------------------------------------------


@contextlib.contextmanager
def worker_lock(runs: Path) -> Iterator[bool]:
    """Hold `<runs>/plan.lock` (with this process's id in it) for the block; yields False if another process
    holds it. The lock dies with its holder, so a killed worker never blocks the next."""
    runs.mkdir(parents=True, exist_ok=True)
    with open(runs / LOCK_NAME, "a+") as file:
        try:
            fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        file.seek(0)
        file.truncate()
        file.write(f"{os.getpid()}\n")
        file.flush()
        try:
            yield True
        finally:
            file.seek(0)
            file.truncate()
            fcntl.flock(file, fcntl.LOCK_UN)


def worker_pid(runs: Path) -> int | None:
    """The id of the live worker holding the lock, or None."""
    path = runs / LOCK_NAME
    if not path.is_file():
        return None
    with open(path) as file:
        try:
            fcntl.flock(file, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            text = path.read_text().strip()
            return int(text) if text.isdigit() else -1
        fcntl.flock(file, fcntl.LOCK_UN)
    return None


def log(stream: TextIO, message: str) -> None:
    stream.write(f"[plan {time.strftime('%Y-%m-%d %H:%M:%S')}] {message}\n")
    stream.flush()


def run_plan(plan_path: Path, runs: Path, harness: Path, stream: TextIO) -> dict[str, str]:
    """Carry out the plan's unfinished runs in order, one at a time, reading the plan file again before each
    run (so a plan edited while its worker runs takes effect at the next run; a plan that no longer reads is
    logged and the last good one kept); returns each run's outcome ('finished', 'failed'). The caller holds
    the lock."""
    outcomes: dict[str, str] = {}
    plan = load_plan(plan_path)
    while True:
        try:
            plan = load_plan(plan_path)
        except PlanError as error:
            log(stream, f"the plan no longer reads ({error}); going on with the last one read")
        for run in plan:
            if run.name not in outcomes and is_finished(run, runs):
                outcomes[run.name] = "finished"
        pending = [run for run in plan if run.name not in outcomes]
        if not pending:
            break
        export.atomic_write_bytes(runs / CURRENT_NAME, pending[0].name.encode())
        try:
            outcomes[pending[0].name] = run_one(pending[0], runs, harness, stream)
        finally:
            (runs / CURRENT_NAME).unlink(missing_ok=True)
    log(stream, "plan done: " + ", ".join(f"{name} {outcome}" for name, outcome in outcomes.items()))
    return outcomes


def run_one(run: PlannedRun, runs: Path, harness: Path, stream: TextIO) -> str:
    """Train one run to its end, from its checkpoint or from zero, retrying up to `ATTEMPTS` times."""
    directory = run.directory(runs)
    for attempt in range(1, ATTEMPTS + 1):
        resume = has_checkpoint(directory)
        status = read_status(directory) if resume else None
        if resume:
            note = f"resumed from its checkpoint at step {status['step'] if status else '?'}"
        elif directory.exists():
            note = "no checkpoint in its directory: starting from zero"
        else:
            note = "its directory is gone (or was never made): starting from zero"
        log(stream, f"{run.name}: {note} (attempt {attempt}/{ATTEMPTS}); log {directory / 'train.log'}")
        directory.mkdir(parents=True, exist_ok=True)
        commit, dirty = code_version()
        append_provenance(directory, {
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "from_step": status["step"] if status else 0,
            "commit": commit, "dirty": int(dirty), "resumed": int(resume), "note": note})
        command = [sys.executable, "-m", "model_export.train", *run.train_args(runs, harness, resume)]
        with open(directory / "train.log", "ab") as train_log:
            train_log.write(f"== {' '.join(command)}\n".encode())
            train_log.flush()
            completed = subprocess.run(command, stdin=subprocess.DEVNULL, stdout=train_log,
                                       stderr=subprocess.STDOUT, check=False, cwd=REPO_ROOT)
        if completed.returncode == 0 and is_finished(run, runs):
            log(stream, f"{run.name}: finished")
            return "finished"
        log(stream, f"{run.name}: training exited with {completed.returncode} (see {directory / 'train.log'})")
    log(stream, f"{run.name}: failed {ATTEMPTS} times; moving on")
    return "failed"


def work(plan_path: Path, runs: Path, harness: Path) -> int:
    """The worker: take the lock, run the plan, log to `<runs>/plan.log` (and stdout when it is a terminal)."""
    load_plan(plan_path)  # a plan that does not read fails here, before the lock
    with worker_lock(runs) as held:
        if not held:
            print(f"a plan worker is already running (pid {worker_pid(runs)}); nothing started", file=sys.stderr)
            return 0
        with open(runs / LOG_NAME, "a") as stream:
            log(stream, f"worker {os.getpid()}: plan {plan_path}, runs in {runs}, harness {harness}")
            outcomes = run_plan(plan_path, runs, harness, stream)
    return 0 if all(outcome == "finished" for outcome in outcomes.values()) else 1


def resolve_harness(harness: Path | None) -> Path:
    """`train`'s rule, with its default release build under this repository and the result made absolute: the
    worker outlives the shell and its working directory."""
    if harness is None and "SIM_HARNESS" not in os.environ:
        harness = REPO_ROOT / "target" / "release" / "sim-harness"
    try:
        return train.resolve_harness(harness.expanduser() if harness else None).resolve()
    except train.TrainError as error:
        raise PlanError(f"{error}; the plan's runs use libsumo: --features libsumo") from None


def start_worker(plan_path: Path, runs: Path, harness: Path) -> int:
    """Start `work` detached (its own session: it outlives the shell that started it) unless one runs."""
    pid = worker_pid(runs)
    if pid is not None:
        print(f"a plan worker is already running (pid {pid}); see {runs / LOG_NAME}")
        return 0
    runs.mkdir(parents=True, exist_ok=True)
    with open(runs / LOG_NAME, "a") as stream:
        process = subprocess.Popen(
            [sys.executable, "-m", "model_export.plan", "work", "--plan", str(plan_path), "--runs", str(runs),
             "--harness", str(harness)],
            stdin=subprocess.DEVNULL, stdout=stream, stderr=subprocess.STDOUT, start_new_session=True,
            cwd=REPO_ROOT)
    print(f"plan worker started (pid {process.pid}): plan {plan_path}, runs in {runs}; log {runs / LOG_NAME}")
    return 0


def stop_worker(runs: Path, timeout_s: float = 60.0) -> int:
    """End the worker's process group (the worker and its training process) and wait for it to go."""
    pid = worker_pid(runs)
    if pid is None or pid < 0:
        print("no plan worker is running")
        return 0
    with contextlib.suppress(ProcessLookupError):
        os.killpg(os.getpgid(pid), signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while worker_pid(runs) is not None:
        if time.monotonic() > deadline:
            raise PlanError(f"plan worker {pid} did not stop within {timeout_s:.0f} s")
        time.sleep(0.2)
    print(f"plan worker {pid} stopped; its runs resume from their checkpoints")
    return 0


# ----- status and collect ------------------------------------------------------------------------------------


def current_run(runs: Path) -> str | None:
    """The run a live worker is training, if any."""
    if worker_pid(runs) is None:
        return None
    try:
        return (runs / CURRENT_NAME).read_text().strip() or None
    except FileNotFoundError:
        return None


def run_report(run: PlannedRun, runs: Path, running: bool, current: str | None = None) -> dict[str, Any]:
    directory = run.directory(runs)
    status = read_status(directory)
    step = int(status["step"]) if status else 0
    if status is not None and step >= run.steps and has_checkpoint(directory):
        state = "finished"
    elif running and current is None:
        state = "running or queued"  # a worker that does not say which run it trains
    elif running and run.name == current:
        state = "training"
    elif running:
        state = "queued"
    elif status is not None:
        state = "checkpointed" if has_checkpoint(directory) else "checkpoint missing"
    else:
        state = "not started"
    report: dict[str, Any] = {"name": run.name, "scenario": run.scenario, "seed": run.seed, "steps": run.steps,
                              "step": step, "state": state, "directory": str(directory)}
    if status:
        report.update(wall_s=status.get("wall_s"), best=status.get("best"), last_eval=status.get("last_eval"))
    rate = recent_rate(directory)
    report["steps_per_s"] = rate
    report["eta_s"] = (run.steps - step) / rate if rate and state != "finished" else None
    return report


def recent_rate(directory: Path) -> float | None:
    """Steps per wall-clock second between the run's last two evaluations (`training.csv`), or None."""
    try:
        with open(directory / "training.csv", newline="") as file:
            rows = list(csv.DictReader(file))
    except FileNotFoundError:
        return None
    if len(rows) < 2:
        return None
    steps = int(rows[-1]["step"]) - int(rows[-2]["step"])
    seconds = float(rows[-1]["wall_s"]) - float(rows[-2]["wall_s"])
    return steps / seconds if steps > 0 and seconds > 0 else None


def print_status(plan: list[PlannedRun], runs: Path, as_json: bool) -> int:
    pid = worker_pid(runs)
    current = current_run(runs)
    reports = [run_report(run, runs, pid is not None, current) for run in plan]
    if as_json:
        print(json.dumps({"runs_dir": str(runs), "worker_pid": pid, "runs": reports}, indent=2))
        return 0
    print(f"runs in {runs}; worker: {f'pid {pid}' if pid is not None else 'not running'}")
    for r in reports:
        line = f"  {r['name']:<24} {r['step']:>7}/{r['steps']:<7} {r['state']}"
        last = r.get("last_eval")
        if last:
            line += (f"; last eval step {last['step']}: hv {float(last['hypervolume']):.3f}, "
                     f"collisions {last['collisions']}")
        if r.get("wall_s"):
            line += f"; {float(r['wall_s']) / 3600:.2f} h so far"
        if r["eta_s"] is not None:
            line += f"; ~{r['eta_s'] / 3600:.1f} h to go at {r['steps_per_s']:.0f} steps/s"
        print(line)
    return 0


def collect(plan: list[PlannedRun], runs: Path, into: Path) -> int:
    """Copy each run's logs into `into/<name>/` (atomically, file by file); returns how many runs had any."""
    copied = 0
    for run in plan:
        source = run.directory(runs)
        present = [name for name in COLLECTED if (source / name).is_file()]
        if not present:
            continue
        for name in present:
            export.atomic_write_bytes(into / run.name / name, (source / name).read_bytes())
        copied += 1
        print(f"{run.name}: {', '.join(present)} -> {into / run.name}")
    return copied


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m model_export.plan", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)

    def common(sub: argparse.ArgumentParser, with_plan: bool = True) -> None:
        if with_plan:
            sub.add_argument("--plan", type=Path, default=DEFAULT_PLAN, help=f"plan file (default {DEFAULT_PLAN})")
        sub.add_argument("--runs", type=Path, default=None,
                         help=f"folder of the run directories (default ${train.RUNS_ENV}, else ~/rsu-runs)")

    resume = commands.add_parser("resume", help="continue every unfinished run of the plan in the background")
    common(resume)
    resume.add_argument("--harness", type=Path, default=None,
                        help="sim-harness binary (default $SIM_HARNESS, else target/release/sim-harness)")
    resume.add_argument("--foreground", action="store_true", help="run the worker here, not in the background")
    work_parser = commands.add_parser("work", help="the worker `resume` starts (runs the plan in the foreground)")
    common(work_parser)
    work_parser.add_argument("--harness", type=Path, required=True)
    status = commands.add_parser("status", help="where each run of the plan stands")
    common(status)
    status.add_argument("--json", action="store_true", help="machine-readable output")
    common(commands.add_parser("stop", help="stop the worker and its training (runs resume later)"), False)
    collect_parser = commands.add_parser("collect", help="copy the runs' logs into the repository")
    common(collect_parser)
    collect_parser.add_argument("--into", type=Path, default=DEFAULT_COLLECT,
                                help=f"where the logs go (default {DEFAULT_COLLECT})")
    args = parser.parse_args(argv)
    args.runs = (args.runs if args.runs is not None else train.runs_root()).expanduser().resolve()
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        if args.command == "stop":
            return stop_worker(args.runs)
        plan_path = args.plan.resolve()
        plan = load_plan(plan_path)
        if args.command == "status":
            try:
                return print_status(plan, args.runs, args.json)
            except BrokenPipeError:  # `plan status | head`: the reader has what it wanted
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
                return 0
        if args.command == "collect":
            if collect(plan, args.runs, args.into) == 0:
                print(f"no run of the plan has logs in {args.runs} yet")
            return 0
        harness = resolve_harness(args.harness)
        if args.command == "work" or args.foreground:
            return work(plan_path, args.runs, harness)
        return start_worker(plan_path, args.runs, harness)
    except PlanError as error:
        raise SystemExit(f"model_export.plan: error: {error}") from None


if __name__ == "__main__":
    sys.exit(main())
