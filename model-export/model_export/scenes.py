"""Input scenes in the tensor contract: loading `onnx/golden/scenes.json`, validating, and random scenes.

The golden scenes come from the Rust graph builder. They are validated against every rule of the contract
(shapes, 0/1 masks, prefix slots, no self-loops, zero padding, relation index matching the powertrains, zero
edge features where there is no edge) before any network sees them: a mismatch between the Rust and the Python
reading of the contract should stop the export with a message that names the scene and the rule, not surface
later as an unexplained numeric difference.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model_export import contract


class SceneError(ValueError):
    """A scenes file or scene that breaks the contract; the message says where and how."""


@dataclass(frozen=True)
class Scene:
    """One batch-free scene; arrays are float32 in the contract's layout without the batch axis."""

    name: str
    omega: float
    node_features: np.ndarray  # [N, 4]
    node_mask: np.ndarray  # [N]
    adjacency: np.ndarray  # [R, N, N], adjacency[r, i, j] = 1 iff edge j → i
    edge_features: np.ndarray  # [N, N, 2]

    def inputs(self) -> dict[str, np.ndarray]:
        """The five graph inputs with the batch axis, keyed by their ONNX names."""
        return {
            "node_features": self.node_features[None],
            "node_mask": self.node_mask[None],
            "adjacency": self.adjacency[None],
            "edge_features": self.edge_features[None],
            "omega": np.array([[self.omega]], dtype=np.float32),
        }


def _array(value: Any, shape: tuple[int, ...], where: str) -> np.ndarray:
    """Nested JSON lists -> float32 array of exactly `shape`, or a SceneError naming `where`."""
    try:
        array = np.array(value, dtype=np.float64)
    except (ValueError, TypeError) as error:  # ragged lists, strings, nulls
        raise SceneError(f"{where}: not a numeric array of shape {list(shape)} ({error})") from None
    if array.shape != shape:
        raise SceneError(f"{where}: expected shape {list(shape)}, got {list(array.shape)}")
    if not np.all(np.isfinite(array)):
        raise SceneError(f"{where}: contains a non-finite value")
    return array.astype(np.float32)


def _binary(array: np.ndarray, where: str) -> None:
    if not np.all((array == 0.0) | (array == 1.0)):
        raise SceneError(f"{where}: every entry must be exactly 0.0 or 1.0")


def validate_scene(scene: Scene) -> None:
    """Check the structural rules of the contract on one scene; raise SceneError on the first broken one."""
    where = f"scene {scene.name!r}"
    if not 0.0 <= scene.omega <= 1.0:
        raise SceneError(f"{where}: omega must lie in [0, 1], got {scene.omega}")

    mask = scene.node_mask
    _binary(mask, f"{where}: node_mask")
    real = int(mask.sum())
    if not np.all(mask[:real] == 1.0):
        raise SceneError(f"{where}: node_mask must be 1 for the first n slots and 0 after (got {mask.tolist()})")
    padding = mask == 0.0
    if np.any(scene.node_features[padding] != 0.0):
        raise SceneError(f"{where}: node_features must be zero in padding slots")

    powertrain = scene.node_features[:, 3]
    _binary(powertrain, f"{where}: node_features[:, 3] (k)")

    adjacency = scene.adjacency
    _binary(adjacency, f"{where}: adjacency")
    diagonal = np.einsum("rii->ri", adjacency)
    if np.any(diagonal != 0.0):
        r, i = np.argwhere(diagonal != 0.0)[0]
        raise SceneError(f"{where}: adjacency has a self-loop at relation {r}, slot {i}")
    if np.any(adjacency[:, padding, :] != 0.0) or np.any(adjacency[:, :, padding] != 0.0):
        raise SceneError(f"{where}: adjacency rows and columns of padding slots must be zero")

    # r = 4·rel + 2·k(source) + k(target), with A[r, i, j] the edge j → i (source j, target i).
    fuel = (2 * powertrain[None, :] + powertrain[:, None]).astype(np.int64)  # fuel[i, j]
    for r, i, j in np.argwhere(adjacency != 0.0):
        if r % 4 != fuel[i, j]:
            raise SceneError(
                f"{where}: edge {j} -> {i} has relation {r}, but k(source)={powertrain[j]:.0f}, "
                f"k(target)={powertrain[i]:.0f} give fuel index {fuel[i, j]}"
            )

    has_edge = adjacency.max(axis=0) != 0.0  # [i, j]
    if np.any(scene.edge_features[~has_edge] != 0.0):
        i, j = np.argwhere(~has_edge & np.any(scene.edge_features != 0.0, axis=-1))[0]
        raise SceneError(f"{where}: edge_features[{i}, {j}] must be zero: there is no edge {j} -> {i}")


def scene_from_json(raw: Any, index: int) -> Scene:
    """One entry of the `scenes` list -> a validated Scene."""
    if not isinstance(raw, dict):
        raise SceneError(f"scenes[{index}]: expected an object, got {type(raw).__name__}")
    name = raw.get("name")
    if not isinstance(name, str) or not name:
        raise SceneError(f"scenes[{index}]: 'name' must be a non-empty string")
    where = f"scene {name!r}"
    missing = [key for key in ("omega", "node_features", "node_mask", "adjacency", "edge_features")
               if key not in raw]
    if missing:
        raise SceneError(f"{where}: missing field(s) {', '.join(missing)}")
    omega = raw["omega"]
    if isinstance(omega, bool) or not isinstance(omega, (int, float)) or not math.isfinite(omega):
        raise SceneError(f"{where}: 'omega' must be a finite number, got {omega!r}")

    n, r = contract.N_MAX, contract.RELATIONS
    scene = Scene(
        name=name,
        omega=float(np.float32(omega)),
        node_features=_array(raw["node_features"], (n, contract.NODE_FEATURES), f"{where}: node_features"),
        node_mask=_array(raw["node_mask"], (n,), f"{where}: node_mask"),
        adjacency=_array(raw["adjacency"], (r, n, n), f"{where}: adjacency"),
        edge_features=_array(raw["edge_features"], (n, n, contract.EDGE_FEATURES), f"{where}: edge_features"),
    )
    validate_scene(scene)
    return scene


def load_scenes(path: Path) -> list[Scene]:
    """Read and validate a golden scenes file; every problem is a SceneError that names the file."""
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except OSError as error:
        raise SceneError(f"{path}: cannot read ({error.strerror or error})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise SceneError(f"{path}: not valid JSON ({error})") from None
    try:
        return _scenes_from_document(document)
    except SceneError as error:
        raise SceneError(f"{path}: {error}") from None


def _scenes_from_document(document: Any) -> list[Scene]:
    if not isinstance(document, dict):
        raise SceneError("top level must be a JSON object")
    expected = {"contract_version": contract.CONTRACT_VERSION, "n_max": contract.N_MAX,
                "relations": contract.RELATIONS}
    for key, value in expected.items():
        if document.get(key) != value:
            raise SceneError(f"'{key}' must be {value}, got {document.get(key)!r}")
    raw_scenes = document.get("scenes")
    if not isinstance(raw_scenes, list) or not raw_scenes:
        raise SceneError("'scenes' must be a non-empty list")
    scenes = [scene_from_json(raw, index) for index, raw in enumerate(raw_scenes)]
    names = [scene.name for scene in scenes]
    duplicates = sorted({name for name in names if names.count(name) > 1})
    if duplicates:
        raise SceneError(f"duplicate scene name(s): {', '.join(map(repr, duplicates))}")
    return scenes


def scene_to_json(scene: Scene) -> dict[str, Any]:
    """The inverse of `scene_from_json` (for tests and for writing synthetic scene files)."""
    return {
        "name": scene.name,
        "omega": scene.omega,
        "node_features": scene.node_features.tolist(),
        "node_mask": scene.node_mask.tolist(),
        "adjacency": scene.adjacency.tolist(),
        "edge_features": scene.edge_features.tolist(),
    }


def scenes_document(scenes: list[Scene]) -> dict[str, Any]:
    """A complete scenes file in the format the Rust `golden-scenes` tool writes."""
    return {
        "contract_version": contract.CONTRACT_VERSION,
        "n_max": contract.N_MAX,
        "relations": contract.RELATIONS,
        "scenes": [scene_to_json(scene) for scene in scenes],
    }


def random_scene(rng: np.random.Generator, name: str, vehicles: int | None = None,
                 edge_probability: float = 0.08) -> Scene:
    """A random scene that satisfies every rule `validate_scene` checks.

    Not a physically consistent traffic situation (that is the Rust builder's job); it exercises the network
    with arbitrary sparse relations, both powertrains and feature values over their normalised ranges.
    """
    n_max, relations = contract.N_MAX, contract.RELATIONS
    n = int(rng.integers(1, n_max + 1)) if vehicles is None else vehicles
    if not 0 <= n <= n_max:
        raise ValueError(f"vehicles must lie in [0, {n_max}], got {n}")

    node_features = np.zeros((n_max, contract.NODE_FEATURES), dtype=np.float32)
    node_features[:n, 0] = rng.uniform(-1.5, 0.5, n)  # s / 100 m
    node_features[:n, 1] = rng.uniform(0.0, 1.1, n)  # v / speed limit
    node_features[:n, 2] = rng.uniform(-1.0, 1.0, n)  # ã, clamped to [-1, 1]
    node_features[:n, 3] = rng.integers(0, 2, n)  # k
    node_mask = np.zeros(n_max, dtype=np.float32)
    node_mask[:n] = 1.0

    adjacency = np.zeros((relations, n_max, n_max), dtype=np.float32)
    edge_features = np.zeros((n_max, n_max, contract.EDGE_FEATURES), dtype=np.float32)
    k = node_features[:, 3].astype(np.int64)
    for i in range(n):  # target
        for j in range(n):  # source
            if i == j or rng.random() >= edge_probability:
                continue
            rel = int(rng.integers(0, 2))
            adjacency[4 * rel + 2 * k[j] + k[i], i, j] = 1.0
            edge_features[i, j] = (rng.uniform(0.02, 10.0), rng.uniform(-1.0, 1.0))
    omega = float(np.float32(rng.uniform(0.0, 1.0)))
    return Scene(name, omega, node_features, node_mask, adjacency, edge_features)
