"""The compact typed graph of one observation, as `sim-harness serve` sends it (sim-harness/PROTOCOL.md).

This is the unit the learner stores and batches: node features per slot and an edge list with relation ids and
edge features. The harness builds it (`rsu_runtime::graph`); nothing here derives edges or features, it only
carries and checks them. The dense tensor contract of `onnx/README.md` follows from it (`to_dense`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from model_export import contract

EDGE_DTYPE = np.dtype([("src", "u1"), ("dst", "u1"), ("rel", "u1"), ("feat", "<f4", (contract.EDGE_FEATURES,))])
"""One edge on the wire: source slot, target slot, relation id, `[1/d, χ/π]` (11 bytes, no padding)."""


@dataclass(frozen=True)
class CompactGraph:
    """One observation: `nodes[n, 4]` (`[s, v, ã, k]` per slot), `edges[m]` of `EDGE_DTYPE`, and ω.

    Edge `e` runs from slot `edges["src"][e]` to slot `edges["dst"][e]` with relation `edges["rel"][e]`.
    """

    nodes: np.ndarray
    edges: np.ndarray
    omega: float

    @property
    def num_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def num_edges(self) -> int:
        return int(self.edges.shape[0])

    def validate(self) -> None:
        """Raise ValueError naming the first thing wrong (a harness bug or a corrupt buffer, never silent)."""
        if self.nodes.dtype != np.float32 or self.nodes.ndim != 2 or self.nodes.shape[1] != contract.NODE_FEATURES:
            raise ValueError(f"nodes: expected float32 [n, {contract.NODE_FEATURES}], got {self.nodes.dtype} "
                             f"{list(self.nodes.shape)}")
        if self.num_nodes > contract.N_MAX:
            raise ValueError(f"nodes: {self.num_nodes} vehicles, more than N_MAX = {contract.N_MAX}")
        if self.edges.dtype != EDGE_DTYPE or self.edges.ndim != 1:
            raise ValueError(f"edges: expected a 1-d array of EDGE_DTYPE, got {self.edges.dtype} "
                             f"{list(self.edges.shape)}")
        if not np.isfinite(self.nodes).all():
            raise ValueError("nodes: non-finite feature")
        if not np.isfinite(self.edges["feat"]).all():
            raise ValueError("edges: non-finite feature")
        for slot in ("src", "dst"):
            if self.num_edges and int(self.edges[slot].max()) >= self.num_nodes:
                raise ValueError(f"edges: {slot} slot {int(self.edges[slot].max())} out of {self.num_nodes}")
        if self.num_edges and int(self.edges["rel"].max()) >= contract.RELATIONS:
            raise ValueError(f"edges: relation {int(self.edges['rel'].max())} out of {contract.RELATIONS}")
        if bool((self.edges["src"] == self.edges["dst"]).any()):
            raise ValueError("edges: self-loop")
        # The dense contract holds one edge (one feature pair) per ordered vehicle pair; the packed pass would
        # count a repeated pair twice, so the two passes could disagree on such a graph.
        pairs = self.edges["src"].astype(np.int64) * contract.N_MAX + self.edges["dst"]
        if np.unique(pairs).size != pairs.size:
            raise ValueError("edges: an ordered vehicle pair has more than one edge")
        if not 0.0 <= self.omega <= 1.0:
            raise ValueError(f"omega: {self.omega} outside [0, 1]")

    def to_dense(self) -> dict[str, np.ndarray]:
        """The contract's five batch-1 input tensors (what `rsu_runtime::tensor::DenseInputs::fill` writes)."""
        n_max = contract.N_MAX
        node_features = np.zeros((1, n_max, contract.NODE_FEATURES), np.float32)
        node_features[0, : self.num_nodes] = self.nodes
        node_mask = np.zeros((1, n_max), np.float32)
        node_mask[0, : self.num_nodes] = 1.0
        adjacency = np.zeros((1, contract.RELATIONS, n_max, n_max), np.float32)
        edge_features = np.zeros((1, n_max, n_max, contract.EDGE_FEATURES), np.float32)
        src = self.edges["src"].astype(np.int64)
        dst = self.edges["dst"].astype(np.int64)
        adjacency[0, self.edges["rel"].astype(np.int64), dst, src] = 1.0
        edge_features[0, dst, src] = self.edges["feat"]
        omega = np.array([[self.omega]], np.float32)
        return {"node_features": node_features, "node_mask": node_mask, "adjacency": adjacency,
                "edge_features": edge_features, "omega": omega}


# --- Packed batches for training -------------------------------------------------------------------------------
#
# A training step runs the networks on 256 variable-size graphs at once. Padding them to N_MAX would multiply the
# work by up to (N_MAX / n)², so the batch is packed instead: the graphs' nodes and edges concatenated, with every
# gather / scatter of the message passing expressed as a sparse matrix built once per batch here. The packed
# trunk applies them in C++ (csrc/packed_trunk.cpp: one loop over the CSR rows, writing into slices of its
# output); `SparseMap.apply`, for the few products outside the trunk (the critic's mean over a graph's nodes),
# runs as an EmbeddingBag (a weighted sum of the rows a CSR row names), which on one CPU thread measured 4–7×
# faster than torch.sparse.mm on the same CSR matrix and far faster than index_select + index_add_; its
# backward is the same kernel on the precomputed transpose.


@dataclass(frozen=True)
class CsrIndex:
    """A CSR matrix as EmbeddingBag's arguments: row i sums `weights[k] · x[indices[k]]` for k in offsets[i:i+2]."""

    offsets: torch.Tensor  # [rows + 1] int64
    indices: torch.Tensor  # [nnz] int64, sorted within each row
    weights: torch.Tensor | None  # [nnz] f32, or None for all ones (skips the multiply)
    shape: tuple[int, int]

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """x [cols, K] (contiguous) -> [rows, K]."""
        return torch.embedding_bag(x, self.indices, self.offsets, False, 0, False, self.weights, True, None)[0]

    def stacked(self, heads: int) -> CsrIndex:
        """The block-diagonal matrix diag(A, …, A) of `heads` blocks: it maps [heads·cols, K] to [heads·rows, K],
        i.e. applies A to every head of a contiguous [heads, cols, K] tensor viewed as 2-d, without a copy."""
        rows, cols = self.shape
        # numpy on views of the index tensors: built once per batch and map, a few small arrays, where the same
        # arithmetic as torch ops cost ~10 dispatches per map, ~20 maps per twin-critic update.
        offsets_np, indices_np = self.offsets.numpy(), self.indices.numpy()
        nnz = indices_np.shape[0]
        shift = np.arange(heads, dtype=np.int64)[:, None]
        offsets = torch.from_numpy(np.append((offsets_np[:-1] + shift * nnz).reshape(-1), heads * nnz))
        indices = torch.from_numpy((indices_np + shift * cols).reshape(-1))
        weights = None if self.weights is None else torch.from_numpy(np.tile(self.weights.numpy(), heads))
        return CsrIndex(offsets, indices, weights, (heads * rows, heads * cols))

    def to_dense(self) -> torch.Tensor:
        """The matrix [rows, cols] (tests)."""
        rows, cols = self.shape
        values = torch.ones(self.indices.shape[0]) if self.weights is None else self.weights
        dense = torch.zeros(rows, cols)
        row_of = torch.repeat_interleave(torch.arange(rows), self.offsets.diff())
        dense[row_of, self.indices] = values
        return dense


class _SparseProduct(torch.autograd.Function):
    """y = A x with dx = Aᵀ g, Aᵀ given explicitly (its CSR form is needed for the backward's EmbeddingBag)."""

    @staticmethod
    def forward(ctx: Any, matrix: CsrIndex, transpose: CsrIndex, x: torch.Tensor) -> torch.Tensor:
        ctx.transpose = transpose
        return matrix.apply(x)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[None, None, torch.Tensor]:
        return None, None, ctx.transpose.apply(grad.contiguous())


@dataclass(frozen=True)
class SparseMap:
    """A fixed linear map between index spaces (gather, scatter-add or mean) and its transpose, both CSR."""

    matrix: CsrIndex  # [rows, cols]
    transpose: CsrIndex  # [cols, rows]
    # Block-diagonal copies per head count, built on first use (`apply` on the twin critic's 2 heads).
    _stacked: dict[int, tuple[CsrIndex, CsrIndex]] = field(default_factory=dict, compare=False, repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.matrix.shape

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """x [cols, K] -> [rows, K], or x [H, cols, K] -> [H, rows, K] (the map on each head); differentiable."""
        rows, cols = self.shape
        if x.shape[-2] != cols or x.dim() not in (2, 3):
            raise ValueError(f"SparseMap {list(self.shape)} applied to {list(x.shape)}")
        if x.dim() == 2:
            return _SparseProduct.apply(self.matrix, self.transpose, x.contiguous())
        matrix, transpose = self._heads(x.shape[0])
        flat = _SparseProduct.apply(matrix, transpose, x.contiguous().view(-1, x.shape[-1]))
        return flat.view(x.shape[0], rows, x.shape[-1])

    def _heads(self, heads: int) -> tuple[CsrIndex, CsrIndex]:
        """The map and its transpose as block-diagonal copies for `heads` heads (built once per head count)."""
        if heads == 1:
            return self.matrix, self.transpose
        if heads not in self._stacked:
            self._stacked[heads] = (self.matrix.stacked(heads), self.transpose.stacked(heads))
        return self._stacked[heads]


def _csr(rows: np.ndarray, cols: np.ndarray, values: np.ndarray | None, shape: tuple[int, int]) -> CsrIndex:
    """CSR matrix from entries already sorted by (row, col); duplicates are not allowed (the caller's order)."""
    crow = np.zeros(shape[0] + 1, np.int64)
    np.cumsum(np.bincount(rows, minlength=shape[0]), out=crow[1:])
    return _csr_from_offsets(crow, cols, values, shape)


def _csr_from_offsets(crow: np.ndarray, cols: np.ndarray, values: np.ndarray | None,
                      shape: tuple[int, int]) -> CsrIndex:
    return CsrIndex(torch.from_numpy(crow), torch.from_numpy(np.ascontiguousarray(cols, np.int64)),
                    None if values is None else torch.from_numpy(np.ascontiguousarray(values, np.float32)),
                    (int(shape[0]), int(shape[1])))


@dataclass(frozen=True)
class PackedBatch:
    """Graphs concatenated without padding: V nodes, E edges, P non-empty (target, relation) pairs, G graphs.

    Node v belongs to graph `graph_index[v]` (graphs' nodes are contiguous and in batch order). Edges are stored
    ordered by (pair, source), the order the sparse operators need; `edge_*` use global node indices.
    """

    nodes: torch.Tensor  # [V, 4] f32
    graph_index: torch.Tensor  # [V] int64, non-decreasing
    num_graphs: int
    edge_src: torch.Tensor  # [E] int64
    edge_dst: torch.Tensor  # [E] int64
    edge_rel: torch.Tensor  # [E] int64
    edge_feat: torch.Tensor  # [E, 2] f32
    omega: torch.Tensor  # [G, 1] f32
    omega_pair: torch.Tensor  # [G, 2] f32: [ω, 1 − ω], the ω encoder's input (built once, not per pass)
    edge_pair: torch.Tensor  # [E] int64: the pair edge e feeds
    pair_target: torch.Tensor  # [P] int64, pairs ordered by (relation, target)
    pair_relation: torch.Tensor  # [P] int64, non-decreasing
    pair_inv_degree: torch.Tensor  # [P, 1] f32: 1 / (edges of the pair's relation into its target)
    relation_offsets: tuple[int, ...]  # R + 1 entries: relation r's pairs are rows [offsets[r], offsets[r+1])
    source_mean: SparseMap  # [P, V]: per pair, the mean over its edges of the source node's row
    edge_mean: SparseMap  # [P, E]: per pair, the mean over its edges' rows
    pair_to_target: SparseMap  # [V, P]: sum of the pair rows onto their target node
    graph_mean: SparseMap  # [G, V]: mean over a graph's nodes (0 for a graph without nodes)
    graph_broadcast: SparseMap  # [V, G]: each node gets its graph's row

    @property
    def num_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def num_edges(self) -> int:
        return int(self.edge_src.shape[0])

    @property
    def num_pairs(self) -> int:
        return int(self.pair_target.shape[0])


_NO_NODES = np.zeros((0, contract.NODE_FEATURES), np.float32)
# Edges are concatenated as opaque 11-byte records: numpy's concatenate of a structured dtype with a subarray
# field copies field by field and measured 8× slower than the same bytes as np.void.
_EDGE_RECORD = np.dtype((np.void, EDGE_DTYPE.itemsize))
_NO_EDGES = np.zeros(0, _EDGE_RECORD)


@dataclass(frozen=True)
class GraphArrays:
    """Graphs concatenated but not yet packed: what `pack_arrays` needs, as plain numpy (cheap to pickle, so a
    second learner process can receive its share of a minibatch and pack it itself).

    Graph g's nodes are rows [Σ node_counts[:g], Σ node_counts[:g+1]) of `nodes`, its edges likewise; edge slots
    are local to their graph, as in `CompactGraph`.
    """

    nodes: np.ndarray  # [V, 4] f32
    edges: np.ndarray  # [E] EDGE_DTYPE
    node_counts: np.ndarray  # [G] int64
    edge_counts: np.ndarray  # [G] int64
    omegas: np.ndarray  # [G] f32

    @property
    def num_graphs(self) -> int:
        return int(self.node_counts.shape[0])


def concatenate(graphs: Sequence[CompactGraph]) -> GraphArrays:
    """The graphs' arrays end to end (the only per-graph Python work of packing)."""
    num_graphs = len(graphs)
    node_counts = np.fromiter((g.nodes.shape[0] for g in graphs), np.int64, num_graphs)
    edge_counts = np.fromiter((g.edges.shape[0] for g in graphs), np.int64, num_graphs)
    # The empty leading arrays make a batch of no graphs (or no edges) work without a special case.
    nodes = np.concatenate([_NO_NODES, *(g.nodes for g in graphs)])
    edges = np.concatenate([_NO_EDGES, *(g.edges.view(_EDGE_RECORD) for g in graphs)]).view(EDGE_DTYPE)
    omegas = np.fromiter((g.omega for g in graphs), np.float32, num_graphs)
    return GraphArrays(nodes, edges, node_counts, edge_counts, omegas)


def pack(graphs: Sequence[CompactGraph]) -> PackedBatch:
    """Concatenate graphs (already validated: `CompactGraph.validate`) into one PackedBatch.

    Graphs with no nodes are allowed.
    """
    return pack_arrays(concatenate(graphs))


def pack_arrays(arrays: GraphArrays) -> PackedBatch:
    """Build the PackedBatch of concatenated graphs: pure numpy over the whole batch, no per-graph loop (it runs
    twice per training step, s and s')."""
    num_graphs = arrays.num_graphs
    relations = contract.RELATIONS
    nodes, edges, node_counts, edge_counts = arrays.nodes, arrays.edges, arrays.node_counts, arrays.edge_counts
    num_nodes, num_edges = nodes.shape[0], edges.shape[0]
    node_offsets = np.zeros(num_graphs + 1, np.int64)
    np.cumsum(node_counts, out=node_offsets[1:])
    graph_index = np.repeat(np.arange(num_graphs, dtype=np.int64), node_counts)

    edge_base = np.repeat(node_offsets[:-1], edge_counts)
    src = edges["src"].astype(np.int64) + edge_base
    dst = edges["dst"].astype(np.int64) + edge_base
    rel = edges["rel"].astype(np.int64)

    # Non-empty (relation, target) pairs by counting over all R·V keys: linear time, and the keys come out sorted
    # by relation, then target, which puts each relation's pairs in one contiguous block.
    key = rel * num_nodes + dst
    key_counts = np.bincount(key, minlength=relations * num_nodes)
    present = key_counts > 0
    pair_keys = np.flatnonzero(present)
    pair_of_key = np.cumsum(present) - 1
    degree = key_counts[pair_keys]
    pair_target = pair_keys % max(num_nodes, 1)
    pair_relation = pair_keys // max(num_nodes, 1)
    num_pairs = pair_keys.shape[0]
    relation_offsets = np.zeros(relations + 1, np.int64)
    np.cumsum(np.bincount(pair_relation, minlength=relations), out=relation_offsets[1:])
    inv_degree = (1.0 / degree).astype(np.float32)
    pair_offsets = np.zeros(num_pairs + 1, np.int64)  # CSR row starts of every [P, ·] map over edges
    np.cumsum(degree, out=pair_offsets[1:])

    # CSR needs sorted column indices within a row (the product was over 10× slower without), hence (pair, source).
    # The keys are unique (one edge per ordered vehicle pair), so the faster unstable sort gives the same order.
    edge_pair = pair_of_key[key]
    order = np.argsort(edge_pair * max(num_nodes, 1) + src)
    src, dst, rel, edge_pair = src[order], dst[order], rel[order], edge_pair[order]
    edge_feat = np.ascontiguousarray(edges["feat"][order])
    edge_weight = inv_degree[edge_pair]
    edge_ids = np.arange(num_edges, dtype=np.int64)
    node_ids = np.arange(num_nodes + 1, dtype=np.int64)  # also the offsets of a map with one entry per node row

    by_source = np.argsort(src * max(num_pairs, 1) + edge_pair)  # unique keys again
    source_mean = SparseMap(_csr_from_offsets(pair_offsets, src, edge_weight, (num_pairs, num_nodes)),
                            _csr(src[by_source], edge_pair[by_source], edge_weight[by_source],
                                 (num_nodes, num_pairs)))
    edge_mean = SparseMap(_csr_from_offsets(pair_offsets, edge_ids, edge_weight, (num_pairs, num_edges)),
                          _csr_from_offsets(np.arange(num_edges + 1, dtype=np.int64), edge_pair, edge_weight,
                                            (num_edges, num_pairs)))
    by_target = np.argsort(pair_target, kind="stable")
    pair_to_target = SparseMap(_csr(pair_target[by_target], by_target, None, (num_nodes, num_pairs)),
                               _csr_from_offsets(np.arange(num_pairs + 1, dtype=np.int64), pair_target, None,
                                                 (num_pairs, num_nodes)))
    # The graph maps share their index arrays: [G, V] rows are the graphs' node ranges, [V, G] one entry per node.
    node_rows = _csr_from_offsets(node_ids, graph_index, None, (num_nodes, num_graphs))
    graph_rows = _csr_from_offsets(node_offsets, node_ids[:-1], None, (num_graphs, num_nodes))
    inv_count = torch.from_numpy((1.0 / np.maximum(node_counts, 1)).astype(np.float32)[graph_index])
    graph_mean = SparseMap(CsrIndex(graph_rows.offsets, graph_rows.indices, inv_count, graph_rows.shape),
                           CsrIndex(node_rows.offsets, node_rows.indices, inv_count, node_rows.shape))
    graph_broadcast = SparseMap(node_rows, graph_rows)

    omega = np.ascontiguousarray(arrays.omegas, np.float32).reshape(num_graphs, 1)
    return PackedBatch(
        nodes=torch.from_numpy(nodes),
        graph_index=torch.from_numpy(graph_index),
        num_graphs=num_graphs,
        edge_src=torch.from_numpy(src),
        edge_dst=torch.from_numpy(dst),
        edge_rel=torch.from_numpy(rel),
        edge_feat=torch.from_numpy(edge_feat),
        omega=torch.from_numpy(omega),
        omega_pair=torch.from_numpy(np.concatenate([omega, 1.0 - omega], axis=1)),
        edge_pair=torch.from_numpy(edge_pair),
        pair_target=torch.from_numpy(pair_target),
        pair_relation=torch.from_numpy(pair_relation),
        pair_inv_degree=torch.from_numpy(inv_degree.reshape(num_pairs, 1)),
        relation_offsets=tuple(int(o) for o in relation_offsets),
        source_mean=source_mean,
        edge_mean=edge_mean,
        pair_to_target=pair_to_target,
        graph_mean=graph_mean,
        graph_broadcast=graph_broadcast,
    )
