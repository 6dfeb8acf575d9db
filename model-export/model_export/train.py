"""Train the ω-conditioned actor with TD3 in real SUMO, through `sim-harness serve --stdio`.

    python -m model_export.train --scenario paper|reference --steps 300000 --seed S [--out DIR] [--resume]
        [--checkpoint-every-s 600] [--harness PATH] [--start-steps 25000] [--batch-size 256 | --batch-vehicles V]
        [--update-every 1] [--eval-every 5000]
        [--eval-omegas 11] [--eval-episodes 10] [--eval-duration 120] [--eval-jobs 2]
        [--episode-duration S] [--shield off|on] [--threads 1] [--learners 1] [--eval-sumo traci|libsumo]
        [--env-sumo traci|libsumo] [--tensorboard on|off]

The loop, top to bottom:

- one ω ~ U[0, 1] per episode from the seeded generator; the episode's scenario seed is a function of
  (seed, episode index) and is logged (`episodes.csv`), so every SUMO run can be repeated;
- the first `--start-steps` steps act uniformly at random, later ones with π(s) + N(0, 0.5²), clipped;
- every transition with at least one vehicle goes to the replay buffer with its ω; after the start steps, one
  TD3 update per environment step, or per `--update-every` steps (with `--learners 2` shared by two processes,
  `learners.py`), on a minibatch of `--batch-size` graphs, or of the fewest graphs holding `--batch-vehicles`,
  drawn from the buffer as it stood when the step began: the step's own transition can be drawn from the next
  update on, and the other learners work on their shares while this process acts and steps the environment;
- evaluation at step 0 and at the end of the first episode after each multiple of `--eval-every`: the actor is
  exported to ONNX (the export's own trace and checks) and evaluated by `sim-harness eval` over an ω sweep with
  the shield as in training (`--shield`, off by default: the policy's own collisions count), i.e. by the RSU's
  own runtime, exactly as a shipped model would be;
- the best evaluation by the reference's rule (fewest collisions, then more Pareto points, then higher
  hypervolume) is kept as `best.onnx` and `best_actor.pt`;
- every evaluation ends with a checkpoint (networks, optimizers, generators, counters, replay buffer, logs), and
  so does any episode end after which the next checkpoint would come more than `--checkpoint-every-s` of wall
  time after the last one; `--resume` continues from the latest and gives the same run as one never
  interrupted (a run killed between checkpoints, or while writing one, resumes from the one before and redoes
  the episodes since, identically). Checkpoints are taken at episode ends because a SUMO episode cannot be
  saved mid-way; for the same reason a run stops at the end of the episode in which it reaches `--steps` (and
  checkpoints there).

The run directory `--out` defaults to `<runs>/<scenario>/seed<S>`, where `<runs>` is `$RSU_RUNS`, else
`~/rsu-runs`: outside the work tree, so that a run outlives the checkout it was started from
(`model_export.plan` continues a committed plan of such runs). It is printed at start.

Outputs in `--out`: `training.csv` (one row per evaluation), `episodes.csv`, `best.onnx`, `best_actor.pt`,
`actor.pt` (latest actor state_dict; both `.pt` files load with `model_export.export --checkpoint`),
`checkpoint/`, `status.json` (the run's position, written with each checkpoint: what `model_export.plan`
reads), `evals/step<N>/` (the ONNX file and `sim-harness eval`'s report). Every file is written atomically,
but `tb/`: TensorBoard event files (`model_export.board`: losses, Q estimates, per-objective episode returns,
collisions, steps/s, the evaluations; `tensorboard --logdir ~/rsu-runs`), appended to as the run goes.

Cost: `training.csv` splits each interval's wall time into acting, `env.step` and learning (`act_s`, `env_s`,
`learn_s`); `learn_wait_s` is the part of `learn_s` that learner 0 waited for the others at the gradient barriers
(what an uneven split costs). `--env-sumo libsumo` trains the same run bit-identically and a little faster. The
measured figures per scenario are in docs/benchmarks.md and docs/training.md (`python -m
model_export.bench_networks` times the parts).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import csv
import io
import json
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from model_export import contract, export
from model_export.board import Board, BoardError
from model_export.env import IntersectionEnv, scalarise, to_graph
from model_export.learners import ParallelLearners, Prefetched
from model_export.networks import Actor
from model_export.replay import ReplayBuffer, Transitions
from model_export.scenes import Scene, random_scene
from model_export.serve_client import SUMO_COUPLINGS
from model_export.td3 import TD3, TD3Config, UpdateInfo
from model_export.td3_fast import FastTD3

EVAL_SEED = 7919
"""Seed of every in-training evaluation: the same traffic each time, so evaluations compare policies only.
Not `sim-harness eval`'s default (1), so that the final evaluation of a chosen model is on unseen traffic."""
EVAL_ATTEMPTS = 3
"""Runs of `sim-harness eval` per evaluation before training stops on a failure."""
EVAL_PARITY_TOLERANCE = 1e-4
"""torch vs onnxruntime, m/s², for the ONNX files of in-training evaluations: the floor of `parity_tolerance`.
Looser than the shipped export's 1e-5: as training grows the activations, float32 summation order alone exceeds
1e-5 on random scenes, and an evaluation is judged by the RSU runtime's own outputs anyway."""
EVAL_PARITY_ROUNDING_FACTOR = 8.0
"""How many times torch's own float32 rounding error (against float64) onnxruntime may differ from torch by:
both round in their own summation order, each about as far from the exact result. A fixed tolerance does not
follow the weights' growth (a reference-scenario run reaches 1.4e-4 on outputs of ~3.5 m/s² by 200k steps); an
export bug (a wrong weight, a missing bias) is orders of magnitude above either."""
CHECKPOINT_VERSION = 2
"""2: the optimizers' state is one flat buffer per network (td3_fast.FlatAdam); 1 was torch.optim.Adam's."""
TRAINING_COLUMNS = ("step", "wall_s", "episodes", "hypervolume", "front_size", "collisions", "crash_steps",
                    "critic_loss", "actor_loss", "updates", "eval_wall_s", "best", "act_s", "env_s", "learn_s",
                    "learn_wait_s")
EPISODE_COLUMNS = ("episode", "start_step", "steps", "seed", "sumo_seed", "omega", "return", "r_eff", "r_env",
                   "r_saf", "collisions", "arrivals", "terminated")
PROGRESS_EVERY_S = 30.0
CHECKPOINT_EVERY_S = 600.0
"""Default upper bound on the wall time between two checkpoints (`--checkpoint-every-s`)."""
EPISODE_DURATION_S = {"paper": 300.0, "reference": 0.0}
"""Default simulated seconds per training episode (`--episode-duration`; 0 is the scenario's own duration). The
paper scenario's own is an hour of traffic, made for evaluation: as a training episode it would draw ω once per
36 000 steps and, since in-training evaluations come at episode ends, evaluate as rarely, once the policy stops
colliding. 300 s holds ~100 vehicles and lets queues form (docs/training.md); the reference scenario's own 100 s
are the reference's episodes."""
RUNS_ENV = "RSU_RUNS"
"""Environment variable naming the folder that holds run directories by default (else `~/rsu-runs`)."""
# Settings a resumed run must share with the run it continues (`--steps` may grow).
RESUME_KEYS = ("scenario", "seed", "start_steps", "batch_size", "batch_vehicles", "update_every", "eval_every",
               "eval_omegas", "eval_episodes", "eval_duration", "episode_duration", "shield")
RESUME_DEFAULTS: dict[str, Any] = {"batch_vehicles": None, "update_every": 1}
"""Values of resume settings that checkpoints older than the setting itself were trained with."""


class TrainError(RuntimeError):
    """Training cannot go on (a failed evaluation, an unusable checkpoint); the message says why."""


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m model_export.train", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", choices=("paper", "reference"), required=True)
    parser.add_argument("--steps", type=int, default=300_000, help="environment steps (at least; see above)")
    parser.add_argument("--seed", type=int, required=True)
    parser.add_argument("--out", type=Path, default=None,
                        help=f"run directory (default ${RUNS_ENV}/<scenario>/seed<S>, ${RUNS_ENV} defaulting to "
                             f"~/rsu-runs)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint")
    parser.add_argument("--checkpoint-every-s", type=float, default=CHECKPOINT_EVERY_S,
                        help="checkpoint at an episode end when the next one would otherwise come more than this "
                             "many wall-clock seconds after the last (evaluations checkpoint too); 0: every "
                             "episode end")
    parser.add_argument("--harness", type=Path, default=None,
                        help="sim-harness binary (default $SIM_HARNESS, else target/release/sim-harness)")
    parser.add_argument("--start-steps", type=int, default=TD3Config.start_steps)
    parser.add_argument("--batch-size", type=int, default=TD3Config.batch_size, help="graphs per minibatch")
    parser.add_argument("--batch-vehicles", type=int, default=None,
                        help="size each minibatch by vehicles instead of graphs: the fewest drawn graphs holding at "
                             "least this many vehicles (replaces --batch-size; a busy junction's graphs hold more "
                             "vehicles, and an update's cost follows them)")
    parser.add_argument("--update-every", type=int, default=1,
                        help="one TD3 update every this many environment steps after the start steps (1: every "
                             "step, as TD3; most of an update's cost is fixed, so 2 halves the learning time)")
    parser.add_argument("--eval-every", type=int, default=5000)
    parser.add_argument("--eval-omegas", type=int, default=11)
    parser.add_argument("--eval-episodes", type=int, default=10, help="episodes per ω (reference scenario)")
    parser.add_argument("--eval-duration", type=float, default=120.0, help="simulated s per ω (paper scenario)")
    parser.add_argument("--eval-jobs", type=int, default=2)
    parser.add_argument("--eval-sumo", choices=SUMO_COUPLINGS, default="traci",
                        help="how the evaluation's harness runs SUMO (libsumo: in-process, one job at a time, "
                             "~10 ms instead of ~200 ms per episode start; needs a harness built with "
                             "--features libsumo; same results)")
    parser.add_argument("--env-sumo", choices=SUMO_COUPLINGS, default="traci",
                        help="how the training environment's harness (`sim-harness serve`) runs SUMO (libsumo: "
                             "in-process, a faster step and episode start; needs a harness built with "
                             "--features libsumo; same traffic)")
    parser.add_argument("--episode-duration", type=float, default=None,
                        help="simulated s per training episode (default: paper 300, reference 0; 0: the scenario's "
                             "own duration, paper 3600, reference 100)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads (1 when runs share the machine; 2 for a lone run on 2 cores: a TD3 "
                             "update measured 41 -> 34 ms)")
    parser.add_argument("--learners", type=int, default=1,
                        help="processes sharing each TD3 update (data-parallel, model_export.learners): 2 for a "
                             "lone run on 2 cores; the same minibatches and noise, equal up to float rounding")
    parser.add_argument("--lead-share", type=float, default=None,
                        help="with --learners: the fraction of each minibatch the first learner (this process, "
                             "which also acts, steps the environment and hands out the shares) takes; default "
                             "an equal split, which measured fastest on 2 cores (the other learner stores "
                             "every transition into its replay mirror)")
    parser.add_argument("--shield", choices=("on", "off"), default="off",
                        help="safety shield while training and in its evaluations (off: the policy learns from its own "
                             "collisions; on: it learns what the RSU ships, the shield filtering its proposals)")
    parser.add_argument("--tensorboard", choices=("on", "off"), default="on",
                        help="write TensorBoard event files to OUT/tb (model_export.board; they change nothing else "
                             "of the run)")
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = default_run_dir(args.scenario, args.seed)
    if not args.checkpoint_every_s >= 0:
        parser.error(f"--checkpoint-every-s must be a number of seconds >= 0, got {args.checkpoint_every_s}")
    for name in ("steps", "batch_size", "update_every", "eval_every", "eval_omegas", "eval_episodes", "eval_jobs",
                 "threads", "learners"):
        if getattr(args, name) <= 0:
            parser.error(f"--{name.replace('_', '-')} must be positive")
    if args.episode_duration is None:
        args.episode_duration = EPISODE_DURATION_S[args.scenario]
    if not (math.isfinite(args.episode_duration) and args.episode_duration >= 0):
        parser.error(f"--episode-duration must be a number of seconds >= 0, got {args.episode_duration}")
    if args.start_steps < 0:
        parser.error("--start-steps must not be negative")
    if args.lead_share is not None and not (args.learners > 1 and 0.0 < args.lead_share < 1.0):
        parser.error(f"--lead-share needs --learners 2 or more and a fraction strictly between 0 and 1, got "
                     f"{args.lead_share} with --learners {args.learners}")
    if args.batch_size < args.learners:
        parser.error(f"--batch-size {args.batch_size} is smaller than --learners {args.learners}")
    if args.batch_vehicles is not None and args.batch_vehicles < max(args.learners, 1):
        parser.error(f"--batch-vehicles must be at least 1 and at least --learners ({args.learners}), got "
                     f"{args.batch_vehicles}")
    return args


def runs_root() -> Path:
    """Where run directories live unless told otherwise: `$RSU_RUNS`, else `~/rsu-runs`."""
    configured = os.environ.get(RUNS_ENV)
    return Path(configured).expanduser() if configured else Path.home() / "rsu-runs"


def default_run_dir(scenario: str, seed: int) -> Path:
    return runs_root() / scenario / f"seed{seed}"


def resolve_harness(harness: Path | None) -> Path:
    """The same rule as the environment's: argument, else $SIM_HARNESS, else the release build."""
    if harness is None:
        harness = Path(os.environ.get("SIM_HARNESS", "target/release/sim-harness"))
    if not harness.is_file():
        raise TrainError(f"sim-harness binary not found at {harness} (build it with cargo build --release "
                         f"-p sim-harness, or pass --harness)")
    return harness


def episode_seed(seed: int, episode: int) -> int:
    """The scenario seed of training episode `episode`: reproducible, distinct per (seed, episode) with
    overwhelming probability, and in [0, 2³¹) like every seed the environment accepts."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1, np.uint32)[0] >> 1)


# ----- evaluation through the harness ---------------------------------------------------------------------


@dataclass(frozen=True)
class EvalResult:
    step: int
    hypervolume: float
    front_size: int
    collisions: int
    crash_steps: int
    wall_s: float

    def rank(self) -> tuple[int, int, float]:
        """The reference's checkpoint rule as a sort key (smaller is better)."""
        return (self.collisions, -self.front_size, -self.hypervolume)


def export_actor(actor: Actor, path: Path, source: str, seed: int) -> bytes:
    """Trace the actor to ONNX with the export's contract and parity checks, write it atomically, return it."""
    actor = copy.deepcopy(actor).eval()
    with torch.random.fork_rng(devices=[]):  # exporting must not move any generator training depends on
        model = export.trace_to_onnx(actor)
    export.set_metadata(model, actor, seed, source)
    export.verify_model(model, actor)
    model_bytes = model.SerializeToString()
    scene_rng = np.random.default_rng(seed)
    scenes = [random_scene(scene_rng, f"random-{i}") for i in range(export.RANDOM_PARITY_SCENES)]
    export.compare_backends(actor, model_bytes, scenes, tolerance=parity_tolerance(actor, scenes))
    export.atomic_write_bytes(path, model_bytes)
    return model_bytes


def parity_tolerance(actor: Actor, scenes: Sequence[Scene]) -> float:
    """The torch-vs-onnxruntime tolerance for an in-training export: `EVAL_PARITY_ROUNDING_FACTOR` times the
    largest difference between the actor in float32 and in float64 on the scenes, at least
    `EVAL_PARITY_TOLERANCE`."""
    exact = copy.deepcopy(actor).double()
    worst = 0.0
    with torch.no_grad():
        for scene in scenes:
            feeds = scene.inputs()
            single = actor(*(torch.from_numpy(feeds[name]) for name in contract.INPUT_NAMES)).double()
            double = exact(*(torch.from_numpy(feeds[name]).double() for name in contract.INPUT_NAMES))
            worst = max(worst, float((single - double).abs().max()))
    return max(EVAL_PARITY_TOLERANCE, EVAL_PARITY_ROUNDING_FACTOR * worst)


def evaluate(agent: TD3, step: int, args: argparse.Namespace, harness: Path) -> EvalResult:
    """Export the current actor and run `sim-harness eval` on it; its report gives the objectives."""
    started = time.perf_counter()
    eval_dir = args.out / "evals" / f"step{step:07d}"
    # A leftover folder is from an interrupted run; its cached jobs may belong to other weights.
    shutil.rmtree(eval_dir, ignore_errors=True)
    model_path = eval_dir / "actor.onnx"
    export_actor(agent.actor, model_path, f"train:{args.scenario}:seed{args.seed}:step{step}", args.seed)
    command = [str(harness), "eval", "--model", str(model_path), "--scenario", args.scenario,
               "--omegas", str(args.eval_omegas), "--seed", str(EVAL_SEED), "--shield", args.shield,
               "--jobs", str(args.eval_jobs), "--sumo", args.eval_sumo, "--out", str(eval_dir)]
    if args.scenario == "reference":
        command += ["--episodes", str(args.eval_episodes)]
    else:
        command += ["--duration", str(args.eval_duration)]
    log_path = eval_dir / "eval.log"
    # A job can fail for reasons outside the policy (a SUMO that did not start on a crowded machine); the
    # harness keeps the finished jobs, so a rerun only repeats the failed ones and gives the same report.
    for attempt in range(1, EVAL_ATTEMPTS + 1):
        with open(log_path, "ab") as log:
            completed = subprocess.run(command, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                       check=False)
        if completed.returncode == 0:
            break
        tail = log_path.read_text(errors="replace")[-2000:]
        if attempt == EVAL_ATTEMPTS:
            raise TrainError(f"evaluation at step {step} failed {attempt} times (exit {completed.returncode}): "
                             f"{' '.join(command)}\n{tail}")
        print(f"[train] evaluation at step {step} failed (exit {completed.returncode}), retrying the failed jobs: "
              f"{tail.strip().splitlines()[-1] if tail.strip() else ''}", file=sys.stderr)
    report = json.loads((eval_dir / "report.json").read_text())
    # The scenario's own objective definition: the reference's for its 4-vehicle episodes, the paper's otherwise.
    front = report["fronts"][args.scenario]
    shutil.rmtree(eval_dir / "jobs", ignore_errors=True)  # a restart cache only; the report has the results
    return EvalResult(
        step=step,
        hypervolume=float(front["hypervolume"]),
        front_size=len(front["points"]),
        collisions=sum(int(r["collisions"]) for r in report["records"]),
        crash_steps=sum(int(r["crash_steps"]) for r in report["records"]),
        wall_s=time.perf_counter() - started,
    )


# ----- the loop's timing: where its wall time goes ---------------------------------------------------------


@dataclass
class PhaseTimes:
    """Wall time (s) by phase of the loop: `act` choosing the actions, `env` in `env.step`, `learn` drawing the
    minibatch, storing the transition and the update, and `learn_wait`, of `learn`, learner 0 waiting at the
    gradient barriers for the other learners. Summed per step, per progress line, per episode and per
    evaluation interval (`RunState`'s act_s, env_s, learn_s, learn_wait_s)."""

    act: float = 0.0
    env: float = 0.0
    learn: float = 0.0
    learn_wait: float = 0.0

    @contextlib.contextmanager
    def timing(self, phase: Literal["act", "env", "learn"]) -> Iterator[None]:
        """Adds the wall time of the `with` block to `phase`."""
        started = time.perf_counter()
        try:
            yield
        finally:
            setattr(self, phase, getattr(self, phase) + (time.perf_counter() - started))

    def add(self, other: PhaseTimes) -> None:
        self.act += other.act
        self.env += other.env
        self.learn += other.learn
        self.learn_wait += other.learn_wait

    def per_step_ms(self, steps: int) -> tuple[float, float, float, float]:
        """(act, env, learn, learn_wait) in ms per step over `steps` steps."""
        act, env, learn, learn_wait = (1e3 * seconds / max(steps, 1)
                                       for seconds in (self.act, self.env, self.learn, self.learn_wait))
        return act, env, learn, learn_wait


# ----- run state, logs and checkpoints ---------------------------------------------------------------------


@dataclass
class RunState:
    """Counters and logs that a checkpoint carries besides the agent and the buffer."""

    step: int = 0
    episodes: int = 0
    next_eval: int = 0
    wall_s: float = 0.0  # training wall time before this process started (resumed runs)
    best: dict[str, Any] | None = None
    # Losses since the last evaluation (sums and counts, so a checkpoint between evaluations keeps them).
    critic_loss_sum: float = 0.0
    critic_loss_count: int = 0
    actor_loss_sum: float = 0.0
    actor_loss_count: int = 0
    # Wall time since the last evaluation in the loop's three phases (training.csv's act_s, env_s, learn_s), so
    # that where a run's time goes is measured in the run itself, not only by the benchmarks of its parts.
    act_s: float = 0.0  # choosing the actions (the actor's forward pass, or the random start actions)
    env_s: float = 0.0  # env.step: the harness stepping SUMO and sending the next graph
    learn_s: float = 0.0  # storing the transition and the TD3 update (sampling, packing, every learner)
    # Of learn_s, learner 0 waiting at the gradient barriers for the other learners (0 with one learner): what
    # the split of the minibatch (`--lead-share`) leaves unbalanced.
    learn_wait_s: float = 0.0
    training_rows: list[dict[str, Any]] = field(default_factory=list)
    episode_rows: list[dict[str, Any]] = field(default_factory=list)

    def add_update(self, update: UpdateInfo) -> None:
        self.critic_loss_sum += update.critic_loss
        self.critic_loss_count += 1
        if update.actor_loss is not None:
            self.actor_loss_sum += update.actor_loss
            self.actor_loss_count += 1

    def add_times(self, times: PhaseTimes) -> None:
        self.act_s += times.act
        self.env_s += times.env
        self.learn_s += times.learn
        self.learn_wait_s += times.learn_wait

    def start_interval(self) -> None:
        """After an evaluation: the losses and phase times of the next interval start from nothing."""
        self.critic_loss_sum, self.critic_loss_count, self.actor_loss_sum, self.actor_loss_count = 0.0, 0, 0.0, 0
        self.act_s, self.env_s, self.learn_s, self.learn_wait_s = 0.0, 0.0, 0.0, 0.0


def atomic_write_csv(path: Path, columns: Sequence[str], rows: Sequence[dict[str, Any]]) -> None:
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(columns), lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    export.atomic_write_bytes(path, text.getvalue().encode("utf-8"))


def atomic_torch_save(obj: Any, path: Path) -> None:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    export.atomic_write_bytes(path, buffer.getvalue())


def save_checkpoint(out: Path, args: argparse.Namespace, agent: TD3, buffer: ReplayBuffer,
                    rng: np.random.Generator, run: RunState, wall_s: float) -> None:
    """Replay first, under a name of its own, then the state that points to it: an interruption anywhere
    leaves the previous checkpoint complete and usable."""
    directory = out / "checkpoint"
    replay_name = f"replay-{run.step:08d}.npz"
    buffer.save(directory / replay_name)
    state = {
        "version": CHECKPOINT_VERSION,
        "settings": {key: getattr(args, key) for key in RESUME_KEYS},
        "agent": agent.state_dict(),
        "rng": rng.bit_generator.state,
        "torch_rng": torch.get_rng_state(),
        "run": {**asdict(run), "wall_s": wall_s},
        "replay": replay_name,
        "replay_added": buffer.added,
    }
    atomic_torch_save(state, directory / "state.pt")
    atomic_torch_save(agent.actor.state_dict(), out / "actor.pt")
    for old in directory.glob("replay-*.npz"):
        if old.name != replay_name:
            old.unlink()
    write_status(out, args, run, wall_s)


def write_status(out: Path, args: argparse.Namespace, run: RunState, wall_s: float) -> None:
    """`status.json`: where the checkpoint stands, small and plain, for `model_export.plan` and for people."""
    # Strict JSON: a loss before any update is NaN in the CSV and null here.
    last = ({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
             for k, v in run.training_rows[-1].items()} if run.training_rows else None)
    status = {
        "scenario": args.scenario, "seed": args.seed, "step": run.step, "steps": args.steps,
        "episodes": run.episodes, "wall_s": round(wall_s, 3), "finished": run.step >= args.steps,
        "best": run.best, "last_eval": last,
    }
    export.atomic_write_bytes(out / "status.json", (json.dumps(status, indent=2) + "\n").encode("utf-8"))


def load_checkpoint(out: Path, args: argparse.Namespace, agent: TD3,
                    rng: np.random.Generator) -> tuple[ReplayBuffer, RunState]:
    directory = out / "checkpoint"
    path = directory / "state.pt"
    if not path.is_file():
        raise TrainError(f"--resume: no checkpoint at {path}")
    # Our own file; it holds numpy generator states (plain dicts of ints), which the weights-only loader accepts.
    state = torch.load(path, map_location="cpu", weights_only=True)
    if state.get("version") != CHECKPOINT_VERSION:
        raise TrainError(f"{path}: checkpoint version {state.get('version')}, expected {CHECKPOINT_VERSION}")
    settings = {key: getattr(args, key) for key in RESUME_KEYS}
    saved = {k: state["settings"].get(k, RESUME_DEFAULTS.get(k)) for k in settings}
    differing = {k: (saved[k], v) for k, v in settings.items() if saved[k] != v}
    if differing:
        raise TrainError(f"--resume with settings other than the checkpoint's (checkpoint, now): {differing}")
    agent.load_state_dict(state["agent"])
    rng.bit_generator.state = state["rng"]
    torch.set_rng_state(state["torch_rng"])
    buffer = ReplayBuffer.load(directory / state["replay"])
    if buffer.added != state["replay_added"]:
        raise TrainError(f"{directory / state['replay']}: {buffer.added} transitions, the checkpoint expects "
                         f"{state['replay_added']}")
    return buffer, RunState(**state["run"])


def write_logs(out: Path, run: RunState) -> None:
    atomic_write_csv(out / "training.csv", TRAINING_COLUMNS, run.training_rows)
    atomic_write_csv(out / "episodes.csv", EPISODE_COLUMNS, run.episode_rows)


# ----- the training loop -----------------------------------------------------------------------------------


def mean_or_nan(total: float, count: int) -> float:
    return total / count if count else math.nan


def train(args: argparse.Namespace) -> RunState:
    harness = resolve_harness(args.harness)
    # One thread by default: SUMO and the harness need a core, and on 2 shared cores torch's thread pool
    # oversubscribes (an update measured 50× slower with 2 threads than with 1 under load). A lone run on an
    # otherwise idle 2-core machine gains 1.2× from a second thread (the update is mostly per-op overhead).
    torch.set_num_threads(args.threads)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    print(f"[train] run directory: {out.resolve()}", file=sys.stderr)
    config = TD3Config(batch_size=args.batch_size, start_steps=args.start_steps)
    agent = FastTD3(config, seed=args.seed)  # td3.TD3's update, written for speed
    # One generator for ω, random start actions, exploration noise and minibatch sampling: one state to save.
    rng = np.random.default_rng(args.seed)
    if args.resume:
        buffer, run = load_checkpoint(out, args, agent, rng)
        print(f"[train] resumed at step {run.step}, episode {run.episodes}, buffer {len(buffer)}", file=sys.stderr)
    else:
        buffer, run = ReplayBuffer(), RunState()
    try:
        board = Board(out, run.step if args.resume else None) if args.tensorboard == "on" else None
    except BoardError as error:
        raise TrainError(str(error)) from None
    process_start = time.perf_counter()
    wall_before = run.wall_s

    def wall_s() -> float:
        return wall_before + time.perf_counter() - process_start

    # Started after a resume has loaded the agent: the other learners begin as copies of it.
    learners = (ParallelLearners(agent, buffer, args.learners, args.threads, args.lead_share) if args.learners > 1
                else None)

    def evaluate_and_checkpoint() -> None:
        if learners is not None:
            learners.check_in_step()  # a learner out of step would make the checkpoint a lie
        result = evaluate(agent, run.step, args, harness)
        is_best = run.best is None or result.rank() < EvalResult(**run.best).rank()
        if is_best:
            run.best = asdict(result)
            evaluated = out / "evals" / f"step{run.step:07d}" / "actor.onnx"
            export.atomic_write_bytes(out / "best.onnx", evaluated.read_bytes())
            atomic_torch_save(agent.actor.state_dict(), out / "best_actor.pt")
        run.training_rows.append({
            "step": run.step, "wall_s": round(wall_s(), 3), "episodes": run.episodes,
            "hypervolume": result.hypervolume, "front_size": result.front_size, "collisions": result.collisions,
            "crash_steps": result.crash_steps, "critic_loss": mean_or_nan(run.critic_loss_sum, run.critic_loss_count),
            "actor_loss": mean_or_nan(run.actor_loss_sum, run.actor_loss_count), "updates": agent.critic_updates,
            "eval_wall_s": round(result.wall_s, 3), "best": int(is_best),
            "act_s": round(run.act_s, 3), "env_s": round(run.env_s, 3), "learn_s": round(run.learn_s, 3),
            "learn_wait_s": round(run.learn_wait_s, 3),
        })
        if board is not None:
            board.scalars(run.step, {"eval/hypervolume": result.hypervolume, "eval/front_size": result.front_size,
                                     "eval/collisions": result.collisions, "eval/crash_steps": result.crash_steps,
                                     "eval/wall_s": result.wall_s, "eval/best": int(is_best)})
        run.start_interval()
        run.next_eval = (run.step // args.eval_every + 1) * args.eval_every
        print(f"[train] eval at step {run.step}: hypervolume {result.hypervolume:.4f}, front {result.front_size}, "
              f"collisions {result.collisions}{' (best)' if is_best else ''}, {result.wall_s:.1f} s",
              file=sys.stderr)
        checkpoint()

    last_checkpoint = time.perf_counter()

    def checkpoint() -> None:
        nonlocal last_checkpoint
        # The state first, then the logs: the committed logs never run ahead of a checkpoint (a run killed in
        # between rewrites them from the checkpoint when it resumes).
        save_checkpoint(out, args, agent, buffer, rng, run, wall_s())
        write_logs(out, run)
        if board is not None:
            board.flush()  # what a resume keeps is on disk (the events after a checkpoint are purged on resume)
        last_checkpoint = time.perf_counter()

    def checkpoint_due(episode_wall_s: float) -> bool:
        """Whether waiting for the next episode end would stretch the gap between checkpoints past the bound
        (the next episode is assumed to take as long as the last)."""
        return time.perf_counter() - last_checkpoint + episode_wall_s > args.checkpoint_every_s

    env: IntersectionEnv | None = None
    try:
        if not args.resume:
            evaluate_and_checkpoint()  # step 0: the untrained policy
        env = IntersectionEnv(scenario=args.scenario, duration_s=args.episode_duration, shield=args.shield == "on",
                              harness=str(harness), work_dir=str(out / "env"), sumo=args.env_sumo)
        run_episodes(args, agent, env, rng, buffer, run, learners, evaluate_and_checkpoint, checkpoint,
                     checkpoint_due, board)
    finally:
        if board is not None:
            board.close()
        if env is not None:
            env.close()
        if learners is not None:
            learners.close()
    print(f"[train] done: {run.step} steps, {run.episodes} episodes, {wall_s():.0f} s; best "
          f"{run.best}", file=sys.stderr)
    return run


def run_episodes(args: argparse.Namespace, agent: TD3, env: IntersectionEnv, rng: np.random.Generator,
                 buffer: ReplayBuffer, run: RunState, learners: ParallelLearners | None,
                 evaluate_and_checkpoint: Callable[[], None], checkpoint: Callable[[], None],
                 checkpoint_due: Callable[[float], bool], board: Board | None = None) -> None:
    """Episodes until `args.steps`: acting, storing, one update per step after the start steps, evaluations,
    checkpoints; each episode's figures to `board` when given."""
    a_min, a_max = agent.a_min, agent.a_max
    progress = Progress(run.step)
    while run.step < args.steps:
        # ---- one episode: one ω, one scenario seed ----
        episode_started = time.perf_counter()
        omega = float(np.float32(rng.uniform(0.0, 1.0)))  # as the harness will hold it (f32)
        seed = episode_seed(args.seed, run.episodes)
        observation, info = env.reset(seed=seed, options={"omega": omega})
        state = to_graph(observation)
        totals = np.zeros(3)
        episode_return, collisions, arrivals, start_step = 0.0, 0, 0, run.step
        # For the board only: the episode's update figures (sums, counts) and phase times.
        updates = np.zeros(4)  # critic loss, Q, TD target sums; update count
        actor_updates = np.zeros(2)  # actor loss sum, count
        episode_times = PhaseTimes()
        done = False
        while not done:
            n = state.num_nodes
            times = PhaseTimes()
            with times.timing("learn"):
                # This step's update samples the buffer as it stands before the step: drawn (and, with several
                # learners, handed out) now, the other learners work on their shares while this one acts.
                prefetched = prefetch_update(args, run, buffer, learners, rng)
            with times.timing("act"):
                if run.step < args.start_steps:
                    actions = rng.uniform(a_min, a_max, size=n).astype(np.float32)
                else:
                    actions = agent.act(state, rng)
                full = np.zeros(contract.N_MAX, np.float32)  # the env's action space: one value per slot
                full[:n] = actions
            with times.timing("env"):
                observation, reward, terminated, truncated, info = env.step(full)
                next_state = to_graph(observation)
            with times.timing("learn"):
                if n > 0:  # with no vehicle there was no decision to learn from (the learners' mirrors too)
                    (learners or buffer).add(state, actions, reward, omega, next_state, terminated)
                run.step += 1
                if prefetched is not None:
                    update, times.learn_wait = complete_update(agent, learners, prefetched)
                    run.add_update(update)
                    updates += (update.critic_loss, update.q_mean, update.target_mean, 1)
                    if update.actor_loss is not None:
                        actor_updates += (update.actor_loss, 1)
            run.add_times(times)
            episode_times.add(times)
            totals += reward
            episode_return += float(scalarise(reward, omega))
            collisions += int(info["collisions"])
            arrivals += int(info["arrivals"])
            state = next_state
            done = terminated or truncated
            progress.step(times, args, run, len(buffer), learners is not None)

        run.episodes += 1
        run.episode_rows.append({
            "episode": run.episodes - 1, "start_step": start_step, "steps": run.step - start_step, "seed": seed,
            "sumo_seed": int(info["sumo_seed"]), "omega": omega, "return": episode_return,
            # Plain Python numbers: the checkpoint carries these rows and loads weights-only.
            "r_eff": float(totals[0]), "r_env": float(totals[1]), "r_saf": float(totals[2]),
            "collisions": collisions, "arrivals": arrivals, "terminated": int(terminated),
        })
        if board is not None:
            steps = run.step - start_step
            act_ms, env_ms, learn_ms, _ = episode_times.per_step_ms(steps)
            board.scalars(run.step, {
                "episode/return": episode_return, "episode/r_eff": totals[0], "episode/r_env": totals[1],
                "episode/r_saf": totals[2], "episode/omega": omega, "episode/steps": steps,
                "episode/collisions": collisions, "episode/arrivals": arrivals,
                "train/critic_loss": mean_or_nan(updates[0], int(updates[3])),
                "train/q_mean": mean_or_nan(updates[1], int(updates[3])),
                "train/td_target_mean": mean_or_nan(updates[2], int(updates[3])),
                "train/actor_loss": mean_or_nan(actor_updates[0], int(actor_updates[1])),
                "train/buffer": len(buffer),
                "speed/steps_per_s": steps / max(time.perf_counter() - episode_started, 1e-9),
                "speed/act_ms": act_ms, "speed/env_ms": env_ms, "speed/learn_ms": learn_ms,
            })
        # ---- at an episode end: evaluate when due, checkpoint at the end of the run and when time says ----
        if run.step >= run.next_eval:
            evaluate_and_checkpoint()
        elif run.step >= args.steps or checkpoint_due(time.perf_counter() - episode_started):
            checkpoint()


def prefetch_update(args: argparse.Namespace, run: RunState, buffer: ReplayBuffer,
                    learners: ParallelLearners | None, rng: np.random.Generator) -> Prefetched | Transitions | None:
    """The minibatch of this step's update (None when the step has none): one update per `--update-every`
    steps after the start steps, drawn from the buffer as it stands, and with several learners handed out."""
    updating = run.step >= args.start_steps and (run.step - args.start_steps) % args.update_every == 0
    if not updating or len(buffer) == 0:
        return None
    if learners is not None:
        return learners.prefetch(args.batch_size, rng, vehicles=args.batch_vehicles)
    return buffer.gather(buffer.draw_minibatch(args.batch_size, rng, args.batch_vehicles))


def complete_update(agent: TD3, learners: ParallelLearners | None,
                    prefetched: Prefetched | Transitions) -> tuple[UpdateInfo, float]:
    """The TD3 update on a prefetched minibatch, and the seconds learner 0 waited in it for the others."""
    if isinstance(prefetched, Prefetched):
        assert learners is not None
        waited = learners.wait_s
        update = learners.complete(prefetched)
        return update, learners.wait_s - waited
    return agent.update(prefetched.to_batch()), 0.0


class Progress:
    """The progress line on stderr, every `PROGRESS_EVERY_S`: steps/s, time to go and the phase times per step
    since the previous line."""

    def __init__(self, step: int) -> None:
        self._restart(step, time.perf_counter())

    def _restart(self, step: int, now: float) -> None:
        self.started, self.steps_at_start, self.times = now, step, PhaseTimes()

    def step(self, times: PhaseTimes, args: argparse.Namespace, run: RunState, buffered: int,
             parallel: bool) -> None:
        """Count one step's phase times; print the line when it is due."""
        self.times.add(times)
        now = time.perf_counter()
        if now - self.started < PROGRESS_EVERY_S:
            return
        steps = run.step - self.steps_at_start
        rate = steps / (now - self.started)
        act_ms, env_ms, learn_ms, wait_ms = self.times.per_step_ms(steps)
        last = run.training_rows[-1] if run.training_rows else None
        last_text = (f"last eval step {last['step']}: hv {last['hypervolume']:.4f}, front "
                     f"{last['front_size']}, collisions {last['collisions']}" if last else "no eval yet")
        waiting = f" of which waiting for learners {wait_ms:.1f} ms" if parallel else ""
        eta_h = max(args.steps - run.step, 0) / rate / 3600 if rate > 0 else math.inf
        print(f"[train] step {run.step}/{args.steps}, {rate:.0f} steps/s, ~{eta_h:.1f} h to go at this rate "
              f"(per step: act {act_ms:.1f} ms, env {env_ms:.1f} ms, learn {learn_ms:.1f} ms{waiting}), "
              f"episodes {run.episodes}, buffer {buffered}; {last_text}", file=sys.stderr)
        self._restart(run.step, now)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        train(args)
    except (TrainError, export.ExportError) as error:
        raise SystemExit(f"model_export.train: error: {error}") from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
