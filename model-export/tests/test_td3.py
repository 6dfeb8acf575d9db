"""TD3 and the replay buffer on synthetic graphs: the fast update equals the reference one; learning signal, target
networks, policy delay, ω bookkeeping, persistence and memory, for both."""

from __future__ import annotations

import copy
import math
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import torch

from model_export import contract
from model_export.env import scalarise
from model_export.graphs import EDGE_DTYPE, CompactGraph
from model_export.replay import ReplayBuffer
from model_export.td3 import TD3, TD3Config
from model_export.td3_fast import FastTD3
from tests.transitions import fill, grad_of, random_graph, small_config


def parameters(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


def same(a: list[torch.Tensor], b: list[torch.Tensor]) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


pytestmark = pytest.mark.usefixtures("one_torch_thread")

AGENTS = pytest.mark.parametrize("agent_type", [TD3, FastTD3], ids=["reference", "fast"])
"""For the tests of what the algorithm does: `td3.TD3` and the trainer's `td3_fast.FastTD3` alike."""


@pytest.fixture
def buffer() -> ReplayBuffer:
    buffer = ReplayBuffer(capacity=1000)
    fill(buffer, np.random.default_rng(5), 64)
    return buffer


@AGENTS
def test_critic_loss_falls_on_a_fixed_batch(buffer: ReplayBuffer, agent_type: type[TD3]) -> None:
    agent = agent_type(small_config(), seed=0)
    batch = buffer.batch(np.arange(64))
    losses = [agent.update(batch).critic_loss for _ in range(40)]
    assert np.mean(losses[-5:]) < 0.6 * np.mean(losses[:5]), losses  # halves in 40 steps at lr 3e-4


@AGENTS
def test_targets_follow_by_tau_and_only_on_delayed_updates(buffer: ReplayBuffer, agent_type: type[TD3]) -> None:
    tau = 0.005
    agent = agent_type(small_config(tau=tau, policy_delay=2), seed=1)
    batch = buffer.batch(np.arange(32))
    actor0, critic0 = parameters(agent.actor), parameters(agent.critic)
    actor_target0, critic_target0 = parameters(agent.actor_target), parameters(agent.critic_target)
    assert same(actor0, actor_target0) and same(critic0, critic_target0)  # targets start as copies

    first = agent.update(batch)  # critic only
    assert first.actor_loss is None
    assert not same(parameters(agent.critic), critic0)
    assert same(parameters(agent.actor), actor0)
    assert same(parameters(agent.actor_target), actor_target0)
    assert same(parameters(agent.critic_target), critic_target0)

    second = agent.update(batch)  # critic, actor, then targets
    assert second.actor_loss is not None
    assert not same(parameters(agent.actor), actor0)
    for online, old_target, new_target in ((agent.actor, actor_target0, agent.actor_target),
                                           (agent.critic, critic_target0, agent.critic_target)):
        for theta, old, new in zip(online.parameters(), old_target, new_target.parameters(), strict=True):
            expected = (1 - tau) * old + tau * theta.detach()
            torch.testing.assert_close(new.detach(), expected, rtol=0, atol=1e-6)  # f32 rounding of the lerp


@AGENTS
def test_policy_delay(buffer: ReplayBuffer, agent_type: type[TD3]) -> None:
    agent = agent_type(small_config(policy_delay=3), seed=2)
    batch = buffer.batch(np.arange(32))
    actor_changed = []
    for _ in range(9):
        before = parameters(agent.actor)
        info = agent.update(batch)
        actor_changed.append((info.actor_loss is not None, not same(before, parameters(agent.actor))))
    assert actor_changed == [(False, False), (False, False), (True, True)] * 3
    assert agent.critic_updates == 9


def test_flat_adam_and_clipping_are_torchs(buffer: ReplayBuffer) -> None:
    """The flat-buffer Adam step and norm clipping give the bits of torch.optim.Adam(fused=True) and
    clip_grad_norm_ on the module's own tensors (FlatParameters keeps the module's parameters as views)."""
    agent = FastTD3(small_config(), seed=3)
    twin = FastTD3(small_config(), seed=3)
    # The twin's critic trained by torch's own optimizer and clipping on separate tensors.
    reference = copy.deepcopy(twin.critic)
    optimizer = torch.optim.Adam(reference.parameters(), lr=agent.config.critic_lr, fused=True)
    batch = buffer.batch(np.arange(32))
    for step in range(4):
        target = agent.td_target(batch, torch.zeros(batch.next_states.num_nodes))
        q1, q2 = agent.critic(batch.states, batch.actions)
        agent.critic_gradients.zero()
        (1e3 * ((q1 - target).square().mean() + (q2 - target).square().mean())).backward()  # large: clips
        for theirs, ours in zip(reference.parameters(), agent.critic.parameters(), strict=True):
            theirs.grad = grad_of(ours).clone()
        norm_before = torch.linalg.vector_norm(agent.critic_gradients.gradient).item()
        assert norm_before > agent.config.critic_grad_norm
        agent.critic_gradients.clip_norm_(agent.config.critic_grad_norm)
        torch.nn.utils.clip_grad_norm_(reference.parameters(), agent.config.critic_grad_norm)
        for theirs, ours in zip(reference.parameters(), agent.critic.parameters(), strict=True):
            torch.testing.assert_close(ours.grad, theirs.grad, rtol=1e-5, atol=1e-6)  # norm summed in another order
            grad_of(theirs).copy_(grad_of(ours))  # the same gradient into both optimizers: the steps must be equal
        agent.critic_optimizer.step()
        optimizer.step()
        for theirs, ours in zip(reference.parameters(), agent.critic.parameters(), strict=True):
            assert torch.equal(ours.detach(), theirs.detach()), step
    assert float(torch.linalg.vector_norm(agent.critic_gradients.gradient)) == pytest.approx(
        agent.config.critic_grad_norm, rel=1e-5)


def flat_grad(module: torch.nn.Module) -> torch.Tensor:
    """A module's gradients end to end, in `parameters()` order (the layout of the fast path's flat buffers)."""
    return torch.cat([grad_of(p).reshape(-1) for p in module.parameters()])


@pytest.mark.parametrize("clip", [math.inf, 0.5], ids=["unclipped", "clipped"])
def test_the_fast_update_is_the_reference_update(buffer: ReplayBuffer, clip: float) -> None:
    """`FastTD3.update` chains its gradients by hand around the C++ trunk passes, on flat buffers with FlatAdam;
    `TD3.update` is the same algorithm through the modules, autograd and torch.optim. Built from one seed and
    fed the same batch (with a terminal and an empty next state) and noise, they act alike and give the same
    TD targets, losses, Q means, gradients (the critic's, and the actor's after the critic's step) and
    parameters after every update, critic-only and delayed: unclipped, where a wrong scale shows in the
    gradients, and with the critic's gradient clipped."""
    rng = np.random.default_rng(11)
    omega = float(np.float32(0.3))
    empty = CompactGraph(np.zeros((0, contract.NODE_FEATURES), np.float32), np.zeros(0, EDGE_DTYPE), omega)
    buffer.add(random_graph(rng, omega, nodes=3), np.full(3, 1.5, np.float32), np.array([0.5, -0.2, 0.0]), omega,
               empty, False)
    buffer.add(random_graph(rng, omega, nodes=2), np.full(2, -1.0, np.float32), np.array([0.1, -0.4, -10.0]), omega,
               random_graph(rng, omega), True)
    batch = buffer.batch(np.arange(len(buffer) - 20, len(buffer)))
    config = small_config(policy_delay=2, critic_grad_norm=clip)
    reference, fast = TD3(config, seed=4), FastTD3(config, seed=4)
    modules = ("actor", "critic", "actor_target", "critic_target")
    for name in modules:
        assert same(parameters(getattr(fast, name)), parameters(getattr(reference, name))), name
    state = random_graph(rng, omega, nodes=6)
    np.testing.assert_allclose(fast.act(state), reference.act(state), rtol=0, atol=1e-6)
    # The smoothing noise each draws from its own generator, seeded alike.
    torch.testing.assert_close(fast.td_target(batch), reference.td_target(batch), rtol=1e-5, atol=1e-6)
    noise = torch.randn(batch.next_states.num_nodes, generator=torch.Generator().manual_seed(2)) * 2.0
    assert float(noise.abs().max()) > config.noise_clip  # the clip is exercised

    for update in range(4):
        before = parameters(fast.actor) + parameters(fast.critic)
        got, expected = fast.update(batch, noise=noise), reference.update(batch, noise=noise)
        assert (got.actor_loss is None) == (expected.actor_loss is None) == (update % 2 == 0)
        for value, want in ((got.critic_loss, expected.critic_loss), (got.q_mean, expected.q_mean),
                            (got.target_mean, expected.target_mean),
                            (got.actor_loss or 0.0, expected.actor_loss or 0.0)):
            assert value == pytest.approx(want, rel=1e-5, abs=1e-7)
        # The gradients the optimizers stepped with (the critic's after clipping): the fast path's flat buffers,
        # the reference's `.grad`s (its actor step holds the critic fixed, so the critic's are the critic loss's).
        critic_gradient = flat_grad(reference.critic)
        norm = float(torch.linalg.vector_norm(critic_gradient))
        assert norm == pytest.approx(clip, rel=1e-5) if math.isfinite(clip) else norm > 1e-2
        torch.testing.assert_close(fast.critic_gradients.gradient, critic_gradient, rtol=1e-4, atol=1e-6)
        if expected.actor_loss is not None:
            actor_gradient = flat_grad(reference.actor)
            assert float(actor_gradient.abs().max()) > 1e-3  # a gradient to compare, not zeros
            torch.testing.assert_close(fast.actor_gradients.gradient, actor_gradient, rtol=1e-4, atol=1e-6)
        step = max(float((b - a).abs().max()) for a, b in zip(before, parameters(fast.actor) + parameters(fast.critic)))
        assert step > 1e-4  # Adam moves a parameter by up to lr = 3e-4 per step
        # Within a thirtieth of a step: Adam turns the rounding of a gradient near its ε (1e-8) into up to ~1e-5.
        for name in modules:
            for ours, theirs in zip(getattr(fast, name).parameters(), getattr(reference, name).parameters(),
                                    strict=True):
                torch.testing.assert_close(ours, theirs, rtol=0, atol=1e-5, msg=f"{name} after update {update}")
    assert fast.critic_updates == reference.critic_updates == 4


def test_rewards_are_scalarised_with_the_stored_omega() -> None:
    rng = np.random.default_rng(3)
    buffer = ReplayBuffer(capacity=100)
    fill(buffer, rng, 40, episode_length=5)
    batch = buffer.batch(np.arange(40))
    omegas = np.array([buffer.omega(i) for i in range(40)])
    vectors = np.stack([buffer.reward_vector(i) for i in range(40)])
    by_hand = omegas * vectors[:, 0] + (1 - omegas) * vectors[:, 1] + vectors[:, 2]
    np.testing.assert_allclose(batch.rewards.numpy(), by_hand, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose([scalarise(v, w) for v, w in zip(vectors, omegas)], by_hand, rtol=1e-12)
    # The same ω conditions s and s' of every transition (the networks read it from the packed graphs).
    np.testing.assert_array_equal(batch.states.omega[:, 0].numpy(), omegas.astype(np.float32))
    np.testing.assert_array_equal(batch.next_states.omega[:, 0].numpy(), omegas.astype(np.float32))
    # Eight episodes, eight ω: the check above is not satisfied by a constant ω.
    assert len(set(omegas.tolist())) == 8


def test_add_rejects_an_omega_other_than_the_graphs() -> None:
    rng = np.random.default_rng(4)
    buffer = ReplayBuffer(capacity=10)
    state, next_state = random_graph(rng, 0.25), random_graph(rng, 0.25)
    other = random_graph(rng, 0.75)
    actions = np.zeros(state.num_nodes, np.float32)
    reward = np.array([1.0, -0.5, 0.0])
    with pytest.raises(ValueError, match="omega mismatch"):
        buffer.add(state, actions, reward, 0.75, next_state, False)  # reward ω ≠ graphs' ω
    with pytest.raises(ValueError, match="omega mismatch"):
        buffer.add(state, actions, reward, 0.25, other, False)  # s' conditioned on another ω
    with pytest.raises(ValueError, match="actions"):
        buffer.add(state, actions[:-1], reward, 0.25, next_state, False)
    with pytest.raises(ValueError, match="no vehicles"):
        empty = CompactGraph(np.zeros((0, 4), np.float32), np.zeros(0, EDGE_DTYPE), 0.25)
        buffer.add(empty, np.zeros(0, np.float32), reward, 0.25, next_state, False)
    assert len(buffer) == 0


@AGENTS
def test_target_bootstraps_only_from_nonterminal_nonempty_next_states(agent_type: type[TD3]) -> None:
    rng = np.random.default_rng(6)
    buffer = ReplayBuffer(capacity=10)
    empty = CompactGraph(np.zeros((0, 4), np.float32), np.zeros(0, EDGE_DTYPE), 0.5)
    cases = [(random_graph(rng, 0.5, nodes=4), False),  # truncated or ongoing: bootstraps
             (random_graph(rng, 0.5, nodes=4), True),  # terminated: no bootstrap
             (empty, False)]  # nobody left: V = 0
    for next_state, terminal in cases:
        state = random_graph(rng, 0.5, nodes=3)
        buffer.add(state, np.ones(3, np.float32), np.array([0.5, -0.2, 0.0]), 0.5, next_state, terminal)
    agent = agent_type(small_config(), seed=7)
    batch = buffer.batch([0, 1, 2])
    target = agent.td_target(batch)
    assert float(target[0]) != pytest.approx(float(batch.rewards[0]), abs=1e-6)
    assert float(target[1]) == pytest.approx(float(batch.rewards[1]), abs=1e-7)
    assert float(target[2]) == pytest.approx(float(batch.rewards[2]), abs=1e-7)


def test_replay_is_fifo() -> None:
    rng = np.random.default_rng(8)
    buffer = ReplayBuffer(capacity=5)
    fill(buffer, rng, 7, episode_length=7)
    assert len(buffer) == 5 and buffer.added == 7
    # Slots 0 and 1 now hold transitions 5 and 6: their s is s' of the transition before them.
    assert buffer._states[0] is buffer._next_states[4]
    assert buffer._states[1] is buffer._next_states[0]


def test_next_state_vehicles_counts_what_gather_gives(buffer: ReplayBuffer, tmp_path: Path) -> None:
    """The count kept per slot is what gathering gives, after a wrap-around and after a save and load too."""
    slots = np.array([3, 3, 0, 63, 17])
    assert buffer.next_state_vehicles(slots) == buffer.gather(slots).next_states.nodes.shape[0]
    wrapped = ReplayBuffer(capacity=20)
    fill(wrapped, np.random.default_rng(3), 47)
    wrapped.save(tmp_path / "wrapped.npz")
    for replay in (wrapped, ReplayBuffer.load(tmp_path / "wrapped.npz")):
        every = np.arange(20)
        assert replay.next_state_vehicles(every) == replay.gather(every).next_states.nodes.shape[0]
    assert buffer.next_state_vehicles(np.array([], np.int64)) == 0
    with pytest.raises(IndexError, match="slot 64 holds no transition"):
        buffer.next_state_vehicles(np.array([1, 64]))


def test_a_minibatch_sized_by_vehicles_is_the_shortest_prefix_reaching_them(buffer: ReplayBuffer,
                                                                           tmp_path: Path) -> None:
    """`draw_by_vehicles(V)` takes V uniform draws (as `draw(V)` would, so the generator moves alike) and keeps
    the shortest prefix whose states hold at least V vehicles; the same after a save and load."""
    for vehicles in (1, 7, 40, 200):
        slots = buffer.draw_by_vehicles(vehicles, np.random.default_rng(vehicles))
        candidates = buffer.draw(vehicles, np.random.default_rng(vehicles))
        assert np.array_equal(slots, candidates[: len(slots)])
        counts = buffer.gather(slots).states.node_counts
        assert counts.sum() >= vehicles and counts[:-1].sum() < vehicles
    buffer.save(tmp_path / "replay.npz")
    loaded = ReplayBuffer.load(tmp_path / "replay.npz")
    assert np.array_equal(loaded.draw_by_vehicles(50, np.random.default_rng(2)),
                          buffer.draw_by_vehicles(50, np.random.default_rng(2)))
    with pytest.raises(ValueError, match="vehicles must be positive"):
        buffer.draw_by_vehicles(0, np.random.default_rng(0))


def test_replay_save_load_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(9)
    buffer = ReplayBuffer(capacity=50)
    fill(buffer, rng, 73)  # wrapped around: the write position is mid-buffer
    path = tmp_path / "replay.npz"
    buffer.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["replay.npz"]  # no temp file left
    loaded = ReplayBuffer.load(path)
    assert (len(loaded), loaded.added, loaded._position) == (len(buffer), buffer.added, buffer._position)
    a, b = buffer.sample(16, np.random.default_rng(1)), loaded.sample(16, np.random.default_rng(1))
    for name in ("actions", "rewards", "terminals", "omegas"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    for field in ("nodes", "edge_src", "edge_dst", "edge_rel", "edge_feat", "omega", "graph_index"):
        assert torch.equal(getattr(a.states, field), getattr(b.states, field)), field
        assert torch.equal(getattr(a.next_states, field), getattr(b.next_states, field)), field
    # Shared graphs stay shared (the file holds each observation once).
    shared = sum(buffer._states[i] is buffer._next_states[i - 1] for i in range(1, 50))
    assert shared > 30
    assert sum(loaded._states[i] is loaded._next_states[i - 1] for i in range(1, 50)) == shared
    # Adding continues at the same place after loading.
    fill(loaded, np.random.default_rng(10), 1)
    assert loaded._position == (buffer._position + 1) % 50


def test_replay_memory_fits_300k_paper_transitions() -> None:
    """~20 vehicles and ~200 edges per observation: 300 000 transitions must stay near 1 GB."""
    rng = np.random.default_rng(11)
    omega = 0.3
    graphs = [random_graph(rng, omega, nodes=20, edges=200) for _ in range(2001)]
    actions = [np.zeros(20, np.float32) for _ in range(2000)]
    reward = np.array([0.5, -0.5, 0.0])
    tracemalloc.start()
    buffer = ReplayBuffer(capacity=2000)
    before = tracemalloc.get_traced_memory()[0]
    for t in range(2000):
        buffer.add(graphs[t], actions[t], reward, omega, graphs[t + 1], False)
    after = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    # Graphs were allocated before tracing: what add() costs per transition is small, no copies of graphs.
    assert (after - before) / 2000 < 200
    per_transition = buffer.nbytes() / 2000
    graph_bytes = graphs[0].nodes.nbytes + graphs[0].edges.nbytes
    assert per_transition < graph_bytes + 200  # each graph counted once, not twice
    assert 300_000 * (per_transition + 400) < 1.1e9  # + object overhead of a graph and its two arrays


@AGENTS
def test_exploration_stays_in_bounds_and_is_centred_on_the_policy(agent_type: type[TD3]) -> None:
    rng = np.random.default_rng(12)
    agent = agent_type(small_config(), seed=3)
    state = random_graph(rng, 0.6, nodes=6)
    greedy = agent.act(state)
    noisy = np.stack([agent.act(state, rng) for _ in range(400)])
    assert noisy.shape == (400, 6) and noisy.dtype == np.float32
    assert noisy.min() >= contract.A_MIN and noisy.max() <= contract.A_MAX
    unclipped = np.abs(greedy) < 3.0  # far from the bounds, clipping does not bias the mean
    np.testing.assert_allclose(noisy.mean(0)[unclipped], greedy[unclipped], atol=0.1)
    assert noisy.std(0)[unclipped] == pytest.approx(0.5, rel=0.15)


@AGENTS
def test_state_dict_round_trip_gives_identical_updates(buffer: ReplayBuffer, agent_type: type[TD3]) -> None:
    a = agent_type(small_config(), seed=4)
    batch = buffer.batch(np.arange(32))
    for _ in range(3):
        a.update(batch)
    b = agent_type(small_config(), seed=99)
    b.load_state_dict(a.state_dict())
    if isinstance(a, FastTD3) and isinstance(b, FastTD3):
        # Loading copied into the flat buffers (td3_fast.FlatParameters): the modules still read them.
        assert torch.equal(b.critic_parameters.buffer, a.critic_parameters.buffer)
        assert b.critic_optimizer.steps.item() == a.critic_optimizer.steps.item() == 3
    for _ in range(3):
        assert a.update(batch) == b.update(batch)
    for module in ("actor", "critic", "actor_target", "critic_target"):
        assert same(parameters(getattr(b, module)), parameters(getattr(a, module))), module
    if isinstance(a, FastTD3):
        state = a.state_dict()
        state["critic_optimizer"]["exp_avg"] = state["critic_optimizer"]["exp_avg"][:-1]
        with pytest.raises(ValueError, match="optimizer state exp_avg: expected shape"):
            b.load_state_dict(state)
    with pytest.raises(ValueError, match="checkpoint was made with"):
        agent_type(TD3Config(batch_size=64), seed=0).load_state_dict(a.state_dict())
