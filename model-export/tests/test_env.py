"""IntersectionEnv and ServeClient against the real `sim-harness serve --stdio` (debug build, real SUMO).

`cargo test` builds `target/debug/sim-harness` before pytest runs in CI; without it these tests are skipped.
"""

from __future__ import annotations

import os
import signal
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.spaces import GraphInstance
from gymnasium.utils.env_checker import check_env

from model_export import contract
from model_export.env import (HARNESS_ENV_VAR, IntersectionEnv, default_harness, observation_of, scalarise,
                               scalarise_rows, to_graph)
from model_export.graphs import CompactGraph
from model_export.serve_client import HarnessConnectionError, HarnessError, ServeClient, repo_root

HARNESS = repo_root() / "target" / "debug" / "sim-harness"
needs_harness = pytest.mark.skipif(not HARNESS.is_file(),
                                   reason=f"{HARNESS} is not built (`cargo build -p sim-harness`)")


@pytest.fixture
def env() -> Iterator[IntersectionEnv]:
    e = IntersectionEnv(scenario="reference", duration_s=3.0, shield=True, harness=HARNESS, timeout_s=60.0)
    yield e
    e.close()


def same_graph(a: CompactGraph, b: CompactGraph) -> bool:
    """Bit-for-bit equality (dtype, shape and bytes), which `==` on the dataclass's arrays cannot give."""
    return (a.nodes.dtype == b.nodes.dtype and a.nodes.shape == b.nodes.shape and a.edges.dtype == b.edges.dtype
            and a.nodes.tobytes() == b.nodes.tobytes() and a.edges.tobytes() == b.edges.tobytes()
            and a.omega == b.omega)


@needs_harness
def test_check_env_passes(env: IntersectionEnv) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    # The two warnings the design accepts (module docstring of env.py); anything else is a regression.
    expected = ("normalized space", "reward returned by `step()` must be a float")
    unexpected = [str(w.message) for w in caught if not any(e in str(w.message) for e in expected)]
    assert not unexpected, unexpected


@needs_harness
def test_episode_round_trip_paper_truncates() -> None:
    duration_s = 4.0
    with IntersectionEnv(scenario="paper", duration_s=duration_s, shield=True, omega=0.3, harness=HARNESS) as env:
        obs, info = env.reset(seed=2)
        assert obs in env.observation_space
        assert info["omega"] == pytest.approx(0.3) and info["sumo_seed"] == 2
        steps, truncated, terminated = 0, False, False
        while not (truncated or terminated):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            steps += 1
            assert obs in env.observation_space
            assert reward.dtype == np.float64 and reward.shape == (3,) and np.isfinite(reward).all()
            assert reward in env.reward_space
            assert set(info) == {"time_s", "omega", "sumo_seed", "collisions", "arrivals", "advised",
                                 "local_planning"}
            assert info["advised"] + info["local_planning"] <= contract.N_MAX
        # PROTOCOL.md: a D s episode gives D/0.1 − 1 transitions (Reset ran the first step).
        assert truncated and not terminated and steps == round(duration_s / 0.1) - 1
        assert info["time_s"] == pytest.approx(duration_s)
        with pytest.raises(HarnessError, match="episode"):
            env.step(env.action_space.sample())


@needs_harness
def test_reference_episode_terminates() -> None:
    # The reference's 4 vehicles leave long before its 100 s, or crash: `terminated`, not `truncated`.
    with IntersectionEnv(scenario="reference", omega=1.0, harness=HARNESS) as env:
        obs, _ = env.reset(seed=1)
        assert obs["graph"].nodes.shape == (4, contract.NODE_FEATURES)
        arrivals, terminated, truncated = 0, False, False
        while not (terminated or truncated):
            obs, reward, terminated, truncated, info = env.step(np.full(contract.N_MAX, 2.0, np.float32))
            assert np.isfinite(reward).all() and obs in env.observation_space
            assert info["collisions"] == 0 or terminated, "a crash ends the episode"
            arrivals += info["arrivals"]
        assert terminated and not truncated and info["time_s"] < 100.0
        # Either the last step crashed or every vehicle arrived.
        assert info["collisions"] > 0 or arrivals == 4


@needs_harness
def test_to_graph_is_the_clients_graph() -> None:
    seen_edges = 0
    with ServeClient(HARNESS) as client:
        obs = client.reset("paper", seed=4, omega=0.7, duration_s=20.0, shield=True)
        while True:
            env_obs = observation_of(obs)
            assert same_graph(to_graph(env_obs), obs.graph)
            seen_edges += obs.graph.num_edges
            tr = client.step([(int(v), -1.0) for v in obs.vehicles])
            obs = tr.observation
            if tr.truncated or tr.terminated:
                break
    assert seen_edges > 0, "no edges in 20 s of the paper scenario: the edge path went untested"


@needs_harness
def test_same_seed_same_episode(env: IntersectionEnv) -> None:
    def rollout(seed: int | None) -> tuple[list[bytes], list[np.ndarray], dict]:
        obs, info = env.reset(seed=seed)
        graphs, rewards = [to_graph(obs).nodes.tobytes() + to_graph(obs).edges.tobytes()], []
        actions = np.random.default_rng(0)
        for _ in range(20):
            obs, reward, terminated, truncated, _ = env.step(actions.uniform(-5, 5, contract.N_MAX))
            graphs.append(to_graph(obs).nodes.tobytes() + to_graph(obs).edges.tobytes())
            rewards.append(reward)
            if terminated or truncated:
                break
        return graphs, rewards, info

    a, b = rollout(11), rollout(11)
    assert a[0] == b[0] and a[2] == b[2]
    assert all(np.array_equal(x, y) for x, y in zip(a[1], b[1], strict=True))
    # Episodes after a seeded reset draw their SUMO seed and ω from np_random: the same sequence again.
    first = [rollout(None)[2] for _ in range(2)]
    rollout(11)
    second = [rollout(None)[2] for _ in range(2)]
    assert first == second and first[0]["sumo_seed"] != first[1]["sumo_seed"]


@needs_harness
def test_killed_server_is_a_clear_error(env: IntersectionEnv) -> None:
    env.reset(seed=1)
    os.kill(env.client.pid, signal.SIGKILL)
    start = time.monotonic()
    with pytest.raises(HarnessConnectionError, match=r"exit status -9") as caught:
        env.step(env.action_space.sample())
    assert time.monotonic() - start < 10.0
    assert "sim-harness serve: episode" in caught.value.stderr_tail  # the server's own log line
    assert not env.client.work_dir.exists()  # the killed server could not remove it; the client did
    with pytest.raises(RuntimeError, match="closed"):
        env.reset(seed=1)


@needs_harness
def test_stuck_server_times_out() -> None:
    # Starting SUMO may take longer than 0.5 s on a busy machine: the short timeout applies to the step only.
    with ServeClient(HARNESS, timeout_s=60.0) as client:
        client.reset("reference", seed=1, omega=0.5, duration_s=0.0, shield=False)
        client.timeout_s = 0.5
        os.kill(client.pid, signal.SIGSTOP)  # alive but silent: only the read timeout can notice
        start = time.monotonic()
        with pytest.raises(HarnessConnectionError, match=r"no response within 0.5 s.*killed"):
            client.step([])
        assert time.monotonic() - start < 5.0
        assert client.returncode == -signal.SIGKILL


@needs_harness
def test_interrupted_request_closes_the_client() -> None:
    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGALRM, interrupt)
    try:
        with ServeClient(HARNESS, timeout_s=30.0) as client:
            client.reset("reference", seed=1, omega=0.5, duration_s=0.0, shield=False)
            os.kill(client.pid, signal.SIGSTOP)
            signal.setitimer(signal.ITIMER_REAL, 0.3)
            with pytest.raises(KeyboardInterrupt):
                client.step([])
            # Its late answer must not be taken for the next request's: the session is over.
            assert client.returncode == -signal.SIGKILL
            with pytest.raises(RuntimeError, match="closed"):
                client.step([])
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@needs_harness
def test_bad_reset_is_a_harness_error(env: IntersectionEnv) -> None:
    with pytest.raises(HarnessError, match=r"omega 2 is outside \[0, 1\]"):
        env.reset(seed=1, options={"omega": 2.0})
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(env.action_space.sample())
    # The server keeps serving after an Error.
    obs, info = env.reset(seed=1, options={"omega": 0.25})
    assert info["omega"] == 0.25 and obs["omega"][0] == np.float32(0.25)
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3, np.float32))


@needs_harness
def test_close_ends_the_server(env: IntersectionEnv) -> None:
    env.reset(seed=1)
    assert (env.client.work_dir / "sumo.log").is_file()
    env.close()
    env.close()
    assert env.client.returncode == 0 and not env.client.work_dir.exists()


def test_scalarise() -> None:
    r = np.array([0.5, -0.2, -10.0])
    assert scalarise(r, 0.0) == pytest.approx(-10.2)
    assert scalarise(r, 1.0) == pytest.approx(-9.5)
    assert scalarise(r, 0.25) == pytest.approx(0.25 * 0.5 + 0.75 * -0.2 - 10.0)
    # The minibatch form gives each row's scalar, bit for bit.
    rng = np.random.default_rng(2)
    rows, omegas = rng.normal(size=(50, 3)), rng.uniform(size=50)
    assert scalarise_rows(rows, omegas).tolist() == [scalarise(row, w) for row, w in zip(rows, omegas, strict=True)]
    with pytest.raises(ValueError, match=r"rewards \[n, 3\] and omegas \[n\]"):
        scalarise_rows(rows, omegas[:-1])


@needs_harness
def test_to_graph_rejects_what_u8_would_wrap() -> None:
    nodes = np.zeros((2, contract.NODE_FEATURES), np.float32)
    omega = np.array([0.5], np.float32)

    def obs(links: list[list[int]], relation: list[int]) -> dict:
        m = len(links)
        return {"graph": GraphInstance(nodes, {"features": np.zeros((m, 2), np.float32),
                                               "relation": np.array(relation, np.int64)},
                                       np.array(links, np.int64).reshape(m, 2)), "omega": omega}

    assert to_graph(obs([[0, 1]], [5])).edges["rel"][0] == 5
    with pytest.raises(ValueError, match="edge_links"):
        to_graph(obs([[256, 1]], [0]))  # 256 would wrap to slot 0
    with pytest.raises(ValueError, match="relation"):
        to_graph(obs([[0, 1]], [259]))  # 259 would wrap to relation 3


def test_missing_harness_says_how_to_build(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv(HARNESS_ENV_VAR, str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match="cargo build --release -p sim-harness"):
        default_harness()
    monkeypatch.setenv(HARNESS_ENV_VAR, str(HARNESS))
    assert default_harness() == HARNESS


@needs_harness
def test_unknown_sumo_coupling_is_refused_before_a_server_starts() -> None:
    with pytest.raises(ValueError, match=r"sumo 'sumo-gui': expected one of \['traci', 'libsumo'\]"):
        ServeClient(HARNESS, sumo="sumo-gui")
