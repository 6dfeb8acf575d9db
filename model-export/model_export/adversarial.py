"""Adversarial ONNX models: the shipped actor with its decoder edited into a policy a broken or hostile model
could be, so that the RSU's liveness fallback and shield are tested through every loader path (the native
runtime reading weights out of the ONNX file, and tract running the file itself).

    python -m model_export.adversarial make  --model onnx/pareto.onnx --out results/adversarial
    python -m model_export.adversarial sweep --model onnx/pareto.onnx --out results/adversarial [--harness H]
        [--sumo traci|libsumo] [--backend native|tract]... [--duration S]

The actor ends in `a = mid + half·tanh(decoder(z))` (`networks.Actor`), with `decoder` a linear layer from the
head's 64 features to one scalar per vehicle. Editing only the decoder's initializers gives:

| kind | edit | proposal |
|---|---|---|
| `hold` | weight 0, bias atanh(−mid/half) | 0 m/s² for every vehicle |
| `brake` | weight 0, bias −`SATURATE` | `a_min` |
| `throttle` | weight 0, bias +`SATURATE` | `a_max` |
| `saturated` | weight and bias × `GAIN` | `a_min` or `a_max` per vehicle, by the sign of the trained decoder's output |

The rest of the graph and every `rsu.*` metadata key are kept, so the files pass the tensor contract's checks;
`rsu.source` names the edit and the model it was made from. `make` writes the four files and checks each with
onnxruntime on random valid scenes. `sweep` runs each (and the runtime's own `noise` and `omega-flip`
adversaries, `sim-harness run --adversary`) in SUMO with the shield and the liveness fallback on, at 1200 and
2400 veh/h, 1800 s, seed 11, ω 0.5, for both backends, and writes `adversarial.json` and `adversarial.md` (the
table of docs/liveness.md): vehicles planned, departed and served, mean travel time, collisions, stall and
fallback entries. Nothing here judges the runs; the figures are the harness's `run.json`.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import onnx
from onnx import numpy_helper

from model_export import contract, export, scenes
from model_export.env import default_harness

KINDS: Final[tuple[str, ...]] = ("hold", "brake", "throttle", "saturated")
RUNTIME_ADVERSARIES: Final[tuple[str, ...]] = ("noise", "omega-flip")
"""`sim-harness run --adversary` policies that an initializer edit cannot express (per-step randomness, a
dependence on ω); `omega-flip` wraps `--model`."""
DECODER_WEIGHT: Final[str] = "decoder.weight"
DECODER_BIAS: Final[str] = "decoder.bias"
SATURATE: Final[float] = 30.0
"""A pre-tanh value whose tanh is ±1 exactly in float32."""
GAIN: Final[float] = 1.0e4
"""How far `saturated` scales the decoder: any trained pre-tanh output above 1e-3 in magnitude saturates."""
TOLERANCE: Final[float] = 1e-5
"""m/s²: how far from its target an edited model's proposal may be (float32 rounding of the bias's tanh)."""
DEMANDS: Final[tuple[float, ...]] = (1200.0, 2400.0)
DURATION_S: Final[float] = 1800.0
SEED: Final[int] = 11
OMEGA: Final[float] = 0.5


class AdversarialError(RuntimeError):
    """A model cannot be edited (not this project's actor), or a sweep run failed; the message says which."""


def _initializer(model: onnx.ModelProto, name: str) -> onnx.TensorProto:
    for tensor in model.graph.initializer:
        if tensor.name == name:
            return tensor
    raise AdversarialError(f"the model has no initializer {name!r}: not an actor of the tensor contract")


def _metadata(model: onnx.ModelProto) -> dict[str, str]:
    return {entry.key: entry.value for entry in model.metadata_props}


def edit(base: onnx.ModelProto, kind: str) -> onnx.ModelProto:
    """`base` with its decoder edited into the adversary `kind` (one of `KINDS`)."""
    if kind not in KINDS:
        raise AdversarialError(f"unknown adversary {kind!r}; one of {', '.join(KINDS)}")
    meta = _metadata(base)
    try:
        a_min, a_max = float(meta[contract.META_A_MIN]), float(meta[contract.META_A_MAX])
    except (KeyError, ValueError):
        raise AdversarialError(f"the model lacks numeric {contract.META_A_MIN} / {contract.META_A_MAX} metadata") \
            from None
    mid, half = 0.5 * (a_max + a_min), 0.5 * (a_max - a_min)
    model = onnx.ModelProto()
    model.CopyFrom(base)
    weight_proto, bias_proto = _initializer(model, DECODER_WEIGHT), _initializer(model, DECODER_BIAS)
    weight, bias = numpy_helper.to_array(weight_proto).copy(), numpy_helper.to_array(bias_proto).copy()
    if kind == "saturated":
        weight, bias = weight * GAIN, bias * GAIN
    else:
        weight = np.zeros_like(weight)
        pre_tanh = {"hold": math.atanh(-mid / half), "brake": -SATURATE, "throttle": SATURATE}[kind]
        bias = np.full_like(bias, pre_tanh)
    weight_proto.CopyFrom(numpy_helper.from_array(weight.astype(np.float32), DECODER_WEIGHT))
    bias_proto.CopyFrom(numpy_helper.from_array(bias.astype(np.float32), DECODER_BIAS))
    export.replace_metadata(model, {contract.META_SOURCE:
                                    f"adversarial:{kind} of {meta.get(contract.META_SOURCE, 'an unnamed model')}"})
    return model


def outputs(model: onnx.ModelProto, scene_list: Sequence[scenes.Scene]) -> list[np.ndarray]:
    """The model's accelerations on each scene (onnxruntime), real vehicles only."""
    session = export.onnxruntime_session(model.SerializeToString())
    result = []
    for scene in scene_list:
        feeds = scene.inputs()
        (acceleration,) = session.run([contract.OUTPUT_NAME], feeds)
        result.append(np.asarray(acceleration)[0][feeds["node_mask"][0] > 0])
    return result


def check(model: onnx.ModelProto, kind: str, scene_list: Sequence[scenes.Scene]) -> None:
    """Raises unless `model` proposes what `kind` says on every vehicle of every scene."""
    meta = _metadata(model)
    a_min, a_max = float(meta[contract.META_A_MIN]), float(meta[contract.META_A_MAX])
    expected = {"hold": 0.0, "brake": a_min, "throttle": a_max}
    for index, actions in enumerate(outputs(model, scene_list)):
        if kind == "saturated":
            # onnxruntime's tanh may overshoot ±1 by an ulp when saturated (the runtime clamps into the bounds)
            off = actions[(np.abs(actions - a_min) > TOLERANCE) & (np.abs(actions - a_max) > TOLERANCE)]
            if off.size:
                raise AdversarialError(f"saturated: scene {index} has unsaturated proposals {off[:4]}")
        elif not np.all(np.abs(actions - expected[kind]) <= TOLERANCE):
            raise AdversarialError(f"{kind}: scene {index} proposes {actions[:4]}, not {expected[kind]}")


def make(base_path: Path, out: Path, scene_count: int = 16, seed: int = 0) -> dict[str, Path]:
    """Write `out/<kind>.onnx` for every kind, each checked on `scene_count` random valid scenes."""
    try:
        base = onnx.load(str(base_path))
    except Exception as error:  # onnx raises protobuf's DecodeError and OSError alike
        raise AdversarialError(f"{base_path}: not a readable ONNX model: {error}") from None
    rng = np.random.default_rng(seed)
    scene_list = [scenes.random_scene(rng, f"random{i}") for i in range(scene_count)]
    written = {}
    for kind in KINDS:
        model = edit(base, kind)
        check(model, kind, scene_list)
        path = out / f"{kind}.onnx"
        export.atomic_write_bytes(path, model.SerializeToString())
        written[kind] = path
    return written


@dataclass(frozen=True)
class Outcome:
    """One sweep run, from its `run.json`."""

    policy: str
    backend: str
    demand_veh_h: float
    planned: int
    departed: int
    trips: int
    mean_travel_time_s: float | None
    collisions: int
    stalled_at_s: float | None
    fallback_entries: int

    @property
    def served(self) -> float:
        return self.trips / self.planned if self.planned else math.nan


def run_one(harness: Path, out: Path, policy: str, backend: str, demand: float, model: Path,
            duration_s: float = DURATION_S, sumo: str = "traci") -> Outcome:
    """`sim-harness run` of one policy (an edited model, or a runtime adversary wrapping `model`). A run whose
    `out` already holds the `run.json` of the same command and model bytes is read, not rerun, so an interrupted
    sweep resumes."""
    command = [str(harness), "run", "--scenario", "paper", "--demand", f"{demand:g}", "--duration",
               f"{duration_s:g}", "--seed", str(SEED), "--omega", str(OMEGA), "--shield", "on", "--liveness", "on",
               "--backend", backend, "--sumo", sumo, "--out", str(out), "--model", str(model)]
    if policy in RUNTIME_ADVERSARIES:
        command += ["--adversary", policy]
    try:
        model_digest = hashlib.sha256(model.read_bytes()).hexdigest()
    except OSError as error:
        raise AdversarialError(f"{model}: {error}") from None
    key = {"command": command, "model_sha256": model_digest}
    done_marker = out / "adversarial-run.json"
    finished = done_marker.is_file() and json.loads(done_marker.read_text()) == key
    if not finished:
        done = subprocess.run(command, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            raise AdversarialError(f"{' '.join(command)} exited {done.returncode}: {done.stderr.strip()[-2000:]}")
        export.atomic_write_bytes(done_marker, (json.dumps(key, indent=2) + "\n").encode())
    record: dict[str, Any] = json.loads((out / "run.json").read_text())
    return Outcome(policy=policy, backend=backend, demand_veh_h=demand, planned=record["planned"],
                   departed=record["departed"], trips=record["trips"],
                   mean_travel_time_s=record["mean_travel_time_s"], collisions=record["collisions"],
                   stalled_at_s=record["stalled_at_s"], fallback_entries=record["liveness"]["fallback_entries"])


def table(outcomes: Sequence[Outcome]) -> str:
    """The markdown table of docs/liveness.md."""
    lines = ["| policy | backend | veh/h | planned | departed | trips (served) | mean travel time | collisions | "
             "stall | fallback entries |", "|---|---|---:|---:|---:|---:|---:|---:|---|---:|"]
    for o in outcomes:
        travel = "–" if o.mean_travel_time_s is None else f"{o.mean_travel_time_s:.1f} s"
        stall = "none" if o.stalled_at_s is None else f"at {o.stalled_at_s:.0f} s"
        lines.append(f"| `{o.policy}` | {o.backend} | {o.demand_veh_h:.0f} | {o.planned} | {o.departed} | "
                     f"{o.trips} ({100 * o.served:.1f} %) | {travel} | {o.collisions} | {stall} | "
                     f"{o.fallback_entries} |")
    return "\n".join(lines) + "\n"


def sweep(base_path: Path, out: Path, harness: Path, backends: Sequence[str] = ("native", "tract"),
          duration_s: float = DURATION_S, sumo: str = "traci") -> list[Outcome]:
    """Every adversary at every demand on every backend (the runtime adversaries on the native one); finished
    runs are kept and reused when the sweep is rerun."""
    models = make(base_path, out)
    outcomes = []
    for demand in DEMANDS:
        for policy in (*KINDS, *RUNTIME_ADVERSARIES):
            for backend in backends if policy in KINDS else ("native",):
                model = models.get(policy, base_path)
                where = out / "runs" / f"{policy}-{backend}-{demand:.0f}"
                outcome = run_one(harness, where, policy, backend, demand, model, duration_s, sumo)
                print(f"{policy} {backend} {demand:.0f} veh/h: {outcome.trips}/{outcome.planned} served, "
                      f"{outcome.collisions} collisions, stall {outcome.stalled_at_s}", flush=True)
                outcomes.append(outcome)
    export.atomic_write_bytes(out / "adversarial.json",
                              (json.dumps([asdict(o) for o in outcomes], indent=2) + "\n").encode())
    export.atomic_write_bytes(out / "adversarial.md", table(outcomes).encode())
    return outcomes


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m model_export.adversarial", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    for name, text in (("make", "write the edited models"), ("sweep", "make them and run every adversary in SUMO")):
        sub = commands.add_parser(name, help=text)
        sub.add_argument("--model", type=Path, default=Path("onnx/pareto.onnx"), help="the actor to edit")
        sub.add_argument("--out", type=Path, default=Path("results/adversarial"))
        if name == "sweep":
            sub.add_argument("--harness", type=Path, default=None,
                             help="sim-harness binary (default $SIM_HARNESS, else target/release/sim-harness)")
            sub.add_argument("--duration", type=float, default=DURATION_S, help="simulated s per run")
            sub.add_argument("--backend", action="append", choices=("native", "tract"), default=None,
                             help="backends for the edited models (default both)")
            sub.add_argument("--sumo", choices=("traci", "libsumo"), default="traci",
                             help="how the harness runs SUMO (libsumo needs a harness built with it)")
    args = parser.parse_args(argv)
    if args.command == "sweep" and not (math.isfinite(args.duration) and args.duration > 0):
        parser.error(f"--duration must be a positive number of seconds, got {args.duration}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        if args.command == "make":
            for kind, path in make(args.model, args.out).items():
                print(f"{kind}: {path}")
        else:
            harness = args.harness if args.harness is not None else default_harness()
            sweep(args.model, args.out, harness, tuple(args.backend or ("native", "tract")), args.duration,
                  args.sumo)
            print(f"wrote {args.out / 'adversarial.md'} and adversarial.json")
    except AdversarialError as error:
        print(f"adversarial: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
