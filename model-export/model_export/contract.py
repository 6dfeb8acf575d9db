"""Constants of the tensor contract of `pareto.onnx` (onnx/README.md, contract version 1).

Everything the export checks against lives here, in one place, so that a change of the contract is one edit
and the README table can be compared line by line with this file.
"""

from __future__ import annotations

from typing import Final

CONTRACT_VERSION: Final[int] = 1
N_MAX: Final[int] = 32
"""Vehicle slots per scene."""
RELATIONS: Final[int] = 8
"""`r = 4·rel + fuel`, rel 0 = same lane, 1 = crossing; fuel = 2·k(source) + k(target)."""
NODE_FEATURES: Final[int] = 4
"""`[s, v, ã, k]` per slot."""
EDGE_FEATURES: Final[int] = 2
"""`[1/d, χ/π]` per edge, in the receiving vehicle's frame."""
HIDDEN: Final[int] = 64
EDGE_HIDDEN: Final[int] = 32
A_MIN: Final[float] = -5.0
A_MAX: Final[float] = 5.0

OPSET: Final[int] = 17

# Input order is the order of `Actor.forward_dense`'s arguments; the ONNX graph inputs follow it.
INPUT_SHAPES: Final[dict[str, tuple[int, ...]]] = {
    "node_features": (1, N_MAX, NODE_FEATURES),
    "node_mask": (1, N_MAX),
    "adjacency": (1, RELATIONS, N_MAX, N_MAX),
    "edge_features": (1, N_MAX, N_MAX, EDGE_FEATURES),
    "omega": (1, 1),
}
INPUT_NAMES: Final[tuple[str, ...]] = tuple(INPUT_SHAPES)
OUTPUT_NAME: Final[str] = "acceleration"
OUTPUT_SHAPE: Final[tuple[int, ...]] = (1, N_MAX)

# Initializer names and shapes (torch layout, out × in). The Rust side looks parameters up by these names.
PARAMETER_SHAPES: Final[dict[str, tuple[int, ...]]] = {
    "node_encoder.weight": (HIDDEN, NODE_FEATURES),
    "node_encoder.bias": (HIDDEN,),
    "edge_encoder.weight": (EDGE_HIDDEN, EDGE_FEATURES),
    "edge_encoder.bias": (EDGE_HIDDEN,),
    "omega_encoder.weight": (HIDDEN, 2),
    "omega_encoder.bias": (HIDDEN,),
    "conv1.self_weight": (HIDDEN, HIDDEN),
    "conv1.relation_weight": (RELATIONS, HIDDEN, HIDDEN + EDGE_HIDDEN),
    "conv1.bias": (HIDDEN,),
    "conv2.root_weight": (HIDDEN, HIDDEN),
    "conv2.relation_weight": (RELATIONS, HIDDEN, HIDDEN),
    "conv2.bias": (HIDDEN,),
    "head.weight": (HIDDEN, 2 * HIDDEN),
    "head.bias": (HIDDEN,),
    "decoder.weight": (1, HIDDEN),
    "decoder.bias": (1,),
}
PARAMETER_COUNT: Final[int] = 99_169
"""Stated in the README; a cross-check that PARAMETER_SHAPES matches the table."""

# Ops that would mean the dense formulation leaked data-dependent indexing into the graph: the fixed-shape
# runtimes (tract, native) are written against a scatter-free graph.
FORBIDDEN_OP_PREFIXES: Final[tuple[str, ...]] = ("Scatter", "NonZero")

# ONNX metadata_props keys.
META_CONTRACT_VERSION: Final[str] = "rsu.contract_version"
META_N_MAX: Final[str] = "rsu.n_max"
META_RELATIONS: Final[str] = "rsu.relations"
META_A_MIN: Final[str] = "rsu.a_min"
META_A_MAX: Final[str] = "rsu.a_max"
META_SEED: Final[str] = "rsu.seed"
META_SOURCE: Final[str] = "rsu.source"
SOURCE_SEEDED_INIT: Final[str] = "seeded-init"

# ModelProto fields that ONNX tools (Netron, onnx.load, onnxruntime's modelmeta) show.
MODEL_DOMAIN: Final[str] = "rsu"
"""`ModelProto.domain`: the namespace of this project's models, as the `rsu.*` metadata keys use it."""
MODEL_VERSION: Final[int] = 1
"""`ModelProto.model_version`: the version of the exported graph (the network of onnx/README.md under contract
`CONTRACT_VERSION`). Bumped when the architecture or the contract changes; models of the same graph but other
weights share it (`rsu.source` and `rsu.seed` tell them apart)."""
