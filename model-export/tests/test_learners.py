"""Data-parallel learners (model_export.learners): the same update as one learner, in step, failures reported."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model_export.learners import LearnerError, ParallelLearners, split_minibatch
from model_export.replay import ReplayBuffer
from model_export.td3_fast import FastTD3
from tests.transitions import fill, small_config

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture
def buffer() -> ReplayBuffer:
    buffer = ReplayBuffer(2000)
    fill(buffer, np.random.default_rng(5), 400)
    return buffer


@pytest.mark.parametrize("lead_share", [None, 0.3])
def test_two_learners_give_one_learners_update(buffer: ReplayBuffer, lead_share: float | None) -> None:
    """Same minibatches, same noise, gradients summed across processes: equal up to float rounding, for the
    critic-only and the delayed actor updates alike, for equal and unequal shares, and the learners stay
    bit-identical to each other."""
    config = small_config()
    lone, shared = FastTD3(config, seed=11), FastTD3(config, seed=11)
    lone_rng, shared_rng = np.random.default_rng(3), np.random.default_rng(3)
    with ParallelLearners(shared, buffer, learners=2, lead_share=lead_share) as learners:
        for _ in range(4):
            expected = lone.update(buffer.sample(config.batch_size, lone_rng))
            got = learners.update(config.batch_size, shared_rng)
            assert got.critic_loss == pytest.approx(expected.critic_loss, rel=1e-5)
            # The gradients themselves (Adam would hide a gradient off by a constant factor in the parameters).
            torch.testing.assert_close(shared.critic_gradients.buffer, lone.critic_gradients.buffer,
                                       rtol=1e-4, atol=1e-7)
            torch.testing.assert_close(shared.actor_gradients.buffer, lone.actor_gradients.buffer,
                                       rtol=1e-4, atol=1e-7)
            assert (got.actor_loss is None) == (expected.actor_loss is None)
            if expected.actor_loss is not None:
                assert got.actor_loss == pytest.approx(expected.actor_loss, rel=1e-5, abs=1e-7)
        learners.check_in_step()
    for module in ("actor", "critic", "actor_target", "critic_target"):
        for a, b in zip(getattr(lone, module).parameters(), getattr(shared, module).parameters(), strict=True):
            torch.testing.assert_close(b, a, rtol=0, atol=1e-5)
    assert shared.critic_updates == lone.critic_updates == 4
    # The minibatch draws and the smoothing noise came from the same generators in the same order.
    assert shared_rng.integers(1 << 30) == lone_rng.integers(1 << 30)
    assert torch.equal(shared.noise_generator.get_state(), lone.noise_generator.get_state())


def test_two_learners_share_a_minibatch_sized_by_vehicles(buffer: ReplayBuffer) -> None:
    """With `vehicles`, the learners split the minibatch `draw_by_vehicles` gives, and update as one learner
    would on it."""
    config = small_config()
    lone, shared = FastTD3(config, seed=4), FastTD3(config, seed=4)
    lone_rng, shared_rng = np.random.default_rng(8), np.random.default_rng(8)
    with ParallelLearners(shared, buffer, learners=2) as learners:
        for _ in range(2):
            expected = lone.update(buffer.batch(buffer.draw_by_vehicles(60, lone_rng)))
            got = learners.update_by_vehicles(60, shared_rng)
            assert got.critic_loss == pytest.approx(expected.critic_loss, rel=1e-5)
    assert shared_rng.integers(1 << 30) == lone_rng.integers(1 << 30)


def test_an_odd_minibatch_splits_and_a_too_small_one_is_refused(buffer: ReplayBuffer) -> None:
    config = small_config()
    lone, shared = FastTD3(config, seed=2), FastTD3(config, seed=2)
    with ParallelLearners(shared, buffer, learners=2) as learners:
        assert [len(s) for s in learners.shares(np.arange(3))] == [2, 1]
        expected = lone.update(buffer.sample(3, np.random.default_rng(0)))
        got = learners.update(3, np.random.default_rng(0))
        assert got.critic_loss == pytest.approx(expected.critic_loss, rel=1e-5)
        with pytest.raises(ValueError, match="smaller than the number of learners"):
            learners.update(1, np.random.default_rng(0))


def test_minibatch_shares() -> None:
    slots = np.arange(10)
    assert [s.tolist() for s in split_minibatch(slots, 2)] == [[0, 1, 2, 3, 4], [5, 6, 7, 8, 9]]
    assert [len(s) for s in split_minibatch(slots, 2, 0.3)] == [3, 7]
    assert [len(s) for s in split_minibatch(slots, 3, 0.4)] == [4, 3, 3]
    # Every learner keeps at least one graph, whatever the share.
    assert [len(s) for s in split_minibatch(slots, 3, 0.01)] == [1, 5, 4]
    assert [len(s) for s in split_minibatch(slots, 3, 0.99)] == [8, 1, 1]
    assert np.array_equal(np.concatenate(split_minibatch(slots, 3, 0.4)), slots)
    with pytest.raises(ValueError, match="lead_share must be a fraction strictly between 0 and 1"):
        ParallelLearners(FastTD3(small_config()), ReplayBuffer(10), learners=2, lead_share=1.0)


def test_a_prefetched_minibatch_is_the_buffer_as_it_was(buffer: ReplayBuffer) -> None:
    """prefetch hands out the minibatch before the step's transition is stored: the update is the lone learner's
    on the buffer as it was, even where the new transition overwrites a drawn slot; misuse is refused."""
    small = ReplayBuffer(40)
    fill(small, np.random.default_rng(6), 40)  # full: the next add overwrites slot 0
    config = small_config()
    lone, shared = FastTD3(config, seed=12), FastTD3(config, seed=12)
    lone_rng, shared_rng = np.random.default_rng(9), np.random.default_rng(9)
    slots = small.draw(config.batch_size, np.random.default_rng(9))
    assert 0 in split_minibatch(slots, 2, 0.6)[0]  # the overwritten slot is in this process's own share
    expected = lone.update(small.gather(slots).to_batch())
    lone_rng.integers(0, len(small), size=config.batch_size)
    with ParallelLearners(shared, small, learners=2, lead_share=0.6) as learners:
        prefetched = learners.prefetch(config.batch_size, shared_rng)
        with pytest.raises(RuntimeError, match="before the previous minibatch's update was completed"):
            learners.prefetch(config.batch_size, shared_rng)
        with pytest.raises(RuntimeError, match="between prefetch and complete"):
            learners.check_in_step()
        fill(learners, np.random.default_rng(7), 1)  # stored as the trainer stores: buffer and mirror
        got = learners.complete(prefetched)
        assert got.critic_loss == pytest.approx(expected.critic_loss, rel=1e-5)
        torch.testing.assert_close(shared.critic_gradients.buffer, lone.critic_gradients.buffer, rtol=1e-4, atol=1e-7)
        with pytest.raises(RuntimeError, match="the minibatch of the last prefetch, once"):
            learners.complete(prefetched)
        learners.check_in_step()
    assert shared_rng.integers(1 << 30) == lone_rng.integers(1 << 30)


def test_the_mirrors_follow_every_add_and_a_stray_one_is_detected() -> None:
    """The other learners gather their shares from mirrors of the buffer: transitions stored with `add` (here
    wrapping a small buffer around, so slots are overwritten) keep the updates equal to a lone learner's on the
    buffer itself; one stored past `add` is reported."""
    small = ReplayBuffer(40)
    fill(small, np.random.default_rng(1), 25)  # reaches the mirror as a file
    config = small_config()
    lone, shared = FastTD3(config, seed=13), FastTD3(config, seed=13)
    lone_rng, shared_rng = np.random.default_rng(2), np.random.default_rng(2)
    with ParallelLearners(shared, small, learners=2, lead_share=0.4) as learners:
        for round_ in range(3):
            fill(learners, np.random.default_rng(10 + round_), 12)
            expected = lone.update(small.sample(config.batch_size, lone_rng))
            got = learners.update(config.batch_size, shared_rng)
            assert got.critic_loss == pytest.approx(expected.critic_loss, rel=1e-5)
            torch.testing.assert_close(shared.critic_gradients.buffer, lone.critic_gradients.buffer,
                                       rtol=1e-4, atol=1e-7)
        assert small.added == 25 + 36 and len(small) == 40
        learners.check_in_step()
        fill(small, np.random.default_rng(20), 1)
        with pytest.raises(LearnerError, match="stored past `add`"):
            learners.check_in_step()


def test_a_learner_out_of_step_is_detected(buffer: ReplayBuffer) -> None:
    agent = FastTD3(small_config(), seed=4)
    with ParallelLearners(agent, buffer, learners=2) as learners:
        learners.check_in_step()
        with torch.no_grad():
            next(agent.actor.parameters()).add_(1e-3)
        with pytest.raises(LearnerError, match="differ"):
            learners.check_in_step()


def test_a_learner_that_dies_is_reported_not_waited_for(buffer: ReplayBuffer) -> None:
    with ParallelLearners(FastTD3(small_config(), seed=4), buffer, learners=2) as learners:
        worker = learners._processes[0]
        worker.kill()
        worker.join(10)
        with pytest.raises(LearnerError, match=r"learner 1 (has gone|exited with code -9)"):
            learners.update(32, np.random.default_rng(0))


def test_one_learner_is_not_a_parallel_setup() -> None:
    with pytest.raises(ValueError, match="at least 2"):
        ParallelLearners(FastTD3(small_config()), ReplayBuffer(10), learners=1)
