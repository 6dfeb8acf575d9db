"""The registered environment through `gymnasium.make` and `mo_gymnasium.make`, MO-Gymnasium's wrappers, the
flattened observation and `render_mode="human"` (sumo-gui), against the real debug `sim-harness serve`."""

from __future__ import annotations

import os
import shutil
import subprocess
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

import gymnasium
import mo_gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from mo_gymnasium.wrappers import LinearReward, MORecordEpisodeStatistics

import model_export
from model_export import contract
from model_export.env import ENV_ID, REWARD_NAMES, FlattenGraphObservation, IntersectionEnv, scalarise, to_graph
from model_export.networks import Actor
from model_export.serve_client import repo_root

HARNESS = repo_root() / "target" / "debug" / "sim-harness"
needs_harness = pytest.mark.skipif(not HARNESS.is_file(),
                                   reason=f"{HARNESS} is not built (`cargo build -p sim-harness`)")
# The two check_env warnings the design accepts (env.py's docstring).
EXPECTED_WARNINGS = ("normalized space", "reward returned by `step()` must be a float")
SHORT: dict[str, Any] = {"scenario": "reference", "duration_s": 3.0, "shield": True, "harness": HARNESS,
                         "timeout_s": 60.0}


def vector(reward: object) -> np.ndarray:
    """A step's reward, which Gymnasium's types call a float: here the objectives' vector."""
    assert isinstance(reward, np.ndarray), type(reward)
    return reward


def unexpected(caught: list[warnings.WarningMessage]) -> list[str]:
    return [str(w.message) for w in caught if not any(e in str(w.message) for e in EXPECTED_WARNINGS)]


def test_importing_the_package_registers_the_id() -> None:
    spec = gymnasium.spec(ENV_ID)
    assert spec.entry_point == "model_export.env:IntersectionEnv" and spec.max_episode_steps is None
    model_export.register_envs()  # idempotent: a second registration would warn of an override
    assert gymnasium.spec(ENV_ID) is spec
    assert ENV_ID in gymnasium.registry


@needs_harness
def test_gymnasium_make_builds_the_env_with_its_arguments() -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gymnasium.make(ENV_ID, **SHORT)
        try:
            base = env.unwrapped
            assert isinstance(base, IntersectionEnv)
            assert (base.scenario, base.duration_s, base.shield, base.render_mode) == ("reference", 3.0, True, None)
            obs, info = env.reset(seed=3)
            assert obs in env.observation_space and info["sumo_seed"] == 3
            steps, done = 0, False
            while not done:
                obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
                assert vector(reward).shape == (3,) and reward in base.reward_space
                steps, done = steps + 1, terminated or truncated
            assert steps <= 29  # 3 s of 0.1 s steps, the first run by Reset; a crash ends it sooner
        finally:
            env.close()
    assert not unexpected(caught), unexpected(caught)
    # The made env passes Gymnasium's own checker (on the env itself, as check_env asks).
    env = gymnasium.make(ENV_ID, **SHORT)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped, skip_render_check=True)
        assert not unexpected(caught), unexpected(caught)
    finally:
        env.close()


@needs_harness
def test_mo_gymnasium_make_and_its_wrappers() -> None:
    """MO-Gymnasium's view: a `reward_space` of 3 objectives, `LinearReward` giving the paper's `R_ω` for the
    weights `[ω, 1 − ω, 1]`, and `MORecordEpisodeStatistics` summing the vector per objective."""
    omega = 0.25
    base_env = mo_gymnasium.make(ENV_ID, omega=omega, **SHORT)
    try:
        unwrapped = cast(IntersectionEnv, base_env.unwrapped)
        assert unwrapped.reward_space.shape == (len(REWARD_NAMES),) == (unwrapped.reward_dim,)
        stats = MORecordEpisodeStatistics(base_env, gamma=0.9)
        env = LinearReward(stats, weight=np.array([omega, 1.0 - omega, 1.0]))
        _, info = env.reset(seed=5)
        assert info["omega"] == pytest.approx(omega)
        vectors: list[np.ndarray] = []
        done = False
        while not done:
            _, scalar, terminated, truncated, info = env.step(np.full(contract.N_MAX, 1.0, np.float32))
            vectors.append(info["vector_reward"])
            assert isinstance(scalar, float | np.floating)
            assert scalar == pytest.approx(scalarise(info["vector_reward"], omega), rel=1e-12, abs=1e-12)
            done = terminated or truncated
        episode = info["episode"]
        assert int(episode["l"]) == len(vectors)
        # The wrapper accumulates in float32.
        np.testing.assert_allclose(episode["r"], np.sum(vectors, axis=0), rtol=1e-5, atol=1e-4)
        discounted = np.sum([0.9**t * v for t, v in enumerate(vectors)], axis=0)
        np.testing.assert_allclose(episode["dr"], discounted, rtol=1e-5, atol=1e-4)
        assert np.any(np.sum(vectors, axis=0) != 0.0)
    finally:
        base_env.close()


@pytest.fixture
def base() -> Iterator[IntersectionEnv]:
    env = IntersectionEnv(**SHORT)
    yield env
    env.close()


@needs_harness
@pytest.mark.parametrize("edges", [True, False])
def test_flattened_observation_is_the_contracts_dense_input(base: IntersectionEnv, edges: bool) -> None:
    flat_env = FlattenGraphObservation(base, edges=edges)
    size = contract.N_MAX * contract.NODE_FEATURES + contract.N_MAX + 1
    if edges:
        size += contract.RELATIONS * contract.N_MAX**2 + contract.N_MAX**2 * contract.EDGE_FEATURES
    assert flat_env.observation_space.shape == (size,) == ((10_401,) if edges else (161,))
    raw, _ = base.reset(seed=2)
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    actor = Actor().eval()
    seen_edges = 0
    for _ in range(25):
        flat = flat_env.observation(raw)
        assert flat.dtype == np.float32 and flat in flat_env.observation_space
        dense = to_graph(raw).to_dense()
        parts = flat_env.unflatten(flat)
        assert list(parts) == list(FlattenGraphObservation.part_names(edges))
        for name, array in parts.items():
            np.testing.assert_array_equal(array, dense[name], err_msg=name)
        assert int(parts["node_mask"].sum()) == to_graph(raw).num_nodes
        seen_edges += to_graph(raw).num_edges
        raw, _, terminated, truncated, _ = base.step(rng.uniform(-3, 3, contract.N_MAX).astype(np.float32))
        if terminated or truncated:
            break
    if edges:
        # The actor reads the unflattened vector as it reads the graph's own dense tensors.
        parts = flat_env.unflatten(flat_env.observation(raw))
        dense = to_graph(raw).to_dense()
        with torch.no_grad():
            from_flat = actor(*(torch.from_numpy(parts[n]) for n in contract.INPUT_NAMES))
            from_graph = actor(*(torch.from_numpy(dense[n]) for n in contract.INPUT_NAMES))
        assert torch.equal(from_flat, from_graph)
        assert seen_edges > 0, "no edges seen: the edge part went untested"
    # The wrapper's own reset and step give vectors of its space.
    obs, _ = flat_env.reset(seed=4)
    assert obs in flat_env.observation_space
    obs, reward, *_ = flat_env.step(flat_env.action_space.sample())
    assert obs in flat_env.observation_space and vector(reward).shape == (3,)
    with pytest.raises(ValueError, match="expected shape"):
        flat_env.unflatten(obs[:-1])


def test_render_modes_are_checked_before_a_server_starts() -> None:
    with pytest.raises(ValueError, match="render_mode 'rgb_array'"):
        IntersectionEnv(render_mode="rgb_array", harness=HARNESS)
    with pytest.raises(ValueError, match="TraCI only"):
        IntersectionEnv(render_mode="human", sumo="libsumo", harness=HARNESS)
    assert IntersectionEnv.metadata["render_modes"] == ["human"]


@pytest.fixture
def display() -> Iterator[None]:
    """A display for sumo-gui: `$DISPLAY` when set, else a private Xvfb for the test."""
    if os.environ.get("DISPLAY"):
        yield
        return
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        pytest.skip("no display and no Xvfb: sumo-gui cannot start")
    server = subprocess.Popen([xvfb, ":97", "-screen", "0", "1024x768x24", "-nolisten", "tcp"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    previous = os.environ.get("DISPLAY")
    os.environ["DISPLAY"] = ":97"
    try:
        yield
    finally:
        if previous is None:
            del os.environ["DISPLAY"]
        server.terminate()
        server.wait(timeout=10)


def children(pid: int) -> list[str]:
    """The command names of `pid`'s child processes (Linux /proc)."""
    names = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        comm_end = text.rindex(")")
        fields = text[comm_end + 2 :].split()
        if int(fields[1]) == pid:
            names.append(text[text.index("(") + 1 : comm_end])
    return names


@needs_harness
@pytest.mark.skipif(not (repo_root() / ".venv" / "bin" / "sumo-gui").exists() and shutil.which("sumo-gui") is None,
                    reason="no sumo-gui (eclipse-sumo installs it into .venv/bin)")
@pytest.mark.filterwarnings("ignore:.*must be a float:UserWarning")  # gymnasium.make's checker on the vector
def test_render_mode_human_runs_the_episode_in_sumo_gui(display: None) -> None:
    with gymnasium.make(ENV_ID, render_mode="human", **SHORT) as env:
        base = env.unwrapped
        assert isinstance(base, IntersectionEnv) and base.render_mode == "human"
        assert "--gui" in base.client.command
        env.reset(seed=1)
        # The server's SUMO is sumo-gui (the comm name is cut to 15 characters).
        assert any(name.startswith("sumo-gui") for name in children(base.client.pid)), children(base.client.pid)
        done, steps = False, 0
        while not done:
            _, reward, terminated, truncated, _ = env.step(np.full(contract.N_MAX, 1.0, np.float32))
            assert env.render() is None and vector(reward).shape == (3,)
            steps, done = steps + 1, terminated or truncated
        assert steps > 0
