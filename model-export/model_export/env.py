"""`IntersectionEnv`: a Gymnasium environment over `sim-harness serve --stdio` (sim-harness/PROTOCOL.md).

One server process (SUMO, the RSU's graph builder, shield and reward) serves every episode of an env. The
observation is the RSU's compact typed graph; the action is one acceleration per node slot; the reward is the
vector `[R_eff, R_env, R_saf]` (MO-Gymnasium convention, `reward_space`), which `scalarise` turns into the
paper's `R_ω`.

Observation (`observation_space`, a `Dict`):
- `"graph"`: a `gymnasium.spaces.Graph` instance: `nodes[n, 4]` = `[s, v, ã, k]` per slot (float32),
  `edges = {"features": [m, 2] float32 [1/d, χ/π], "relation": [m] int64 in 0..8}`, and `edge_links[m, 2]`
  int64 = `(source slot, target slot)`, in the server's order (target, relation, source).
- `"omega"`: `[1]` float32, ω of the graph.
`to_graph(obs)` gives back the exact `CompactGraph`.

Two `check_env` warnings are inherent to this design and expected: the action Box is `[a_min, a_max]` m/s²
(not normalised to [-1, 1]), and the reward is a vector.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Final

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.spaces import GraphInstance

from model_export import contract
from model_export.graphs import EDGE_DTYPE, CompactGraph
from model_export.serve_client import DEFAULT_TIMEOUT_S, SCENARIOS, Observation, ServeClient, repo_root

HARNESS_ENV_VAR: Final[str] = "SIM_HARNESS"
"""Environment variable naming the sim-harness binary when `harness` is not given."""
INV_DISTANCE_MAX: Final[float] = float(np.float32(1.0) / np.sqrt(np.float32(0.01)))
"""Largest `1/d` feature, `1/√(0 + 0.01)` in f32 as the graph builder computes it (coincident vehicles)."""
SUMO_SEED_BOUND: Final[int] = 2**31
"""Seeds drawn from `np_random` lie in [0, 2³¹): what SUMO's own `--seed` accepts."""
INFO_COUNTERS: Final[tuple[str, ...]] = ("collisions", "arrivals", "advised", "local_planning")

_NODE_LOW = np.array([-np.inf, 0.0, -1.0, 0.0], np.float32)  # s unbounded, v ≥ 0, ã clamped, k ∈ {0, 1}
_NODE_HIGH = np.array([np.inf, np.inf, 1.0, 1.0], np.float32)
_EDGE_LOW = np.array([0.0, -1.0], np.float32)
_EDGE_HIGH = np.array([INV_DISTANCE_MAX, 1.0], np.float32)


def scalarise(reward: np.ndarray, omega: float) -> float:
    """`R_ω = ω·R_eff + (1−ω)·R_env + R_saf` (PROTOCOL.md) of a `[R_eff, R_env, R_saf]` vector."""
    rows = np.asarray(reward, np.float64).reshape(1, 3)
    return float(scalarise_rows(rows, np.array([omega], np.float64))[0])


def scalarise_rows(rewards: np.ndarray, omegas: np.ndarray) -> np.ndarray:
    """`scalarise` of every row: rewards [n, 3], omegas [n] -> [n] float64 (the replay buffer's minibatches).
    One formula for both, so an episode's logged return and the learner's rewards are the same bits."""
    rewards = np.asarray(rewards, np.float64)
    omegas = np.asarray(omegas, np.float64)
    if rewards.ndim != 2 or rewards.shape[1] != 3 or omegas.shape != rewards.shape[:1]:
        raise ValueError(f"rewards [n, 3] and omegas [n] expected, got {list(rewards.shape)} and {list(omegas.shape)}")
    return omegas * rewards[:, 0] + (1.0 - omegas) * rewards[:, 1] + rewards[:, 2]


def to_graph(obs: dict[str, Any]) -> CompactGraph:
    """The `CompactGraph` an observation of `IntersectionEnv` holds, bit for bit (validated)."""
    graph: GraphInstance = obs["graph"]
    nodes = np.asarray(graph.nodes, np.float32).reshape(-1, contract.NODE_FEATURES)
    # A GraphInstance may carry no edges as None (Graph.sample does) instead of empty arrays.
    has_edges = graph.edges is not None and graph.edge_links is not None
    links = np.asarray(graph.edge_links).reshape(-1, 2) if has_edges else np.zeros((0, 2), np.int64)
    relation = np.asarray(graph.edges["relation"]) if has_edges else np.zeros(0, np.int64)
    # Checked before the narrowing to u8, which would wrap an out-of-range slot or relation silently.
    if links.size and not (links.min() >= 0 and links.max() < nodes.shape[0]):
        raise ValueError(f"edge_links: slots outside [0, {nodes.shape[0]})")
    if relation.shape != (links.shape[0],) or (relation.size and not 0 <= relation.min() <= relation.max()
                                                < contract.RELATIONS):
        raise ValueError(f"edges: relation must be [{links.shape[0]}] ids in [0, {contract.RELATIONS})")
    edges = np.empty(links.shape[0], EDGE_DTYPE)
    edges["src"] = links[:, 0]
    edges["dst"] = links[:, 1]
    if has_edges:
        edges["rel"] = relation
        edges["feat"] = graph.edges["features"]
    out = CompactGraph(nodes, edges, float(np.asarray(obs["omega"], np.float32)[0]))
    out.validate()
    return out


def observation_of(obs: Observation) -> dict[str, Any]:
    """The env's observation of a client `Observation` (fresh, writable arrays: callers may keep them)."""
    g = obs.graph
    edges = g.edges
    return {
        "graph": GraphInstance(
            nodes=np.array(g.nodes, np.float32),
            edges={"features": np.array(edges["feat"], np.float32), "relation": edges["rel"].astype(np.int64)},
            edge_links=np.stack((edges["src"], edges["dst"]), axis=1).astype(np.int64),
        ),
        "omega": np.array([g.omega], np.float32),
    }


def default_harness() -> Path:
    """`$SIM_HARNESS`, else `<repo>/target/release/sim-harness`; a clear error when neither exists."""
    named = os.environ.get(HARNESS_ENV_VAR)
    path = Path(named) if named else repo_root() / "target" / "release" / "sim-harness"
    if not path.is_file():
        source = f"${HARNESS_ENV_VAR}" if named else "the default path"
        raise FileNotFoundError(f"no sim-harness binary at {path} ({source}): build it with "
                                f"`cargo build --release -p sim-harness` in the repository root, or set "
                                f"{HARNESS_ENV_VAR} to a built binary")
    return path


class IntersectionEnv(gymnasium.Env[dict[str, Any], np.ndarray]):
    """The RSU's closed loop in SUMO, one 0.1 s step per `step`, the learner's accelerations in the policy slot.

    Slot `i` of the action is the acceleration (m/s²) of the `i`-th vehicle of the last observation; entries of
    empty slots are ignored, and non-finite entries make that vehicle plan locally (as a failed inference would).
    `omega=None` draws ω ~ U[0, 1] per episode from `np_random`; `reset(options={"omega": w})` overrides it for
    one episode. The SUMO seed is `reset`'s `seed` when given, else drawn from `np_random`, so an env seeded once
    replays the same episodes. `sumo="libsumo"` runs SUMO inside the harness (same traffic; needs a harness built
    with `--features libsumo`).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        scenario: str = "reference",
        duration_s: float = 0.0,
        shield: bool = False,
        omega: float | None = None,
        harness: str | os.PathLike[str] | None = None,
        work_dir: str | os.PathLike[str] | None = None,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        sumo: str = "traci",
    ) -> None:
        if scenario not in SCENARIOS:
            raise ValueError(f"scenario {scenario!r}: expected one of {sorted(SCENARIOS)}")
        if omega is not None and not 0.0 <= omega <= 1.0:
            raise ValueError(f"omega {omega} is outside [0, 1]")
        self.scenario = scenario
        self.duration_s = float(duration_s)
        self.shield = bool(shield)
        self.omega = omega
        self.client = ServeClient(harness if harness is not None else default_harness(), work_dir=work_dir,
                                  timeout_s=timeout_s, sumo=sumo)
        ready = self.client.ready
        self.dt_s = ready.dt_s
        self.action_space = spaces.Box(ready.a_min, ready.a_max, (contract.N_MAX,), np.float32)
        self.observation_space = spaces.Dict({
            "graph": spaces.Graph(
                node_space=spaces.Box(_NODE_LOW, _NODE_HIGH, dtype=np.float32),
                edge_space=spaces.Dict({
                    "features": spaces.Box(_EDGE_LOW, _EDGE_HIGH, dtype=np.float32),
                    "relation": spaces.Discrete(contract.RELATIONS),
                }),
            ),
            "omega": spaces.Box(0.0, 1.0, (1,), np.float32),
        })
        self.reward_space = spaces.Box(-np.inf, np.inf, (3,), np.float64)
        self._vehicles: list[int] | None = None
        self._episode_info: dict[str, Any] = {}

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
        super().reset(seed=seed)
        # Draws happen whatever the options say, so an ω override does not shift later episodes' seeds.
        sumo_seed = seed if seed is not None else int(self.np_random.integers(SUMO_SEED_BOUND))
        omega = self.omega if self.omega is not None else float(self.np_random.uniform(0.0, 1.0))
        if options and "omega" in options:
            omega = float(options["omega"])
        self._vehicles = None  # a failed reset leaves no episode to step
        obs = self.client.reset(self.scenario, sumo_seed, omega, self.duration_s, self.shield)
        self._vehicles = obs.vehicles.tolist()
        self._episode_info = {"omega": obs.graph.omega, "sumo_seed": sumo_seed}
        info = {"time_s": obs.time_s, **self._episode_info, **dict.fromkeys(INFO_COUNTERS, 0)}
        return observation_of(obs), info

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], np.ndarray, bool, bool, dict[str, Any]]:
        if self._vehicles is None:
            raise gymnasium.error.ResetNeeded("IntersectionEnv.step before a successful reset")
        a = np.asarray(action, np.float32)
        if a.shape != (contract.N_MAX,):
            raise ValueError(f"action: expected shape ({contract.N_MAX},), got {a.shape}")
        vehicles = self._vehicles
        tr = self.client.step(list(zip(vehicles, a[: len(vehicles)].tolist(), strict=True)))
        self._vehicles = tr.observation.vehicles.tolist()
        info = {"time_s": tr.observation.time_s, **self._episode_info, **tr.info}
        return observation_of(tr.observation), tr.reward, tr.terminated, tr.truncated, info

    def close(self) -> None:
        """Shuts the server down (Close, wait, kill on timeout); idempotent."""
        self.client.close()
        super().close()
