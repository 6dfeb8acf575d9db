"""Adversarial ONNX models made from the shipped actor: what each proposes, that they keep the contract's
metadata, and that the harness loads and runs them on both backends with the shield and fallback on."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest

from model_export import adversarial, contract, scenes
from model_export.serve_client import repo_root

SHIPPED = repo_root() / "onnx" / "pareto.onnx"
HARNESS = repo_root() / "target" / "debug" / "sim-harness"
needs_harness = pytest.mark.skipif(not HARNESS.is_file(),
                                   reason=f"{HARNESS} is not built (`cargo build -p sim-harness`)")


@pytest.fixture(scope="module")
def shipped() -> onnx.ModelProto:
    return onnx.load(str(SHIPPED))


@pytest.fixture(scope="module")
def scene_list() -> list[scenes.Scene]:
    rng = np.random.default_rng(3)
    return [scenes.random_scene(rng, f"s{i}") for i in range(12)]


@pytest.mark.parametrize(("kind", "expected"), [("hold", 0.0), ("brake", contract.A_MIN),
                                                ("throttle", contract.A_MAX)])
def test_constant_adversaries_propose_their_constant(shipped: onnx.ModelProto, scene_list: list[scenes.Scene],
                                                     kind: str, expected: float) -> None:
    model = adversarial.edit(shipped, kind)
    for actions in adversarial.outputs(model, scene_list):
        assert actions.size > 0
        np.testing.assert_allclose(actions, expected, atol=adversarial.TOLERANCE)


def test_the_saturated_adversary_proposes_only_the_bounds_and_both(shipped: onnx.ModelProto,
                                                                   scene_list: list[scenes.Scene]) -> None:
    actions = np.concatenate(adversarial.outputs(adversarial.edit(shipped, "saturated"), scene_list))
    near = lambda bound: np.abs(actions - bound) <= adversarial.TOLERANCE  # noqa: E731
    assert np.all(near(contract.A_MIN) | near(contract.A_MAX))
    assert near(contract.A_MIN).any() and near(contract.A_MAX).any()  # follows the trained features, not a constant
    trained = np.concatenate(adversarial.outputs(shipped, scene_list))
    assert np.array_equal(trained > 0, near(contract.A_MAX))  # the sign of the trained proposal


def test_edits_touch_only_the_decoder_and_name_themselves(shipped: onnx.ModelProto) -> None:
    model = adversarial.edit(shipped, "brake")
    before = {t.name: t for t in shipped.graph.initializer}
    changed = [t.name for t in model.graph.initializer if t.SerializeToString() != before[t.name].SerializeToString()]
    assert sorted(changed) == [adversarial.DECODER_BIAS, adversarial.DECODER_WEIGHT]
    meta = {e.key: e.value for e in model.metadata_props}
    old = {e.key: e.value for e in shipped.metadata_props}
    assert meta[contract.META_SOURCE] == f"adversarial:brake of {old[contract.META_SOURCE]}"
    assert {k: v for k, v in meta.items() if k != contract.META_SOURCE} == \
        {k: v for k, v in old.items() if k != contract.META_SOURCE}
    with pytest.raises(adversarial.AdversarialError, match="unknown adversary"):
        adversarial.edit(shipped, "sleep")


def test_a_model_that_is_not_an_actor_is_refused(tmp_path: Path) -> None:
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    with pytest.raises(adversarial.AdversarialError, match=r"junk\.onnx"):
        adversarial.make(junk, tmp_path / "out")


@needs_harness
@pytest.mark.parametrize("backend", ["native", "tract"])
def test_the_harness_runs_an_edited_model_behind_the_shield_and_fallback(tmp_path: Path, backend: str) -> None:
    models = adversarial.make(SHIPPED, tmp_path, scene_count=2)
    outcome = adversarial.run_one(HARNESS, tmp_path / "run", "brake", backend, 1200.0, models["brake"],
                                  duration_s=60.0)
    assert outcome.collisions == 0 and outcome.stalled_at_s is None
    assert outcome.fallback_entries > 0  # an always-braking policy is taken over
    assert outcome.trips > 0
    record = json.loads((tmp_path / "run" / "run.json").read_text())
    assert record["liveness"]["enabled"] is True


@needs_harness
def test_a_rerun_sweep_reads_finished_runs_instead_of_rerunning_them(tmp_path: Path) -> None:
    calls = tmp_path / "calls"
    wrapper = tmp_path / "harness.sh"
    wrapper.write_text(f'#!/bin/sh\necho run >> "{calls}"\nexec "{HARNESS}" "$@"\n')
    wrapper.chmod(0o755)
    models = adversarial.make(SHIPPED, tmp_path, scene_count=2)
    first = adversarial.run_one(wrapper, tmp_path / "run", "hold", "native", 1200.0, models["hold"], duration_s=20.0)
    again = adversarial.run_one(wrapper, tmp_path / "run", "hold", "native", 1200.0, models["hold"], duration_s=20.0)
    assert again == first and calls.read_text().count("run") == 1
    longer = adversarial.run_one(wrapper, tmp_path / "run", "hold", "native", 1200.0, models["hold"], duration_s=30.0)
    assert longer.planned > first.planned and calls.read_text().count("run") == 2  # another command: rerun


@needs_harness
def test_the_cli_reports_a_failing_run(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "model_export.adversarial", "sweep",
                           "--model", str(tmp_path / "missing.onnx"), "--out", str(tmp_path), "--harness",
                           str(HARNESS)], capture_output=True, text=True, check=False)
    assert done.returncode == 1 and "missing.onnx" in done.stderr, done.stderr
