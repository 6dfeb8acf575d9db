"""The export command end to end: contract checks on the written ONNX, parity, metadata, atomic writes."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper

from model_export import contract, export
from model_export.networks import Actor
from model_export.scenes import random_scene


def _export(tmp: Path, *extra: str) -> Path:
    out = tmp / "pareto.onnx"
    code = export.main(["--out", str(out), "--golden-scenes", str(tmp / "absent.json"),
                        "--golden-out", str(tmp / "outputs.json"), *extra])
    assert code == 0
    return out


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _export(tmp_path_factory.mktemp("export"), "--seed", "3")


def test_writes_only_the_model(exported: Path) -> None:
    # No temp files left behind, and no golden outputs without golden scenes.
    assert sorted(p.name for p in exported.parent.iterdir()) == ["pareto.onnx"]


def test_missing_scenes_prints_a_note(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _export(tmp_path)
    assert "not found; golden outputs not written" in capsys.readouterr().out


def test_graph_interface(exported: Path) -> None:
    model = onnx.load(exported)
    assert [i.name for i in model.graph.input] == list(contract.INPUT_NAMES)
    for info in model.graph.input:
        dims = tuple(d.dim_value for d in info.type.tensor_type.shape.dim)
        assert dims == contract.INPUT_SHAPES[info.name]
    assert [o.name for o in model.graph.output] == [contract.OUTPUT_NAME]
    assert {o.domain: o.version for o in model.opset_import}[""] == contract.OPSET


def test_initializers_carry_the_state_dict(exported: Path) -> None:
    model = onnx.load(exported)
    initializers = {init.name: numpy_helper.to_array(init) for init in model.graph.initializer}
    assert {name: array.shape for name, array in initializers.items()} == contract.PARAMETER_SHAPES
    torch.manual_seed(3)
    state_dict = Actor().state_dict()
    for name, array in initializers.items():
        np.testing.assert_array_equal(array, state_dict[name].numpy(), err_msg=name)


def test_no_scatter_or_nonzero(exported: Path) -> None:
    ops = export.op_types(onnx.load(exported))
    assert not [op for op in ops if op.startswith("Scatter") or op == "NonZero"]


def test_metadata(exported: Path) -> None:
    props = {p.key: p.value for p in onnx.load(exported).metadata_props}
    assert props == {
        "rsu.contract_version": "1", "rsu.n_max": "32", "rsu.relations": "8",
        "rsu.a_min": "-5.0", "rsu.a_max": "5.0", "rsu.seed": "3", "rsu.source": "seeded-init",
    }


def test_model_fields_that_onnx_tools_show(exported: Path) -> None:
    """domain, model_version and doc_string on the ModelProto, as onnxruntime's model metadata (what Netron and
    other tools show) reports them beside the `rsu.*` keys."""
    model = onnx.load(exported)
    assert model.domain == contract.MODEL_DOMAIN == "rsu"
    assert model.model_version == contract.MODEL_VERSION == 1
    doc = model.doc_string
    for needle in ("Tensor contract version 1", "R_omega = omega * R_eff + (1 - omega) * R_env + R_saf",
                   "omega = 1 favours efficiency", "omega = 0 the environment", "[1, 32, 4]", "[-5.0, 5.0]",
                   "Weights: seeded-init (seed 3"):
        assert needle in doc, (needle, doc)
    meta = export.onnxruntime_session(exported.read_bytes()).get_modelmeta()
    assert (meta.domain, meta.version, meta.description) == ("rsu", 1, doc)
    assert meta.custom_metadata_map["rsu.contract_version"] == "1"
    assert model.producer_name == "pytorch"  # the exporter's own field, left as torch writes it


def test_re_exporting_describes_the_new_source(exported: Path, tmp_path: Path) -> None:
    out = _export(tmp_path, "--checkpoint", str(exported), "--source", "train:paper:seed1:step5000", "--a-max", "4")
    model = onnx.load(out)
    assert model.doc_string.count("Weights:") == 1 and "Weights: train:paper:seed1:step5000 (seed 0" in model.doc_string
    assert "[-5.0, 4.0]" in model.doc_string and model.model_version == 1


def test_onnxruntime_matches_torch(exported: Path) -> None:
    torch.manual_seed(3)
    actor = Actor().eval()
    rng = np.random.default_rng(99)
    scenes = [random_scene(rng, f"r{i}", edge_probability=p) for i, p in enumerate(np.linspace(0.0, 0.6, 12))]
    report = export.compare_backends(actor, exported.read_bytes(), scenes)
    assert report.max_abs_diff <= export.TOLERANCE
    assert set(report.ort_outputs) == set(report.torch_outputs) == {s.name for s in scenes}


def test_export_is_reproducible(exported: Path, tmp_path: Path) -> None:
    again = _export(tmp_path, "--seed", "3")
    assert hashlib.sha256(again.read_bytes()).digest() == hashlib.sha256(exported.read_bytes()).digest()


def test_checkpoint_source_and_bounds(tmp_path: Path) -> None:
    torch.manual_seed(11)
    trained = Actor()
    checkpoint = tmp_path / "actor.pt"
    torch.save(trained.state_dict(), checkpoint)
    out = _export(tmp_path, "--checkpoint", str(checkpoint), "--a-min", "-3", "--a-max", "2.5")
    model = onnx.load(out)
    props = {p.key: p.value for p in model.metadata_props}
    assert props["rsu.source"] == str(checkpoint)
    assert (props["rsu.a_min"], props["rsu.a_max"]) == ("-3.0", "2.5")
    weight = next(i for i in model.graph.initializer if i.name == "conv1.relation_weight")
    np.testing.assert_array_equal(numpy_helper.to_array(weight), trained.conv1.relation_weight.detach().numpy())


def test_an_exported_model_is_a_checkpoint_and_metadata_can_be_added(exported: Path, tmp_path: Path) -> None:
    """A training run keeps each evaluation's ONNX file; exporting from one gives the same weights, with the
    source and the extra metadata given."""
    out = _export(tmp_path, "--checkpoint", str(exported), "--source", "train:paper:seed1:step5000",
                  "--meta", "rsu.train.step=5000", "--meta", "rsu.train.scenario=paper")
    model, original = onnx.load(out), onnx.load(exported)
    props = {p.key: p.value for p in model.metadata_props}
    assert props["rsu.source"] == "train:paper:seed1:step5000"
    assert (props["rsu.train.step"], props["rsu.train.scenario"]) == ("5000", "paper")
    weights = {i.name: numpy_helper.to_array(i) for i in original.graph.initializer}
    for initializer in model.graph.initializer:
        np.testing.assert_array_equal(numpy_helper.to_array(initializer), weights[initializer.name])
    with pytest.raises(SystemExit):
        _export(tmp_path, "--meta", "rsu.source=forged")
    with pytest.raises(SystemExit):
        _export(tmp_path, "--meta", "no-equals-sign")
    (tmp_path / "garbage.onnx").write_bytes(b"not a model")
    with pytest.raises(SystemExit, match="cannot load checkpoint"):
        _export(tmp_path, "--checkpoint", str(tmp_path / "garbage.onnx"))


def test_bad_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    checkpoint = tmp_path / "wrong.pt"
    torch.save({"node_encoder.weight": torch.zeros(64, 4)}, checkpoint)
    with pytest.raises(SystemExit, match="does not fit the actor") as caught:
        _export(tmp_path, "--checkpoint", str(checkpoint))
    assert "Missing key" in str(caught.value)
    assert not (tmp_path / "pareto.onnx").exists()


def test_atomic_write_replaces_whole_file_or_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "sub" / "file.bin"
    export.atomic_write_bytes(target, b"old")
    assert target.read_bytes() == b"old" and (target.stat().st_mode & 0o777) == 0o644

    def failing_replace(src: str, dst: str) -> None:
        raise OSError("simulated crash before rename")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="simulated"):
        export.atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"old"
    assert [p.name for p in target.parent.iterdir()] == ["file.bin"]  # temp file cleaned up


def test_verify_model_names_a_missing_initializer(exported: Path) -> None:
    model = onnx.load(exported)
    torch.manual_seed(3)
    actor = Actor().eval()
    export.verify_model(model, actor)  # the real export passes
    for init in model.graph.initializer:
        if init.name == "head.bias":
            init.name = "head.b"
    with pytest.raises(export.ExportError, match=r"initializer head\.bias is missing"):
        export.verify_model(model, actor)


def test_a_saturated_actor_exports(tmp_path: Path) -> None:
    """A trained actor often saturates (full throttle, full braking): onnxruntime's tanh may then overshoot ±1
    by an ulp, which the bounds check must tolerate (the export crashed a training run on it)."""
    torch.manual_seed(5)
    saturated = Actor()
    with torch.no_grad():
        # onnxruntime 1.31's tanh returns 1.0000002 at 8.28192 (measured: 2 628 of 2·10⁶ points in [-20, 20]
        # overshoot, first at 8.24); torch's returns 1.
        saturated.decoder.weight.zero_()
        saturated.decoder.bias.fill_(8.28192)
    checkpoint = tmp_path / "saturated.pt"
    torch.save(saturated.state_dict(), checkpoint)
    out = _export(tmp_path, "--checkpoint", str(checkpoint))
    rng = np.random.default_rng(7)
    scenes = [random_scene(rng, f"s{i}") for i in range(8)]
    report = export.compare_backends(saturated.eval(), out.read_bytes(), scenes)
    values = np.concatenate([np.asarray(v) for v in report.ort_outputs.values()])
    assert saturated.a_max < values.max() <= saturated.a_max + export.TOLERANCE
