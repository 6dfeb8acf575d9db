"""FIFO replay buffer of graph transitions for TD3 (capacity 10⁶, as in the reference).

A transition is (s, a, r, ω, s', terminal):

- `s`, `s'`: `CompactGraph`s exactly as the harness sent them (node features and an edge list, no dense
  tensors). Consecutive transitions of an episode share one graph object (s' of step t *is* s of step t+1), so
  memory holds each observation once; `save` keeps that sharing on disk.
- `a`: the accelerations of s's vehicles, in slot order (f32[n]).
- `r`: the reward *vector* (R_eff, R_env, R_saf); it is scalarised at sampling time with the stored ω.
- `ω`: stored once. The ω that conditioned the action is the ω that scalarises its reward and the ω inside s
  and s' (`add` checks this). The reference resampled ω every step and scalarised with the new one, which
  decorrelates reward and ω (reference-implementation.md §18.1); the single stored ω makes that impossible.

Memory: a paper-scenario observation of ~20 vehicles and ~200 edges is ~2.5 kB of arrays (16 B per vehicle,
11 B per edge) plus ~0.3 kB of object overhead, stored once; 300 000 transitions fit in about 1 GB.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model_export import contract
from model_export.env import scalarise_rows
from model_export.graphs import EDGE_DTYPE, CompactGraph, GraphArrays, PackedBatch, concatenate, pack_arrays

CAPACITY = 1_000_000
"""The reference's buffer size."""
FORMAT_VERSION = 1
"""Layout of the saved buffer; `load` refuses others."""


@dataclass(frozen=True)
class Batch:
    """A sampled minibatch of G transitions, ready for a TD3 update.

    `actions[V]` follows the node order of `states` (graph by graph, slot order); `rewards[G]` is
    ω·R_eff + (1−ω)·R_env + R_saf with each transition's own stored ω; `terminals[G]` is 1.0 where s' ended
    the episode by termination (not by truncation, which bootstraps).
    """

    states: PackedBatch
    actions: torch.Tensor
    rewards: torch.Tensor
    next_states: PackedBatch
    terminals: torch.Tensor
    omegas: torch.Tensor


@dataclass(frozen=True)
class Transitions:
    """A minibatch before packing: numpy arrays only, so that it pickles cheaply (a second learner process
    receives its share of every minibatch this way, `learners.py`). Same meaning as `Batch`'s fields."""

    states: GraphArrays
    actions: np.ndarray  # [V] f32
    rewards: np.ndarray  # [G] f32
    next_states: GraphArrays
    terminals: np.ndarray  # [G] f32
    omegas: np.ndarray  # [G] f32

    def to_batch(self) -> Batch:
        return Batch(states=pack_arrays(self.states), actions=torch.from_numpy(self.actions),
                     rewards=torch.from_numpy(self.rewards), next_states=pack_arrays(self.next_states),
                     terminals=torch.from_numpy(self.terminals), omegas=torch.from_numpy(self.omegas))


def _same_omega(a: float, b: float) -> bool:
    """ω crosses the wire as f32, so ω values are compared at that precision."""
    return bool(np.float32(a) == np.float32(b))


class ReplayBuffer:
    """Ring buffer: once full, each new transition overwrites the oldest one."""

    def __init__(self, capacity: int = CAPACITY) -> None:
        if capacity <= 0:
            raise ValueError(f"capacity must be positive, got {capacity}")
        self.capacity = capacity
        # Graphs are kept as objects (shared between s' and the next s); the fixed-size parts live in arrays.
        self._states: list[CompactGraph | None] = [None] * capacity
        self._next_states: list[CompactGraph | None] = [None] * capacity
        # np.zeros is lazily backed by the OS: untouched rows of a 10⁶-row buffer cost no memory.
        self._actions = np.zeros((capacity, contract.N_MAX), np.float32)
        self._rewards = np.zeros((capacity, 3), np.float64)
        self._omegas = np.zeros(capacity, np.float64)
        self._terminals = np.zeros(capacity, np.bool_)
        # Vehicles in each slot's s', so that a minibatch's count (the smoothing noise's size, drawn before the
        # learners gather) is one vector sum instead of a Python loop over 256 graphs (~0.6 ms per update).
        self._next_vehicles = np.zeros(capacity, np.int64)
        # Vehicles in each slot's s: what a minibatch sized by vehicles (`draw_by_vehicles`) counts.
        self._vehicles = np.zeros(capacity, np.int64)
        self._position = 0  # next slot to write
        self._size = 0
        self.added = 0  # transitions ever added (a checkpoint cross-check)

    def __len__(self) -> int:
        return self._size

    def add(self, state: CompactGraph, actions: np.ndarray, reward: np.ndarray, omega: float,
            next_state: CompactGraph, terminal: bool) -> None:
        """Store one transition; raise ValueError on anything inconsistent (never store a doubtful sample)."""
        actions = np.asarray(actions, np.float32)
        reward = np.asarray(reward, np.float64)
        if state.num_nodes == 0:
            # No vehicle, no decision: Q(s, ·) of an empty graph is 0 by definition, nothing to learn.
            raise ValueError("state has no vehicles; transitions without a decision are not stored")
        if actions.shape != (state.num_nodes,) or not np.isfinite(actions).all():
            raise ValueError(f"actions: expected {state.num_nodes} finite values, got shape {list(actions.shape)}")
        if reward.shape != (3,) or not np.isfinite(reward).all():
            raise ValueError(f"reward: expected 3 finite values (R_eff, R_env, R_saf), got {reward!r}")
        if not 0.0 <= omega <= 1.0:
            raise ValueError(f"omega {omega} outside [0, 1]")
        if not (_same_omega(omega, state.omega) and _same_omega(omega, next_state.omega)):
            raise ValueError(f"omega mismatch: transition {omega}, s {state.omega}, s' {next_state.omega}; "
                             f"the ω of the action must be the ω of its graphs and of its reward")
        state.validate()
        if next_state is not state:
            next_state.validate()

        i = self._position
        self._states[i] = state
        self._next_states[i] = next_state
        self._actions[i, : state.num_nodes] = actions
        self._rewards[i] = reward
        self._omegas[i] = omega
        self._terminals[i] = terminal
        self._next_vehicles[i] = next_state.num_nodes
        self._vehicles[i] = state.num_nodes
        self._position = (i + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)
        self.added += 1

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """`batch_size` transitions drawn uniformly with replacement (as the reference's buffer does)."""
        return self.batch(self.draw(batch_size, rng))

    def draw(self, batch_size: int, rng: np.random.Generator) -> np.ndarray:
        """The slots `sample` would take (one draw from `rng`), for callers that split a minibatch."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty buffer")
        return rng.integers(0, self._size, size=batch_size)

    def draw_by_vehicles(self, vehicles: int, rng: np.random.Generator) -> np.ndarray:
        """A minibatch sized by vehicles rather than graphs: the shortest prefix of `vehicles` uniform draws (with
        replacement) whose states hold at least `vehicles` vehicles together, or all of them (every stored
        state has at least one vehicle, so that many draws always suffice). One draw from `rng` of a fixed size,
        so the generator moves the same way whatever the graphs hold. The cost of an update follows its
        vehicles and edges, so this keeps it steady while the traffic a policy lets in grows."""
        if vehicles <= 0:
            raise ValueError(f"vehicles must be positive, got {vehicles}")
        candidates = self.draw(vehicles, rng)
        reached = np.cumsum(self._vehicles[candidates]) >= vehicles
        return candidates[: int(np.argmax(reached)) + 1]

    def draw_minibatch(self, batch_size: int, rng: np.random.Generator, vehicles: int | None = None) -> np.ndarray:
        """The slots of one update's minibatch: `draw(batch_size)` graphs, or `draw_by_vehicles(vehicles)` when a
        vehicle count is given (the trainer's `--batch-size` / `--batch-vehicles`)."""
        return self.draw(batch_size, rng) if vehicles is None else self.draw_by_vehicles(vehicles, rng)

    def batch(self, indices: Sequence[int] | np.ndarray) -> Batch:
        """The transitions at the given slots, packed (also used by tests to build a fixed batch)."""
        return self.gather(indices).to_batch()

    def gather(self, indices: Sequence[int] | np.ndarray) -> Transitions:
        """The transitions at the given slots, unpacked.

        Vectorised over the batch (it runs once per update): rewards, actions and flags come from the fixed
        arrays by fancy indexing; only the graphs are collected one by one.
        """
        indices = np.asarray(indices, np.int64)
        self._check_slots(indices)
        slots = indices.tolist()
        states = concatenate([self._states[i] for i in slots])
        next_states = concatenate([self._next_states[i] for i in slots])
        # Each row's first n entries are its actions (slot order); the mask keeps them, row by row.
        actions = self._actions[indices][np.arange(contract.N_MAX) < states.node_counts[:, None]]
        omegas = self._omegas[indices]
        vectors = self._rewards[indices]
        rewards = scalarise_rows(vectors, omegas)
        return Transitions(states=states, actions=np.ascontiguousarray(actions), rewards=rewards.astype(np.float32),
                           next_states=next_states, terminals=self._terminals[indices].astype(np.float32),
                           omegas=omegas.astype(np.float32))

    def next_state_vehicles(self, indices: Sequence[int] | np.ndarray) -> int:
        """Vehicles in the next states of the given slots, all together (the node rows `gather` would give s')."""
        indices = np.asarray(indices, np.int64)
        self._check_slots(indices)
        return int(self._next_vehicles[indices].sum())

    def _check_slots(self, indices: np.ndarray) -> None:
        """Raise IndexError naming a slot that holds no transition (slots [0, size) are filled, FIFO)."""
        if indices.size and (int(indices.min()) < 0 or int(indices.max()) >= self._size):
            bad = int(indices.min()) if int(indices.min()) < 0 else int(indices.max())
            raise IndexError(f"slot {bad} holds no transition (size {self._size})")

    def reward_vector(self, index: int) -> np.ndarray:
        """The stored (R_eff, R_env, R_saf) of a slot (for inspection and tests)."""
        self._check_slots(np.array([index]))
        return self._rewards[index].copy()

    def omega(self, index: int) -> float:
        self._check_slots(np.array([index]))
        return float(self._omegas[index])

    def nbytes(self) -> int:
        """Bytes of array data held: each distinct graph once, plus the used rows of the fixed arrays."""
        seen: set[int] = set()
        total = 0
        for store in (self._states, self._next_states):
            for graph in store[: self._size]:
                if graph is not None and id(graph) not in seen:
                    seen.add(id(graph))
                    total += graph.nodes.nbytes + graph.edges.nbytes
        row = self._actions.itemsize * contract.N_MAX + 3 * 8 + 8 + 1
        return total + row * self._size

    # ----- persistence -------------------------------------------------------------------------------------

    def save(self, path: Path) -> None:
        """Write the buffer to `path` (npz, no pickle) atomically: readers see the old file or the whole new one.

        Slots are written in physical order with the write position, so a loaded buffer samples exactly as the
        saved one would have (resumed runs equal uninterrupted ones). Shared graphs are written once.
        """
        graph_row: dict[int, int] = {}
        graphs: list[CompactGraph] = []

        def row_of(graph: CompactGraph | None) -> int:
            assert graph is not None
            key = id(graph)
            if key not in graph_row:
                graph_row[key] = len(graphs)
                graphs.append(graph)
            return graph_row[key]

        n = self._size
        state_rows = np.array([row_of(g) for g in self._states[:n]], np.int64)
        next_rows = np.array([row_of(g) for g in self._next_states[:n]], np.int64)
        node_counts = np.array([g.num_nodes for g in graphs], np.int64)
        edge_counts = np.array([g.num_edges for g in graphs], np.int64)
        nodes = (np.concatenate([g.nodes for g in graphs]) if graphs
                 else np.zeros((0, contract.NODE_FEATURES), np.float32))
        edges = np.concatenate([g.edges for g in graphs]) if graphs else np.zeros(0, EDGE_DTYPE)
        arrays: dict[str, np.ndarray] = {
            "format_version": np.array(FORMAT_VERSION),
            "capacity": np.array(self.capacity),
            "position": np.array(self._position),
            "added": np.array(self.added),
            "state_rows": state_rows,
            "next_rows": next_rows,
            "node_counts": node_counts,
            "edge_counts": edge_counts,
            "graph_omegas": np.array([g.omega for g in graphs], np.float64),
            "nodes": nodes,
            "edges": edges,
            "actions": self._actions[:n],
            "rewards": self._rewards[:n],
            "omegas": self._omegas[:n],
            "terminals": self._terminals[:n],
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, temp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as file:
                # Uncompressed: graphs barely compress and saving must stay fast. (numpy's stub fears that ** could
                # name allow_pickle; these keys are fixed above.)
                np.savez(file, **arrays)  # type: ignore[arg-type]
                file.flush()
                os.fsync(file.fileno())
            os.chmod(temp_name, 0o644)  # mkstemp makes 0600; the other run files are 0644 too
            os.replace(temp_name, path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(temp_name)
            raise

    @classmethod
    def load(cls, path: Path) -> ReplayBuffer:
        """Read a buffer written by `save` (same capacity, same slots, same write position, graphs shared)."""
        with np.load(path, allow_pickle=False) as data:
            version = int(data["format_version"])
            if version != FORMAT_VERSION:
                raise ValueError(f"{path}: replay format {version}, expected {FORMAT_VERSION}")
            buffer = cls(int(data["capacity"]))
            node_counts, edge_counts = data["node_counts"], data["edge_counts"]
            node_starts = np.concatenate([[0], np.cumsum(node_counts)])
            edge_starts = np.concatenate([[0], np.cumsum(edge_counts)])
            nodes, edges, graph_omegas = data["nodes"], data["edges"], data["graph_omegas"]
            # Views into the loaded arrays, not copies: one allocation for all graphs, as lean as on save.
            graphs = [
                CompactGraph(nodes[node_starts[k]: node_starts[k + 1]],
                             edges[edge_starts[k]: edge_starts[k + 1]], float(graph_omegas[k]))
                for k in range(len(node_counts))
            ]
            n = len(data["state_rows"])
            buffer._states[:n] = [graphs[r] for r in data["state_rows"]]
            buffer._next_states[:n] = [graphs[r] for r in data["next_rows"]]
            buffer._actions[:n] = data["actions"]
            buffer._rewards[:n] = data["rewards"]
            buffer._omegas[:n] = data["omegas"]
            buffer._terminals[:n] = data["terminals"]
            buffer._next_vehicles[:n] = node_counts[data["next_rows"]]
            buffer._vehicles[:n] = node_counts[data["state_rows"]]
            buffer._size = n
            buffer._position = int(data["position"])
            buffer.added = int(data["added"])
        return buffer
