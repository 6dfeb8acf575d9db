"""Synthetic transitions for the TD3 and learner tests: valid random graphs chained into episodes."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from model_export import contract
from model_export.graphs import EDGE_DTYPE, CompactGraph
from model_export.learners import ParallelLearners
from model_export.replay import ReplayBuffer
from model_export.td3 import TD3Config


def random_graph(rng: np.random.Generator, omega: float, nodes: int | None = None,
                 edges: int | None = None) -> CompactGraph:
    """A valid graph: features on their normalised ranges, random typed edges, at most one per ordered vehicle
    pair and no self-loops, sorted by (target, relation, source) as the harness sends them."""
    n = int(rng.integers(1, 9)) if nodes is None else nodes
    features = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(0, 1, n), rng.uniform(-1, 1, n),
                                rng.integers(0, 2, n)]).astype(np.float32)
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j]
    m = int(rng.integers(0, len(pairs) + 1)) if edges is None else edges
    chosen = np.array([pairs[k] for k in rng.choice(len(pairs), size=m, replace=False)], np.int64).reshape(m, 2)
    rel = rng.integers(0, contract.RELATIONS, m)
    order = np.lexsort((chosen[:, 0], rel, chosen[:, 1]))
    edge_list = np.zeros(m, EDGE_DTYPE)
    if m:
        edge_list["src"], edge_list["dst"], edge_list["rel"] = chosen[order, 0], chosen[order, 1], rel[order]
        edge_list["feat"] = rng.uniform(0, 1, (m, 2))
    graph = CompactGraph(features, edge_list, float(np.float32(omega)))
    graph.validate()
    return graph


def fill(buffer: ReplayBuffer | ParallelLearners, rng: np.random.Generator, transitions: int,
         episode_length: int = 8) -> None:
    """Episodes of chained graphs (s' of one step is s of the next), one ω per episode, stored with `add`."""
    added = 0
    while added < transitions:
        omega = float(np.float32(rng.uniform()))
        state = random_graph(rng, omega)
        for t in range(episode_length):
            next_state = random_graph(rng, omega)
            terminal = t == episode_length - 1 and bool(rng.integers(0, 2))
            reward = np.array([rng.uniform(0, 1), rng.uniform(-1, 0), -10.0 * (rng.uniform() < 0.1)])
            buffer.add(state, rng.uniform(-5, 5, state.num_nodes).astype(np.float32), reward, omega,
                       next_state, terminal)
            state = next_state
            added += 1
            if added == transitions:
                return


def small_config(**changes: Any) -> TD3Config:
    return TD3Config(batch_size=32, start_steps=0, **changes)


def grad_of(parameter: torch.Tensor) -> torch.Tensor:
    """`parameter.grad`, which the test has just filled by a backward pass."""
    assert parameter.grad is not None
    return parameter.grad
