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

Registered as `ENV_ID` (`rsu/Intersection-v0`) when `model_export` is imported: `gymnasium.make(ENV_ID,
scenario="paper", ...)` and `mo_gymnasium.make(ENV_ID, ...)` take the constructor's keyword arguments.
`render_mode="human"` runs every episode in sumo-gui. `FlattenGraphObservation` turns the graph into one flat
`Box` (fixed `N_MAX` slots and their mask) for algorithms that take vectors.

Two `check_env` warnings are inherent to this design and expected: the action Box is `[a_min, a_max]` m/s²
(not normalised to [-1, 1]), and the reward is a vector.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Final, cast

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.spaces import GraphInstance

from model_export import contract
from model_export.graphs import EDGE_DTYPE, CompactGraph
from model_export.serve_client import DEFAULT_TIMEOUT_S, SCENARIOS, Observation, ScenarioName, ServeClient, repo_root

ENV_ID: Final[str] = "rsu/Intersection-v0"
"""The Gymnasium id of `IntersectionEnv` (registered by `register_envs`, which `import model_export` runs)."""
ENTRY_POINT: Final[str] = "model_export.env:IntersectionEnv"
REWARD_NAMES: Final[tuple[str, ...]] = ("r_eff", "r_env", "r_saf")
"""The objectives, in the reward vector's order."""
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
    # Gymnasium types `edges` loosely; this env's are the dict of observation_space's edge_space.
    graph_edges = cast(dict[str, np.ndarray] | None, graph.edges)
    nodes = np.asarray(graph.nodes, np.float32).reshape(-1, contract.NODE_FEATURES)
    # A GraphInstance may carry no edges as None (Graph.sample does) instead of empty arrays.
    has_edges = graph_edges is not None and graph.edge_links is not None
    links = np.asarray(graph.edge_links).reshape(-1, 2) if has_edges else np.zeros((0, 2), np.int64)
    relation = np.asarray(graph_edges["relation"]) if graph_edges is not None and has_edges else np.zeros(0, np.int64)
    # Checked before the narrowing to u8, which would wrap an out-of-range slot or relation silently.
    if links.size and not (links.min() >= 0 and links.max() < nodes.shape[0]):
        raise ValueError(f"edge_links: slots outside [0, {nodes.shape[0]})")
    if relation.shape != (links.shape[0],) or (relation.size and not 0 <= relation.min() <= relation.max()
                                                < contract.RELATIONS):
        raise ValueError(f"edges: relation must be [{links.shape[0]}] ids in [0, {contract.RELATIONS})")
    edges = np.empty(links.shape[0], EDGE_DTYPE)
    edges["src"] = links[:, 0]
    edges["dst"] = links[:, 1]
    if graph_edges is not None and has_edges:
        edges["rel"] = relation
        edges["feat"] = graph_edges["features"]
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
    with `--features libsumo`). `render_mode="human"` runs each episode in sumo-gui (TraCI only; needs a display),
    which draws every step as it happens: `render()` has nothing to do.
    """

    # Gymnasium declares `metadata` as an instance attribute, so it cannot be a ClassVar here.
    metadata: dict[str, Any] = {"render_modes": ["human"], "render_fps": 10}  # noqa: RUF012
    reward_dim: int = len(REWARD_NAMES)
    """Objectives (MO-Gymnasium's attribute): `[R_eff, R_env, R_saf]`."""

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
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: expected None or one of {self.metadata['render_modes']}")
        if scenario not in SCENARIOS:
            raise ValueError(f"scenario {scenario!r}: expected one of {sorted(SCENARIOS)}")
        if omega is not None and not 0.0 <= omega <= 1.0:
            raise ValueError(f"omega {omega} is outside [0, 1]")
        self.scenario = cast(ScenarioName, scenario)
        self.duration_s = float(duration_s)
        self.shield = bool(shield)
        self.omega = omega
        self.render_mode = render_mode
        self.client = ServeClient(harness if harness is not None else default_harness(), work_dir=work_dir,
                                  timeout_s=timeout_s, sumo=sumo, gui=render_mode == "human")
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
        self.reward_space = spaces.Box(-np.inf, np.inf, (self.reward_dim,), np.float64)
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

    def render(self) -> None:
        """Nothing to do: with `render_mode="human"` sumo-gui draws each step itself, and there is no other mode."""
        return None

    def close(self) -> None:
        """Shuts the server down (Close, wait, kill on timeout); idempotent."""
        self.client.close()
        super().close()


def register_envs() -> None:
    """Registers `ENV_ID` in Gymnasium's registry (what `gymnasium.make` and `mo_gymnasium.make` read); a no-op
    when it is there already. The episode length is the scenario's (or `duration_s`), so no `TimeLimit` is
    added."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENTRY_POINT, max_episode_steps=None)


class FlattenGraphObservation(gymnasium.ObservationWrapper[np.ndarray, np.ndarray, dict[str, Any]],
                              gymnasium.utils.RecordConstructorArgs):
    """`IntersectionEnv`'s graph as one flat float32 vector, for algorithms that cannot read graphs (MLPs).

    The layout is the ONNX contract's dense inputs (`CompactGraph.to_dense`, onnx/README.md), each flattened and
    concatenated in this order: `node_features` `[N_MAX, 4]` (empty slots zero), `node_mask` `[N_MAX]` (1 for a
    vehicle), `omega` `[1]`, then with `edges=True` (the default) `adjacency` `[RELATIONS, N_MAX, N_MAX]`
    (target, source) and `edge_features` `[N_MAX, N_MAX, 2]` (target, source). With `edges=False` only the first
    three: 161 values instead of 10 401, and the pairs' relations and distances are lost. Slot `i` is the `i`-th
    vehicle of the graph, as in the action. `unflatten` gives the dense tensors back.
    """

    def __init__(self, env: gymnasium.Env[dict[str, Any], np.ndarray], edges: bool = True) -> None:
        gymnasium.utils.RecordConstructorArgs.__init__(self, edges=edges)
        super().__init__(env)
        self.edges = bool(edges)
        self.parts: tuple[tuple[str, tuple[int, ...]], ...] = tuple(
            (name, contract.INPUT_SHAPES[name][1:]) for name in self.part_names(self.edges))
        """`(name, shape)` of each part of the vector, in order."""
        low_high = {
            "node_features": (_NODE_LOW, _NODE_HIGH),
            "node_mask": (0.0, 1.0),
            "omega": (0.0, 1.0),
            "adjacency": (0.0, 1.0),
            # Pairs without an edge hold zeros, inside both features' ranges.
            "edge_features": (_EDGE_LOW, _EDGE_HIGH),
        }
        lows, highs = [], []
        for name, shape in self.parts:
            low, high = low_high[name]
            lows.append(np.broadcast_to(np.asarray(low, np.float32), shape).ravel())
            highs.append(np.broadcast_to(np.asarray(high, np.float32), shape).ravel())
        self.observation_space = spaces.Box(np.concatenate(lows), np.concatenate(highs), dtype=np.float32)

    @staticmethod
    def part_names(edges: bool) -> tuple[str, ...]:
        names = ("node_features", "node_mask", "omega")
        return (*names, "adjacency", "edge_features") if edges else names

    def observation(self, observation: dict[str, Any]) -> np.ndarray:
        dense = to_graph(observation).to_dense()
        return np.concatenate([dense[name].ravel() for name, _ in self.parts]).astype(np.float32, copy=False)

    def unflatten(self, flat: np.ndarray) -> dict[str, np.ndarray]:
        """The batch-1 dense tensors (the contract's shapes) a flat observation holds; without `edges` only its
        three parts."""
        flat = np.asarray(flat, np.float32)
        if flat.shape != self.observation_space.shape:
            raise ValueError(f"flat observation: expected shape {self.observation_space.shape}, got {flat.shape}")
        out: dict[str, np.ndarray] = {}
        start = 0
        for name, shape in self.parts:
            size = int(np.prod(shape))
            out[name] = flat[start : start + size].reshape((1, *shape))
            start += size
        return out
