"""Timings of the trainer's TD3 update on 1 CPU thread (as train.py runs): does it fit the training budget?

    python -m model_export.bench_networks [--batch 256] [--repeats 30] [--threads 1] [--learners 2]

300k TD3 updates (each with two pack() calls, s and s') in about an hour means
≤ 11 ms per learning step. Two graph sizes, batch 256 each:
- reference: the authors' scenario (4 vehicles, one per approach, 8–12 directed edges, mostly crossing);
- paper: ~20 vehicles, ~150–250 edges (a busy junction: crossing pairs both ways, same-lane leader → follower).
Every row is the median over repeats, after warm-up, with the fastest repeat beside it: on a shared machine the
median absorbs other processes' load, the minimum is closer to what a quiet machine gives. The last rows are the
trainer's own step (minibatch drawn from a replay buffer, packed, one update), with one learner and with
`--learners` data-parallel processes (`model_export.learners`), each timed over two consecutive updates (one with
the delayed actor step) and halved.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

from model_export import contract
from model_export.graphs import EDGE_DTYPE, CompactGraph, pack
from model_export.learners import ParallelLearners
from model_export.replay import Batch, ReplayBuffer
from model_export.td3 import TD3Config
from model_export.td3_fast import FastTD3

BUDGET_MS = 11.0


def _graph(rng: np.random.Generator, lanes: np.ndarray, electric: np.ndarray, crossing_pairs: int,
           same_lane: bool) -> CompactGraph:
    """A random graph on vehicles with the given lanes and powertrains: crossing edges both ways between
    vehicles of different lanes, and same-lane edges from every vehicle to each one behind it on its lane."""
    n = lanes.shape[0]
    # Position along the lane: a lower index is further ahead, so leaders come first.
    src, dst, rel = [], [], []
    if same_lane:
        for i in range(n):
            for j in range(i + 1, n):
                if lanes[i] == lanes[j]:
                    src.append(i)
                    dst.append(j)
                    rel.append(0)
    candidates = [(i, j) for i in range(n) for j in range(i + 1, n) if lanes[i] != lanes[j]]
    chosen = rng.choice(len(candidates), size=min(crossing_pairs, len(candidates)), replace=False)
    for c in chosen:
        i, j = candidates[c]
        src += [i, j]
        dst += [j, i]
        rel += [1, 1]
    src_a, dst_a = np.array(src, np.int64), np.array(dst, np.int64)
    edges = np.zeros(src_a.shape[0], EDGE_DTYPE)
    edges["src"], edges["dst"] = src_a, dst_a
    edges["rel"] = 4 * np.array(rel, np.int64) + 2 * electric[src_a] + electric[dst_a]
    edges["feat"][:, 0] = rng.uniform(0.05, 3.0, edges.shape[0])
    edges["feat"][:, 1] = rng.uniform(-1.0, 1.0, edges.shape[0])
    nodes = np.empty((n, contract.NODE_FEATURES), np.float32)
    nodes[:, 0] = rng.uniform(-0.5, 0.5, n)
    nodes[:, 1] = rng.uniform(0.0, 1.0, n)
    nodes[:, 2] = rng.uniform(-1.0, 1.0, n)
    nodes[:, 3] = electric
    graph = CompactGraph(nodes, edges, float(np.float32(rng.uniform())))
    graph.validate()
    return graph


def reference_graph(rng: np.random.Generator) -> CompactGraph:
    """4 vehicles on 4 approaches, 2 electric; 4–6 conflicting pairs, i.e. 8–12 directed crossing edges."""
    electric = rng.permutation(np.array([0, 0, 1, 1]))
    return _graph(rng, np.arange(4), electric, int(rng.integers(4, 7)), same_lane=False)


def paper_graph(rng: np.random.Generator) -> CompactGraph:
    """16–24 vehicles on 8 approach lanes, half electric, ~150–250 edges (about 10 % of them same lane)."""
    n = int(rng.integers(16, 25))
    lanes = rng.integers(0, 8, n)
    electric = (rng.random(n) < 0.5).astype(np.int64)
    target_edges = int(rng.integers(150, 251))
    same_lane_edges = sum(int(c) * (int(c) - 1) // 2 for c in np.bincount(lanes))
    return _graph(rng, lanes, electric, max(target_edges - same_lane_edges, 0) // 2, same_lane=True)


def timing_ms(step: Callable[[], object], repeats: int, warmup: int = 3) -> tuple[float, float]:
    """(median, minimum) wall time of `step` in ms."""
    for _ in range(warmup):
        step()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times), 1e3 * min(times)


def sampled_updates(graphs: Sequence[CompactGraph], next_graphs: Sequence[CompactGraph], repeats: int,
                    learners: int) -> dict[str, tuple[float, float]]:
    """The training loop's update step (sample, pack, update) from a buffer of these transitions, per update."""
    buffer = ReplayBuffer(len(graphs))
    rng = np.random.default_rng(0)
    for state, following in zip(graphs, next_graphs, strict=True):
        following = CompactGraph(following.nodes, following.edges, state.omega)  # a transition keeps one ω
        buffer.add(state, rng.uniform(contract.A_MIN, contract.A_MAX, state.num_nodes).astype(np.float32),
                   np.array([0.5, -0.2, 0.0]), state.omega, following, False)
    size = len(graphs)
    config = TD3Config(batch_size=size)
    lone = FastTD3(config, seed=0)

    def per_update(update: Callable[[], object]) -> tuple[float, float]:
        median, fastest = timing_ms(lambda: (update(), update()), repeats)
        return median / 2, fastest / 2

    rows = {"sample + update, 1 learner": per_update(lambda: lone.update(buffer.sample(size, rng)))}
    if learners > 1:
        with ParallelLearners(FastTD3(config, seed=0), buffer, learners, torch.get_num_threads()) as parallel:
            rows[f"sample + update, {learners} learners"] = per_update(lambda: parallel.update(size, rng))
    return rows


def bench(name: str, graphs: Sequence[CompactGraph], next_graphs: Sequence[CompactGraph],
          repeats: int, learners: int) -> dict[str, tuple[float, ...]]:
    """The trainer's own update (`FastTD3.update`) on one fixed batch; the policy delay is steered by the counter."""
    agent = FastTD3(TD3Config(batch_size=len(graphs)), seed=0)
    rng = torch.Generator().manual_seed(0)
    states = pack(graphs)
    batch = Batch(states=states, actions=torch.rand(states.num_nodes, generator=rng) * 10 - 5,
                  rewards=torch.randn(len(graphs), generator=rng), next_states=pack(next_graphs),
                  terminals=torch.zeros(len(graphs)), omegas=states.omega[:, 0])

    def actor_forward() -> None:
        with torch.no_grad():
            agent.actor.forward_packed(batch.states)

    def update(with_actor: bool) -> Callable[[], None]:
        def step() -> None:
            agent.critic_updates = 1 if with_actor else 0  # the next update is the policy-delay one or not
            agent.update(batch)
        return step

    rows: dict[str, tuple[float, ...]] = {
        "pack (256 graphs)": timing_ms(lambda: pack(graphs), repeats),
        "actor forward (no grad)": timing_ms(actor_forward, repeats),
        "  TD target (actor' + critic' fwd)": timing_ms(lambda: agent.td_target(batch), repeats),
        "update, critic only": timing_ms(update(False), repeats),
        "update, critic + actor + polyak": timing_ms(update(True), repeats),
    }
    critic_only, with_actor = rows["update, critic only"], rows["update, critic + actor + polyak"]
    rows["  actor step + polyak (difference)"] = tuple(a - c for c, a in zip(critic_only, with_actor))
    delayed = tuple(0.5 * (c + a) for c, a in zip(critic_only, with_actor))
    rows["update, policy delay 2 (mean)"] = delayed
    rows["  + 2 × pack (s and s')"] = tuple(d + 2 * p for d, p in zip(delayed, rows["pack (256 graphs)"]))
    rows.update(sampled_updates(graphs, next_graphs, repeats, learners))
    print(f"{name}: V={states.num_nodes}, E={states.num_edges}, P={states.num_pairs} "
          f"({states.num_edges / max(len(graphs), 1):.1f} edges/graph)")
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--learners", type=int, default=2, help="data-parallel learners of the last row (1: none)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    results = {}
    for name, make in (("reference", reference_graph), ("paper", paper_graph)):
        graphs = [make(rng) for _ in range(args.batch)]
        next_graphs = [make(rng) for _ in range(args.batch)]
        results[name] = bench(name, graphs, next_graphs, args.repeats, args.learners)
    print(f"\nbatch {args.batch}, {args.threads} threads, {args.repeats} repeats: median (min) in ms")
    print(f"{'':34} {'reference':>17} {'paper':>17}")
    for row in results["reference"]:
        cells = " ".join(f"{results[name][row][0]:8.2f} ({results[name][row][1]:6.2f})" for name in results)
        print(f"{row:34} {cells}")
    totals = ["  + 2 × pack (s and s')", *(row for row in results["reference"] if row.startswith("sample + update"))]
    for name, rows in results.items():
        for total in totals:
            median, fastest = rows[total]
            print(f"{name}, {total.strip()}: {median:.1f} ms per update (min {fastest:.1f}) = "
                  f"{median / BUDGET_MS:.1f}× the {BUDGET_MS:.0f} ms budget; 300k updates ≈ "
                  f"{median * 300_000 / 3.6e6:.1f} h")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
