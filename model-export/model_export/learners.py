"""Data-parallel TD3: one update's minibatch split over learner processes, their gradients summed.

Why processes: on the 2-core machine a TD3 update on reference-scenario graphs is bound by eager torch's per-op
cost and by small matrix products that torch's intra-op threads do not speed up (an update measured no faster
with 2 threads than with 1, its small element-wise ops slower), and Python threads serialise on the GIL (two
half-batch backward passes in two threads: no gain). Two processes with one thread each and half the minibatch
each do run in parallel.

How, for `learners` processes (this one is learner 0 and owns the agent and the replay buffer the trainer uses):

- every other learner keeps a mirror of the replay buffer: each stored transition goes to it as it is stored
  (`add`; a state that is the previous next state is not sent again, so the mirror shares graphs as the buffer
  does), so that a minibatch is handed out as slots, and each learner gathers and packs its own share in
  parallel (gathering both shares on learner 0 cost ~3 ms of its ~20 ms per update, with the other learner
  idle meanwhile);
- learner 0 draws the minibatch's slots and the target-policy smoothing noise exactly as a lone learner does
  (same generators, same order), sends each other learner its slots with its slice of the noise, and then
  gathers its own (the first) share; in a training run learner 0 also acts and steps the environment while the
  others work, so it may take a smaller share (`lead_share`), though the others also store every transition
  into their mirrors and an equal split measured fastest on 2 cores (model-export/README.md);
- every learner runs `FastTD3.update` on its share with the whole minibatch's size and a `reduce` that sums the
  flat gradient buffer (`td3_fast.FlatGradients`) over the learners through shared memory: each writes its row,
  all meet at a barrier (pipes), each sums the rows with the same operation, so every learner gets the same bits,
  takes the same optimizer step and keeps the same parameters (checked with the mirrors' sizes:
  `check_in_step`);
- the shared rows alternate between two sets (reduction k uses set k mod 2): a learner writes set k mod 2 only
  after barrier k − 1, which nobody passes before every learner has read reduction k − 2 out of that set.

The result equals one learner's update on the whole minibatch up to float rounding (the sum is split), which
`tests/test_learners.py` checks; a run is reproducible for a given number of learners.
A learner that dies or stops answering is reported (`LearnerError`), never waited for forever.
"""

from __future__ import annotations

import hashlib
import tempfile
import time
import traceback
from dataclasses import asdict, dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.multiprocessing

from model_export.graphs import CompactGraph
from model_export.replay import ReplayBuffer, Transitions
from model_export.td3 import TD3, TD3Config, UpdateInfo
from model_export.td3_fast import FastTD3

BARRIER_TIMEOUT_S = 300.0
"""How long a learner waits for the others inside one update (a paper-scenario update takes ~0.2 s)."""
START_TIMEOUT_S = 300.0
"""How long the trainer waits for a new learner process to import torch and load the agent."""


class LearnerError(RuntimeError):
    """A learner process failed, exited or stopped answering; the message says which and why."""


def parameter_digest(agent: TD3) -> str:
    """A hash of every network parameter (actor, critic and both targets): equal learners give equal digests."""
    digest = hashlib.blake2b(digest_size=16)
    for module in (agent.actor, agent.critic, agent.actor_target, agent.critic_target):
        for parameter in module.parameters():
            digest.update(parameter.detach().numpy().tobytes())
    return digest.hexdigest()


class _SharedSum:
    """The `reduce` of one learner: sum a flat tensor over all learners through shared memory (module docs)."""

    def __init__(self, rank: int, rows: torch.Tensor, links: list[Connection], describe: Any) -> None:
        self.rank = rank
        self.rows = rows  # [2 sets, learners, capacity] f32, shared
        self.links = links  # learner 0: one sync pipe per other learner; others: the pipe to learner 0
        self.describe = describe  # () -> str: why a peer is gone, for the error message
        self.count = 0
        self.wait_s = 0.0  # time spent in the barriers, waiting for the other learners (a run's diagnostics)

    def __call__(self, flat: torch.Tensor) -> None:
        rows = self.rows[self.count % 2, :, : flat.numel()]
        self.count += 1
        rows[self.rank].copy_(flat)
        arrived = time.perf_counter()
        self._barrier()
        self.wait_s += time.perf_counter() - arrived
        torch.sum(rows, dim=0, out=flat)

    def _receive(self, link: Connection) -> None:
        if not link.poll(BARRIER_TIMEOUT_S):
            raise LearnerError(f"learner {self.rank}: no word from the other learners in {BARRIER_TIMEOUT_S:.0f} s "
                               f"within an update; {self.describe()}")
        try:
            link.recv_bytes()
        except (EOFError, OSError):
            raise LearnerError(f"learner {self.rank}: another learner has gone within an update; "
                               f"{self.describe()}") from None

    def _barrier(self) -> None:
        # Star-shaped: the others report to learner 0, which releases them once all have arrived.
        if self.rank == 0:
            for link in self.links:
                self._receive(link)
            for link in self.links:
                link.send_bytes(b"g")
        else:
            self.links[0].send_bytes(b"a")
            self._receive(self.links[0])


def _learner_main(rank: int, control: Connection, sync: Connection, rows: torch.Tensor, config: dict[str, Any],
                  bounds: tuple[float, float], threads: int, state: dict[str, Any], replay_capacity: int,
                  replay_file: str | None) -> None:
    """A learner process other than 0: an equal agent and replay buffer, then one message at a time (a transition
    to store, an update on slots of the buffer, a digest) until told to stop."""
    try:
        torch.set_num_threads(threads)
        agent = FastTD3(TD3Config(**config), a_min=bounds[0], a_max=bounds[1])
        agent.load_state_dict(state)
        replay = ReplayBuffer.load(Path(replay_file)) if replay_file is not None else ReplayBuffer(replay_capacity)
        reduce = _SharedSum(rank, rows, [sync], lambda: "learner 0 (the trainer) has stopped")
        control.send(("ready", parameter_digest(agent), replay.added))
        last_next_state: CompactGraph | None = None
        while True:
            try:
                message = control.recv()
            except EOFError:  # the trainer has gone: nothing left to do
                return
            if message[0] == "add":
                _, graph, actions, reward, omega, next_state, terminal = message
                source = last_next_state if graph is None else graph
                assert source is not None, "the first transition a learner is sent carries its state"
                replay.add(source, actions, reward, omega, next_state, terminal)
                last_next_state = next_state
            elif message[0] == "update":
                _, slots, noise, minibatch_size = message
                agent.update(replay.gather(slots).to_batch(), minibatch_size=minibatch_size,
                             noise=torch.from_numpy(noise), reduce=reduce)
            elif message[0] == "digest":
                control.send(("digest", parameter_digest(agent), replay.added))
            elif message[0] == "stop":
                return
            else:
                raise ValueError(f"unknown message {message[0]!r}")
    except BaseException:  # reported to the trainer, which raises it; the process then ends
        try:
            control.send(("error", traceback.format_exc()))
        except (BrokenPipeError, OSError):
            pass


@dataclass(frozen=True)
class Prefetched:
    """A minibatch handed out by `ParallelLearners.prefetch`: learner 0's share, its slice of the smoothing
    noise and the whole minibatch's size."""

    own: Transitions
    noise: torch.Tensor
    batch_size: int


def split_minibatch(indices: np.ndarray, learners: int, lead_share: float | None = None) -> list[np.ndarray]:
    """A minibatch's slots per learner: contiguous, learner 0 first. Learner 0 takes `lead_share` of them (at
    least one, leaving at least one per other learner) and the others split the rest as equally as possible;
    without a `lead_share` all split equally."""
    if lead_share is None:
        return np.array_split(indices, learners)
    others = learners - 1
    lead = min(max(round(len(indices) * lead_share), 1), len(indices) - others)
    return [indices[:lead], *np.array_split(indices[lead:], others)]


class ParallelLearners:
    """`learners` processes sharing every TD3 update of `agent` on `replay` (this process is learner 0; see the
    module docs).

    Use as a context manager, or call `close`. Transitions are stored with `add` (into `replay` and every
    mirror; `replay.add` directly would leave the mirrors behind, which `check_in_step` detects); `update`
    replaces `agent.update(replay.sample(...))`, and a training loop splits it into `prefetch` (before it acts)
    and `complete` (after it has stored the step). `lead_share` is learner 0's fraction of each minibatch
    (`split_minibatch`; default an equal split): learner 0 also acts and steps the environment, so with 2
    learners a smaller share keeps both cores busier.
    """

    def __init__(self, agent: FastTD3, replay: ReplayBuffer, learners: int, threads: int = 1,
                 lead_share: float | None = None) -> None:
        if learners < 2:
            raise ValueError(f"ParallelLearners needs at least 2 learners, got {learners}")
        if lead_share is not None and not 0.0 < lead_share < 1.0:
            raise ValueError(f"lead_share must be a fraction strictly between 0 and 1, got {lead_share}")
        self.agent = agent
        self.replay = replay
        self.learners = learners
        self.lead_share = lead_share
        capacity = max(agent.critic_gradients.buffer.numel(), agent.actor_gradients.buffer.numel())
        self._rows = torch.zeros(2, learners, capacity).share_memory_()
        context = torch.multiprocessing.get_context("spawn")
        self._controls: list[Connection] = []
        self._syncs: list[Connection] = []
        self._processes: list[Any] = []
        self._last_next_state: CompactGraph | None = None
        state = agent.state_dict()
        # A buffer that already holds transitions (a resumed run) reaches the mirrors as a file, read once.
        with tempfile.TemporaryDirectory(prefix="td3-learners-") as directory:
            replay_file = None
            if replay.added > 0:
                replay_file = str(Path(directory) / "replay.npz")
                replay.save(Path(replay_file))
            try:
                for rank in range(1, learners):
                    control, control_child = context.Pipe()
                    sync, sync_child = context.Pipe()
                    process = context.Process(
                        target=_learner_main, name=f"td3-learner-{rank}", daemon=True,
                        args=(rank, control_child, sync_child, self._rows, asdict(agent.config),
                              (agent.a_min, agent.a_max), threads, state, replay.capacity, replay_file))
                    process.start()
                    control_child.close()
                    sync_child.close()
                    self._controls.append(control)
                    self._syncs.append(sync)
                    self._processes.append(process)
                own = parameter_digest(agent)
                for rank, control in enumerate(self._controls, start=1):
                    reply = self._reply(rank, control, START_TIMEOUT_S, "starting")
                    if reply != ("ready", own, replay.added):
                        raise LearnerError(f"learner {rank} started with other parameters or another replay "
                                           f"buffer than learner 0")
            except BaseException:
                self.close()
                raise
        self._reduce = _SharedSum(0, self._rows, self._syncs, self._describe)
        self._pending: Prefetched | None = None

    def _describe(self) -> str:
        """What the other learners report or their exit codes (for error messages)."""
        parts = []
        for rank, (control, process) in enumerate(zip(self._controls, self._processes), start=1):
            reason = None
            try:
                if control.poll(0):
                    message = control.recv()
                    if message[0] == "error":
                        reason = f"failed:\n{message[1]}"
            except (EOFError, OSError):
                pass
            if reason is None:
                reason = "running" if process.is_alive() else f"exited with code {process.exitcode}"
            parts.append(f"learner {rank} {reason}")
        return "; ".join(parts)

    def _reply(self, rank: int, control: Connection, timeout_s: float, doing: str) -> tuple[Any, ...]:
        if not control.poll(timeout_s):
            raise LearnerError(f"learner {rank}: no answer in {timeout_s:.0f} s while {doing}; {self._describe()}")
        try:
            message = control.recv()
        except (EOFError, OSError):
            raise LearnerError(f"learner {rank} has gone while {doing}; {self._describe()}") from None
        if message[0] == "error":
            raise LearnerError(f"learner {rank} failed while {doing}:\n{message[1]}")
        return tuple(message)

    def shares(self, indices: np.ndarray) -> list[np.ndarray]:
        """The minibatch's slots per learner (`split_minibatch` with this setup's learners and lead share)."""
        return split_minibatch(indices, self.learners, self.lead_share)

    def add(self, state: CompactGraph, actions: np.ndarray, reward: np.ndarray, omega: float,
            next_state: CompactGraph, terminal: bool) -> None:
        """`ReplayBuffer.add` on the replay buffer and on every mirror (a transition it refuses is sent nowhere)."""
        self.replay.add(state, actions, reward, omega, next_state, terminal)
        graph = None if state is self._last_next_state else state  # the mirror still holds it
        self._last_next_state = next_state
        self._send_all(("add", graph, actions, reward, omega, next_state, terminal))

    def prefetch(self, batch_size: int, rng: np.random.Generator, *, vehicles: int | None = None) -> Prefetched:
        """Draw the next update's minibatch as `replay.sample(batch_size, rng)` would (or, given `vehicles`, as
        `replay.draw_by_vehicles(vehicles, rng)` does), and hand the other learners their slots: they gather
        their shares and start on them at once, while this process acts and steps the environment before it
        `complete`s the update with its own share (gathered here, so the minibatch is the buffer's state now,
        whatever is stored in between; the mirrors store it after)."""
        if self._pending is not None:
            raise RuntimeError("prefetch called again before the previous minibatch's update was completed")
        slots = self.replay.draw_minibatch(batch_size, rng, vehicles)
        batch_size = len(slots)
        if batch_size < self.learners:
            raise ValueError(f"minibatch of {batch_size} graphs is smaller than the number of learners "
                             f"({self.learners})")
        shares = self.shares(slots)
        node_counts = [self.replay.next_state_vehicles(share) for share in shares]
        noise = self.agent.target_noise(sum(node_counts))  # one draw for the minibatch, as a lone learner's
        noise_parts = noise.split(node_counts)
        for rank, control in enumerate(self._controls, start=1):
            self._send(rank, control, ("update", shares[rank], noise_parts[rank].numpy(), batch_size))
        self._pending = Prefetched(self.replay.gather(shares[0]), noise_parts[0], batch_size)
        return self._pending

    def complete(self, prefetched: Prefetched) -> UpdateInfo:
        """The TD3 update on the minibatch of the last `prefetch`, shared with the other learners."""
        if prefetched is not self._pending:
            raise RuntimeError("complete needs the minibatch of the last prefetch, once")
        self._pending = None
        return self.agent.update(prefetched.own.to_batch(), minibatch_size=prefetched.batch_size,
                                 noise=prefetched.noise, reduce=self._reduce)

    @property
    def wait_s(self) -> float:
        """Seconds this process (learner 0) has waited at the gradient barriers for the others, in total: the
        part of its updates that an uneven split (`lead_share`) or a slow peer costs."""
        return self._reduce.wait_s

    def update(self, batch_size: int, rng: np.random.Generator) -> UpdateInfo:
        """One TD3 update on a minibatch drawn as `replay.sample(batch_size, rng)` would draw it."""
        return self.complete(self.prefetch(batch_size, rng))

    def update_by_vehicles(self, vehicles: int, rng: np.random.Generator) -> UpdateInfo:
        """One TD3 update on a minibatch drawn as `replay.draw_by_vehicles(vehicles, rng)` would draw it."""
        return self.complete(self.prefetch(0, rng, vehicles=vehicles))

    def _send(self, rank: int, control: Connection, message: tuple[Any, ...]) -> None:
        try:
            control.send(message)
        except (BrokenPipeError, OSError):
            raise LearnerError(f"learner {rank} has gone; {self._describe()}") from None

    def _send_all(self, message: tuple[Any, ...]) -> None:
        for rank, control in enumerate(self._controls, start=1):
            self._send(rank, control, message)

    def check_in_step(self) -> None:
        """Raise LearnerError unless every learner holds exactly learner 0's parameters and as many
        transitions."""
        if self._pending is not None:  # the others are inside that update, waiting for this process
            raise RuntimeError("check_in_step between prefetch and complete")
        own = parameter_digest(self.agent)
        for rank, control in enumerate(self._controls, start=1):
            self._send(rank, control, ("digest",))
            reply = self._reply(rank, control, BARRIER_TIMEOUT_S, "comparing parameters")
            if reply[:2] != ("digest", own):
                raise LearnerError(f"learner {rank}'s parameters differ from learner 0's")
            if reply[2] != self.replay.added:
                raise LearnerError(f"learner {rank}'s replay buffer holds {reply[2]} transitions ever added, "
                                   f"learner 0's {self.replay.added}: a transition was stored past `add`")

    def close(self) -> None:
        """Stop the other learners (idempotent)."""
        # Sync pipes first: a learner left waiting inside an update (this process failed in it) sees them close
        # and ends at once instead of after the barrier timeout.
        for sync in self._syncs:
            sync.close()
        for control in self._controls:
            try:
                control.send(("stop",))
            except (BrokenPipeError, OSError):
                pass
        for process in self._processes:
            process.join(timeout=10)
            if process.is_alive():
                process.terminate()
                process.join(timeout=10)
        for control in self._controls:
            control.close()
        self._controls, self._syncs, self._processes = [], [], []

    def __enter__(self) -> ParallelLearners:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
