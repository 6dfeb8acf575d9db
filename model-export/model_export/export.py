"""Export the actor to `onnx/pareto.onnx` and record golden outputs.

    python -m model_export.export [--seed 0] [--out onnx/pareto.onnx] [--golden-scenes onnx/golden/scenes.json]
                                  [--golden-out onnx/golden/outputs.json] [--checkpoint PATH]
                                  [--source TEXT] [--meta KEY=VALUE ...]

Steps, each of which fails loudly (non-zero exit, one clear line) rather than writing a doubtful artefact:

1. build the actor: from a checkpoint's state_dict (a torch file, or an exported ONNX file, whose initializers
   carry the state_dict's names and values), or a seeded init;
2. trace it with the TorchScript exporter (`dynamo=False`): that exporter names every initializer after its
   state_dict key, which the contract's parameter names rely on; the dynamo exporter may rename or lift them;
3. check the graph: input/output names and shapes, every contract initializer present with its shape and the
   actor's exact values, no other initializers, no Scatter*/NonZero ops, `onnx.checker` with full_check;
4. compare torch with onnxruntime (one thread) on random valid scenes and, when it exists, on the golden
   scenes file written by the Rust `golden-scenes` tool;
5. only then write the ONNX file and the golden outputs, each atomically (temp file + os.replace), so a failed
   or interrupted export never leaves a half-written or unchecked file where the Rust side reads it.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import os
import sys
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from google.protobuf.message import DecodeError
from onnx import numpy_helper

from model_export import contract
from model_export.networks import Actor
from model_export.scenes import Scene, SceneError, load_scenes, random_scene

TOLERANCE = 1e-5
"""Max abs difference allowed between torch and onnxruntime, m/s²."""
RANDOM_PARITY_SCENES = 8
"""Random scenes checked on every export, so parity is tested even before golden scenes exist."""


class ExportError(RuntimeError):
    """The export cannot produce a model that meets the contract; the message says why."""


@dataclass(frozen=True)
class ParityReport:
    """Per-scene outputs of both backends and the largest difference seen."""

    torch_outputs: dict[str, list[float]]
    ort_outputs: dict[str, list[float]]
    max_abs_diff: float


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m model_export.export", description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="torch seed of the initial weights (default 0)")
    parser.add_argument("--out", type=Path, default=Path("onnx/pareto.onnx"))
    parser.add_argument("--golden-scenes", type=Path, default=Path("onnx/golden/scenes.json"))
    parser.add_argument("--golden-out", type=Path, default=Path("onnx/golden/outputs.json"))
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="a torch file holding the actor's state_dict, or an ONNX file this exporter wrote "
                             "(its weights; e.g. a training run's evals/step<N>/actor.onnx) (default: seeded init)")
    parser.add_argument("--source", default=None,
                        help="the rsu.source metadata value (default: the checkpoint's path, or seeded-init)")
    parser.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE",
                        help="extra metadata, e.g. rsu.train.step=245000 (repeatable; the rsu.* keys the loaders "
                             "read are set by the exporter and cannot be given here)")
    parser.add_argument("--a-min", type=float, default=contract.A_MIN, help="lower action bound, m/s²")
    parser.add_argument("--a-max", type=float, default=contract.A_MAX, help="upper action bound, m/s²")
    args = parser.parse_args(argv)
    extra: dict[str, str] = {}
    for item in args.meta:
        key, sep, value = item.partition("=")
        if not sep or not key:
            parser.error(f"--meta {item!r}: expected KEY=VALUE")
        if key in RESERVED_METADATA:
            parser.error(f"--meta {key}: set by the exporter itself")
        extra[key] = value
    args.meta = extra
    return args


RESERVED_METADATA = (contract.META_CONTRACT_VERSION, contract.META_N_MAX, contract.META_RELATIONS, contract.META_A_MIN,
                     contract.META_A_MAX, contract.META_SEED, contract.META_SOURCE)


def load_state_dict(checkpoint: Path) -> dict[str, torch.Tensor]:
    """The actor's state_dict from a torch file, or from the initializers of an ONNX file this exporter wrote."""
    if checkpoint.suffix == ".onnx":
        try:
            model = onnx.load(str(checkpoint))
        except (OSError, ValueError, DecodeError) as error:
            raise ExportError(f"cannot load checkpoint {checkpoint}: {error}") from None
        return {init.name: torch.from_numpy(numpy_helper.to_array(init).copy()) for init in model.graph.initializer}
    try:
        state_dict = torch.load(checkpoint, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, ValueError, EOFError) as error:
        raise ExportError(f"cannot load checkpoint {checkpoint}: {error}") from None
    if not isinstance(state_dict, dict):
        raise ExportError(f"checkpoint {checkpoint}: expected a state_dict, got {type(state_dict).__name__}")
    return state_dict


def build_actor(seed: int, checkpoint: Path | None, a_min: float, a_max: float) -> tuple[Actor, str]:
    """The actor in eval mode and its provenance string for `rsu.source`."""
    torch.manual_seed(seed)
    actor = Actor(a_min=a_min, a_max=a_max)
    source = contract.SOURCE_SEEDED_INIT
    if checkpoint is not None:
        state_dict = load_state_dict(checkpoint)
        try:
            actor.load_state_dict(state_dict, strict=True)
        except RuntimeError as error:  # missing/unexpected keys or shape mismatches, listed by torch
            raise ExportError(f"checkpoint {checkpoint} does not fit the actor: {error}") from None
        source = str(checkpoint)
    return actor.eval(), source


def example_inputs() -> tuple[torch.Tensor, ...]:
    """Fixed-shape inputs for tracing; a real-looking scene so no branch of the trace sees degenerate data."""
    scene = random_scene(np.random.default_rng(0), "trace", vehicles=contract.N_MAX // 2)
    return tuple(torch.from_numpy(array) for array in scene.inputs().values())


def trace_to_onnx(actor: Actor) -> onnx.ModelProto:
    """Trace the actor's dense forward pass into an opset-17 ModelProto (in memory, nothing written)."""
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        # dynamo=False is deliberate (see the module docstring); its deprecation notice is not news.
        warnings.filterwarnings("ignore", message="You are using the legacy TorchScript-based ONNX export",
                                category=DeprecationWarning)
        warnings.filterwarnings("ignore", message="The feature will be removed", category=DeprecationWarning)
        with torch.no_grad():
            torch.onnx.export(
                actor,
                example_inputs(),
                buffer,  # type: ignore[arg-type]  # torch's stub says a path; a binary file object works (documented)
                dynamo=False,
                opset_version=contract.OPSET,
                do_constant_folding=False,  # folding could merge or rename the parameter initializers
                input_names=list(contract.INPUT_NAMES),
                output_names=[contract.OUTPUT_NAME],
                dynamic_axes=None,  # fixed shapes: batch 1, N = 32
            )
    return onnx.load_from_string(buffer.getvalue())


def doc_string(actor: Actor, seed: int, source: str) -> str:
    """`ModelProto.doc_string`: what the model is, its contract and what ω means, for a person reading the file
    in an ONNX tool."""
    n, r = contract.N_MAX, contract.RELATIONS
    return (
        f"RSU intersection actor: an omega-conditioned relational graph network (2 RGCN layers, hidden width "
        f"{contract.HIDDEN}) that advises one longitudinal acceleration per vehicle at an unsignalised "
        f"intersection, the policy of omega-conditioned multi-objective TD3. Tensor contract version "
        f"{contract.CONTRACT_VERSION} (onnx/README.md; metadata rsu.contract_version): inputs node_features [1, {n}, "
        f"{contract.NODE_FEATURES}] ([s, v, a, k] per vehicle slot), node_mask [1, {n}], adjacency "
        f"[1, {r}, {n}, {n}] (edge j -> i of relation r), edge_features [1, {n}, {n}, {contract.EDGE_FEATURES}] "
        f"([1/d, chi/pi]), omega [1, 1]; output {contract.OUTPUT_NAME} [1, {n}], m/s^2 in "
        f"[{actor.a_min!r}, {actor.a_max!r}] (rsu.a_min, rsu.a_max), exactly 0 in padding slots. "
        f"omega in [0, 1] is the trade-off the policy is asked for: training maximises the return of "
        f"R_omega = omega * R_eff + (1 - omega) * R_env + R_saf, so omega = 1 favours efficiency (speed) and "
        f"omega = 0 the environment (CO2), with safety weighted fully at every omega. "
        f"Weights: {source} (seed {seed}; rsu.source, rsu.seed)."
    )


def replace_metadata(model: onnx.ModelProto, values: dict[str, str]) -> None:
    """Set `values` in the model's metadata, replacing earlier entries of those keys and keeping the others."""
    kept = [prop for prop in model.metadata_props if prop.key not in values]
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    for key, value in values.items():
        model.metadata_props.add(key=key, value=value)


def set_metadata(model: onnx.ModelProto, actor: Actor, seed: int, source: str,
                 extra: dict[str, str] | None = None) -> None:
    """Write the `rsu.*` metadata the Rust loaders read, and any `extra` keys (replacing earlier values of those
    keys); and the ModelProto's own `domain`, `model_version` and `doc_string`, which ONNX tools show."""
    values = {
        **(extra or {}),
        contract.META_CONTRACT_VERSION: str(contract.CONTRACT_VERSION),
        contract.META_N_MAX: str(contract.N_MAX),
        contract.META_RELATIONS: str(contract.RELATIONS),
        contract.META_A_MIN: repr(actor.a_min),  # repr of a float is a decimal like "-5.0"
        contract.META_A_MAX: repr(actor.a_max),
        contract.META_SEED: str(seed),
        contract.META_SOURCE: source,
    }
    replace_metadata(model, values)
    model.domain = contract.MODEL_DOMAIN
    model.model_version = contract.MODEL_VERSION
    model.doc_string = doc_string(actor, seed, source)


def _value_info_shape(info: onnx.ValueInfoProto) -> tuple[int | str, ...]:
    dims = info.type.tensor_type.shape.dim
    return tuple(dim.dim_value if dim.HasField("dim_value") else (dim.dim_param or "?") for dim in dims)


def op_types(model: onnx.ModelProto) -> list[str]:
    """The distinct op types of the main graph, sorted."""
    return sorted({node.op_type for node in model.graph.node})


def verify_model(model: onnx.ModelProto, actor: Actor) -> None:
    """Check the graph against the contract; raise ExportError listing every problem found."""
    problems: list[str] = []
    float_type = onnx.TensorProto.FLOAT

    inputs = list(model.graph.input)
    if [i.name for i in inputs] != list(contract.INPUT_NAMES):
        problems.append(f"graph inputs are {[i.name for i in inputs]}, expected {list(contract.INPUT_NAMES)}")
    for info in inputs:
        expected = contract.INPUT_SHAPES.get(info.name)
        if expected is not None and _value_info_shape(info) != expected:
            problems.append(f"input {info.name}: shape {list(_value_info_shape(info))}, expected {list(expected)}")
        if info.type.tensor_type.elem_type != float_type:
            problems.append(f"input {info.name}: element type is not float32")
    outputs = list(model.graph.output)
    if [o.name for o in outputs] != [contract.OUTPUT_NAME]:
        problems.append(f"graph outputs are {[o.name for o in outputs]}, expected [{contract.OUTPUT_NAME!r}]")
    elif _value_info_shape(outputs[0]) != contract.OUTPUT_SHAPE:
        problems.append(f"output shape {list(_value_info_shape(outputs[0]))}, expected {list(contract.OUTPUT_SHAPE)}")

    initializers = {init.name: init for init in model.graph.initializer}
    state_dict = actor.state_dict()
    for name, shape in contract.PARAMETER_SHAPES.items():
        init = initializers.get(name)
        if init is None:
            problems.append(f"initializer {name} is missing")
            continue
        if tuple(init.dims) != shape:
            problems.append(f"initializer {name}: shape {list(init.dims)}, expected {list(shape)}")
        elif init.data_type != float_type:
            problems.append(f"initializer {name}: element type is not float32")
        elif not np.array_equal(numpy_helper.to_array(init), state_dict[name].numpy()):
            problems.append(f"initializer {name}: values differ from the actor's parameter")
    extra = sorted(set(initializers) - set(contract.PARAMETER_SHAPES))
    if extra:
        problems.append(f"initializers outside the contract: {extra}")

    forbidden = [op for op in op_types(model) if op.startswith(contract.FORBIDDEN_OP_PREFIXES)]
    if forbidden:
        problems.append(f"forbidden ops in the graph: {forbidden}")

    if problems:
        raise ExportError("exported graph breaks the contract:\n  " + "\n  ".join(problems))
    try:
        onnx.checker.check_model(model, full_check=True)
    except (onnx.checker.ValidationError, onnx.shape_inference.InferenceError) as error:
        raise ExportError(f"onnx.checker rejected the exported model: {error}") from None


def onnxruntime_session(model_bytes: bytes) -> ort.InferenceSession:
    """A single-threaded CPU session: deterministic reduction order, reproducible golden numbers."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(model_bytes, sess_options=options, providers=["CPUExecutionProvider"])


def compare_backends(actor: Actor, model_bytes: bytes, scenes: Sequence[Scene],
                     tolerance: float = TOLERANCE) -> ParityReport:
    """Run torch and onnxruntime on every scene; raise ExportError naming the first scene out of tolerance."""
    session = onnxruntime_session(model_bytes)
    torch_outputs: dict[str, list[float]] = {}
    ort_outputs: dict[str, list[float]] = {}
    max_abs_diff = 0.0
    for scene in scenes:
        feeds = scene.inputs()
        with torch.no_grad():
            from_torch = actor(*(torch.from_numpy(feeds[name]) for name in contract.INPUT_NAMES)).numpy()
        (from_ort,) = session.run([contract.OUTPUT_NAME], feeds)
        if from_ort.shape != contract.OUTPUT_SHAPE or from_ort.dtype != np.float32:
            raise ExportError(f"scene {scene.name!r}: onnxruntime returned {from_ort.dtype} {list(from_ort.shape)}")
        diff = float(np.max(np.abs(from_torch.astype(np.float64) - from_ort.astype(np.float64))))
        if not diff <= tolerance:  # also catches NaN
            slot = int(np.argmax(np.abs(from_torch - from_ort)))
            raise ExportError(
                f"scene {scene.name!r}: torch and onnxruntime differ by {diff:.3e} > {tolerance:.0e} "
                f"(slot {slot}: torch {from_torch[0, slot]!r}, onnxruntime {from_ort[0, slot]!r})"
            )
        # A saturated tanh may overshoot ±1 by an ulp in onnxruntime's fast approximation, so the bounds get the
        # parity tolerance (the runtime clamps advice into them anyway); padding must be exactly 0.
        out_of_range = ((from_ort < actor.a_min - tolerance) | (from_ort > actor.a_max + tolerance)
                        | ((feeds["node_mask"] == 0) & (from_ort != 0)))
        if np.any(out_of_range):
            raise ExportError(f"scene {scene.name!r}: output outside [a_min, a_max] or non-zero in a padding slot")
        max_abs_diff = max(max_abs_diff, diff)
        torch_outputs[scene.name] = [float(v) for v in from_torch[0].astype(np.float32)]
        ort_outputs[scene.name] = [float(v) for v in from_ort[0].astype(np.float32)]
    return ParityReport(torch_outputs, ort_outputs, max_abs_diff)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that readers see either the old file or the complete new one.

    The temp file lives in the target's directory because os.replace is only atomic within one file system.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, temp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.chmod(temp_name, 0o644)  # mkstemp makes 0600; these are shared, committed artefacts
        os.replace(temp_name, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temp_name)
        raise


def golden_document(model_name: str, model_bytes: bytes, report: ParityReport) -> dict[str, object]:
    return {
        "contract_version": contract.CONTRACT_VERSION,
        "model": model_name,
        "model_sha256": hashlib.sha256(model_bytes).hexdigest(),
        "torch": report.torch_outputs,
        "onnxruntime": report.ort_outputs,
    }


def run(args: argparse.Namespace) -> None:
    actor, source = build_actor(args.seed, args.checkpoint, args.a_min, args.a_max)
    source = args.source or source
    model = trace_to_onnx(actor)
    set_metadata(model, actor, args.seed, source, args.meta)
    verify_model(model, actor)
    model_bytes = model.SerializeToString()

    rng = np.random.default_rng(args.seed)
    random_scenes = [random_scene(rng, f"random-{index}") for index in range(RANDOM_PARITY_SCENES)]
    random_report = compare_backends(actor, model_bytes, random_scenes)

    golden_scenes = load_scenes(args.golden_scenes) if args.golden_scenes.exists() else None
    golden_report = compare_backends(actor, model_bytes, golden_scenes) if golden_scenes else None

    atomic_write_bytes(args.out, model_bytes)
    print(f"wrote {args.out} ({len(model_bytes)} bytes, sha256 {hashlib.sha256(model_bytes).hexdigest()}, "
          f"source {source}, seed {args.seed})")
    print(f"ops: {', '.join(op_types(model))}")
    print(f"random parity: {len(random_scenes)} scenes, max |torch - onnxruntime| = {random_report.max_abs_diff:.3e}")
    if golden_scenes is None or golden_report is None:
        print(f"note: {args.golden_scenes} not found; golden outputs not written "
              f"(run `cargo run -p sim-harness -- golden-scenes`, then export again)")
        return
    document = golden_document(args.out.name, model_bytes, golden_report)
    atomic_write_bytes(args.golden_out, (json.dumps(document, indent=2) + "\n").encode("utf-8"))
    print(f"golden: {len(golden_scenes)} scenes, max |torch - onnxruntime| = {golden_report.max_abs_diff:.3e}; "
          f"wrote {args.golden_out}")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; contract and input problems exit with status 1 and one readable message."""
    args = parse_args(argv)
    try:
        run(args)
    except (ExportError, SceneError) as error:
        raise SystemExit(f"model_export.export: error: {error}") from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
