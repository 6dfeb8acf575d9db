"""The golden path: scenes file in, outputs file out; and clear errors for files that break the contract."""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from model_export import export
from model_export.scenes import SceneError, load_scenes, random_scene, scenes_document


@pytest.fixture
def document() -> dict[str, Any]:
    rng = np.random.default_rng(5)
    scenes = [random_scene(rng, "empty", vehicles=0), random_scene(rng, "one", vehicles=1),
              random_scene(rng, "busy", vehicles=32, edge_probability=0.4)]
    return scenes_document(scenes)


def _run(tmp: Path, document: Any) -> tuple[Path, Path]:
    scenes = tmp / "scenes.json"
    scenes.write_text(document if isinstance(document, str) else json.dumps(document))
    out, golden = tmp / "pareto.onnx", tmp / "golden" / "outputs.json"
    export.main(["--out", str(out), "--golden-scenes", str(scenes), "--golden-out", str(golden)])
    return out, golden


def test_golden_outputs(tmp_path: Path, document: dict[str, Any], capsys: pytest.CaptureFixture[str]) -> None:
    out, golden = _run(tmp_path, document)
    result = json.loads(golden.read_text())
    assert result["contract_version"] == 1
    assert result["model"] == "pareto.onnx"
    assert result["model_sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()
    for backend in ("torch", "onnxruntime"):
        assert list(result[backend]) == ["empty", "one", "busy"]
        assert all(len(values) == 32 for values in result[backend].values())
    assert result["torch"]["empty"] == [0.0] * 32
    assert result["torch"]["one"][1:] == [0.0] * 31
    for name in result["torch"]:
        # Stored values are exactly float32 and round-trip through JSON unchanged.
        values = np.array(result["onnxruntime"][name])
        assert np.array_equal(values.astype(np.float32).astype(np.float64), values)
        assert np.max(np.abs(values - np.array(result["torch"][name]))) <= export.TOLERANCE
    assert "golden: 3 scenes" in capsys.readouterr().out
    assert sorted(p.name for p in golden.parent.iterdir()) == ["outputs.json"]


def test_scenes_round_trip(tmp_path: Path, document: dict[str, Any]) -> None:
    path = tmp_path / "scenes.json"
    path.write_text(json.dumps(document))
    scenes = load_scenes(path)
    assert [s.name for s in scenes] == ["empty", "one", "busy"]
    assert scenes[2].adjacency.shape == (8, 32, 32) and scenes[2].adjacency.dtype == np.float32


def _broken(document: dict[str, Any], how: str) -> Any:
    broken = copy.deepcopy(document)
    busy = broken["scenes"][2]
    match how:
        case "json":
            return '{"contract_version": 1, "scenes": ['
        case "version":
            broken["contract_version"] = 2
        case "no scenes":
            broken["scenes"] = []
        case "short node_features":
            busy["node_features"] = busy["node_features"][:31]
        case "ragged adjacency":
            busy["adjacency"][3][7] = busy["adjacency"][3][7][:5]
        case "missing field":
            del busy["edge_features"]
        case "omega":
            busy["omega"] = 1.5
        case "self-loop":
            busy["adjacency"][0][4][4] = 1.0
        case "wrong relation":
            # Move an edge to a relation whose fuel index disagrees with the powertrains.
            a = np.array(busy["adjacency"])
            r, i, j = np.argwhere(a != 0)[0]
            a[r, i, j], a[(r + 1) % 4 + 4 * (r // 4), i, j] = 0.0, 1.0
            busy["adjacency"] = a.tolist()
        case "edge feature without edge":
            a = np.array(busy["adjacency"]).max(axis=0)
            i, j = np.argwhere(a == 0)[1]
            busy["edge_features"][i][j] = [0.3, 0.1]
        case "mask not a prefix":
            broken["scenes"][1]["node_mask"][0], broken["scenes"][1]["node_mask"][5] = 0.0, 1.0
        case "duplicate name":
            broken["scenes"][1]["name"] = "busy"
    return broken


@pytest.mark.parametrize(("how", "message"), [
    ("json", "not valid JSON"),
    ("version", "'contract_version' must be 1"),
    ("no scenes", "'scenes' must be a non-empty list"),
    ("short node_features", "scene 'busy': node_features: expected shape [32, 4], got [31, 4]"),
    ("ragged adjacency", "scene 'busy': adjacency: not a numeric array"),
    ("missing field", "scene 'busy': missing field(s) edge_features"),
    ("omega", "scene 'busy': omega must lie in [0, 1]"),
    ("self-loop", "scene 'busy': adjacency has a self-loop at relation 0, slot 4"),
    ("wrong relation", "has relation"),
    ("edge feature without edge", "scene 'busy': edge_features["),
    ("mask not a prefix", "scene 'one': node_mask must be 1 for the first n slots"),
    ("duplicate name", "duplicate scene name(s): 'busy'"),
])
def test_corrupt_scenes_fail_clearly(tmp_path: Path, document: dict[str, Any], how: str, message: str) -> None:
    with pytest.raises(SystemExit) as caught:
        _run(tmp_path, _broken(document, how))
    text = str(caught.value)
    assert text.startswith("model_export.export: error: ") and str(tmp_path / "scenes.json") in text
    assert message in text
    # Nothing is written when the golden check cannot run: the model and outputs stay as they were.
    assert not (tmp_path / "pareto.onnx").exists() and not (tmp_path / "golden").exists()


def test_load_scenes_raises_value_error(tmp_path: Path) -> None:
    path = tmp_path / "scenes.json"
    path.write_text("[]")
    with pytest.raises(ValueError, match="top level must be a JSON object"):
        load_scenes(path)
    assert issubclass(SceneError, ValueError)


def test_parity_failure_names_the_scene(tmp_path: Path, document: dict[str, Any],
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """A backend disagreement stops the export with the scene, the slot and the difference."""
    real_session = export.onnxruntime_session

    class Skewed:
        def __init__(self, model_bytes: bytes) -> None:
            self.session = real_session(model_bytes)

        def run(self, names: list[str], feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
            (out,) = self.session.run(names, feeds)
            if feeds["node_mask"].sum() == 32:  # only the "busy" scene and full random ones
                out = out.copy()
                out[0, 7] += 1e-4
            return [out]

    monkeypatch.setattr(export, "onnxruntime_session", Skewed)
    monkeypatch.setattr(export, "RANDOM_PARITY_SCENES", 0)
    with pytest.raises(SystemExit, match=r"scene 'busy': torch and onnxruntime differ by 1\.0\d*e-04 > 1e-05 \(slot 7"):
        _run(tmp_path, document)
    assert not (tmp_path / "pareto.onnx").exists()
