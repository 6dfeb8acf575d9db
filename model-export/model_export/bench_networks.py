"""Timings of the packed training pass on 2 CPU threads: is a TD3 update fast enough for the training budget?

    python -m model_export.bench_networks [--batch 256] [--repeats 30] [--threads 2]

300k TD3 updates in about an hour means ≈ 10 ms per update. Two graph sizes, batch 256 each:
- reference: the authors' scenario (4 vehicles, one per approach, 8–12 directed edges, mostly crossing);
- paper: ~20 vehicles, ~150–250 edges (a busy junction: crossing pairs both ways, same-lane leader → follower).
Every row is the median over repeats, after warm-up, with the fastest repeat beside it: on a shared machine the
median absorbs other processes' load (2 threads suffer most: each parallel op waits for its slower thread),
the minimum is closer to what a quiet machine gives.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

from model_export import contract
from model_export.graphs import EDGE_DTYPE, CompactGraph, PackedBatch, pack
from model_export.networks import Actor, TwinCritic

# TD3 constants of the reference implementation (shared/reference-implementation.md, section 12.1).
GAMMA = 0.99
TAU = 0.005
POLICY_NOISE = 0.2
NOISE_CLIP = 0.5
LEARNING_RATE = 3e-4
BUDGET_MS = 10.0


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
                    src.append(i), dst.append(j), rel.append(0)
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


class Td3:
    """Just enough TD3 to time one update the way training will run it."""

    def __init__(self) -> None:
        self.actor = Actor()
        self.critic = TwinCritic()
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optimiser = torch.optim.Adam(self.actor.parameters(), lr=LEARNING_RATE)
        self.critic_optimiser = torch.optim.Adam(self.critic.parameters(), lr=LEARNING_RATE)
        self.actor_parameters = list(self.actor.parameters())

    def target(self, next_batch: PackedBatch, reward: torch.Tensor, not_done: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            next_action = self.actor_target.forward_packed(next_batch)
            noise = (torch.randn_like(next_action) * POLICY_NOISE).clamp(-NOISE_CLIP, NOISE_CLIP)
            next_action = (next_action + noise).clamp(self.actor.a_min, self.actor.a_max)
            q1, q2 = self.critic_target(next_batch, next_action)
            return reward + not_done * GAMMA * torch.minimum(q1, q2)

    def critic_step(self, batch: PackedBatch, action: torch.Tensor, y: torch.Tensor) -> None:
        q1, q2 = self.critic(batch, action)
        loss = torch.nn.functional.mse_loss(q1, y) + torch.nn.functional.mse_loss(q2, y)
        self.critic_optimiser.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_optimiser.step()

    def actor_step(self, batch: PackedBatch) -> None:
        loss = -self.critic.q1(batch, self.actor.forward_packed(batch)).mean()
        # autograd.grad on the actor's parameters only: the backward still runs through Q1 to the actions but
        # skips Q1's weight gradients, which the actor update would throw away.
        grads = torch.autograd.grad(loss, self.actor_parameters)
        for parameter, grad in zip(self.actor_parameters, grads):
            parameter.grad = grad
        self.actor_optimiser.step()

    def polyak(self) -> None:
        with torch.no_grad():
            for net, target in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
                torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), TAU)


def bench(name: str, graphs: Sequence[CompactGraph], next_graphs: Sequence[CompactGraph],
          repeats: int) -> dict[str, tuple[float, float]]:
    torch.manual_seed(0)
    td3 = Td3()
    batch, next_batch = pack(graphs), pack(next_graphs)
    rng = torch.Generator().manual_seed(0)
    action = (torch.rand(batch.num_nodes, generator=rng) * 10 - 5)
    reward = torch.randn(batch.num_graphs, generator=rng)
    not_done = torch.ones(batch.num_graphs)
    y = td3.target(next_batch, reward, not_done)

    def critic_forward_backward() -> None:
        q1, q2 = td3.critic(batch, action)
        (q1.square().mean() + q2.square().mean()).backward()

    def actor_forward() -> None:
        with torch.no_grad():
            td3.actor.forward_packed(batch)

    def update(with_actor: bool) -> Callable[[], None]:
        def step() -> None:
            target = td3.target(next_batch, reward, not_done)
            td3.critic_step(batch, action, target)
            if with_actor:
                td3.actor_step(batch)
                td3.polyak()
        return step

    rows = {
        "pack (256 graphs)": timing_ms(lambda: pack(graphs), repeats),
        "actor forward (no grad)": timing_ms(actor_forward, repeats),
        "critic forward+backward": timing_ms(critic_forward_backward, repeats),
        "  target (actor'+critic' fwd)": timing_ms(lambda: td3.target(next_batch, reward, not_done), repeats),
        "  critic step (fwd+bwd+Adam)": timing_ms(lambda: td3.critic_step(batch, action, y), repeats),
        "  actor step (fwd+Q1 bwd+Adam)": timing_ms(lambda: td3.actor_step(batch), repeats),
        "  polyak (both targets)": timing_ms(td3.polyak, repeats),
        "update, critic only": timing_ms(update(False), repeats),
        "update, critic + actor + polyak": timing_ms(update(True), repeats),
    }
    delayed = tuple(0.5 * (c + a) for c, a in zip(rows["update, critic only"], rows["update, critic + actor + polyak"]))
    rows["update, policy delay 2 (mean)"] = delayed
    rows["  + 2 × pack (s and s')"] = tuple(d + 2 * p for d, p in zip(delayed, rows["pack (256 graphs)"]))
    sizes = (f"{name}: V={batch.num_nodes}, E={batch.num_edges}, P={batch.num_pairs} "
             f"({batch.num_edges / max(len(graphs), 1):.1f} edges/graph)")
    print(sizes)
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    results = {}
    for name, make in (("reference", reference_graph), ("paper", paper_graph)):
        graphs = [make(rng) for _ in range(args.batch)]
        next_graphs = [make(rng) for _ in range(args.batch)]
        results[name] = bench(name, graphs, next_graphs, args.repeats)
    print(f"\nbatch {args.batch}, {args.threads} threads, {args.repeats} repeats: median (min) in ms")
    print(f"{'':34} {'reference':>17} {'paper':>17}")
    for row in results["reference"]:
        cells = " ".join(f"{results[name][row][0]:8.2f} ({results[name][row][1]:6.2f})" for name in results)
        print(f"{row:34} {cells}")
    total = "  + 2 × pack (s and s')"
    for name, rows in results.items():
        median, fastest = rows[total]
        print(f"{name}: {median:.1f} ms per update (min {fastest:.1f}) = {median / BUDGET_MS:.1f}× the "
              f"{BUDGET_MS:.0f} ms budget; 300k updates ≈ {median * 300_000 / 3.6e6:.1f} h")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
