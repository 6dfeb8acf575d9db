"""The actor and twin critic of Fig. 2 (node/edge/ω encoders, RGCN⁺, RGCN, FF head, decoder).

The attribute names are the ONNX initializer names of the tensor contract (onnx/README.md): the TorchScript
exporter names each initializer after its `state_dict` key, and the Rust runtimes look parameters up by those
names, so renaming an attribute here is a contract change.

Message passing is split in two steps so that a second (packed, edge-list) forward pass for training can reuse
the parameters and the arithmetic unchanged:

1. *aggregation*: per relation and target vehicle, the mean of the incoming messages, laid out `[..., R, V, K]`.
   `dense_relation_mean` does this with fixed-shape adjacency matmuls (the export); a packed pass would do it
   with a scatter-add over an edge list.
2. *combination*: `RelationalConv.combine` applies the self/root weight and the per-relation weights to those
   means. The linear map commutes with the mean, which is why mean (not max) aggregation was chosen.

The packed pass (`trunk_packed`, training; the twin critic runs both heads in it at once) works on a
`PackedBatch`: the means exist only for the non-empty (target, relation) pairs, so its cost follows the real
edges, never V·R or N_MAX². Its forward and backward run in C++ (`csrc/packed_trunk.cpp`, built on first use by
`native.py`), the same ops as the dense pass's, checked against it and by gradcheck (tests/test_packed.py).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from model_export import contract, native
from model_export.graphs import PackedBatch


def _uniform_(tensor: torch.Tensor, fan_in: int, gain: float) -> None:
    """Fill `tensor` from U(-b, b) with b = gain·√(3 / fan_in): unit-variance inputs give variance gain²."""
    bound = gain * math.sqrt(3.0 / fan_in)
    with torch.no_grad():
        tensor.uniform_(-bound, bound)


def _init_linear(layer: nn.Linear, gain: float) -> nn.Linear:
    """Variance-preserving weights for the following nonlinearity; small non-zero biases.

    The biases are deliberately not zero: a zero bias would hide a runtime that forgets a bias term, or one that
    lets the encoded features of padding slots / absent edges (ReLU(b), not 0) leak into a mean.
    """
    _uniform_(layer.weight, layer.in_features, gain)
    assert layer.bias is not None
    _uniform_(layer.bias, layer.in_features, 1.0 / math.sqrt(3.0))  # PyTorch's default ±1/√fan_in
    return layer


_RELU_GAIN = math.sqrt(2.0)


def dense_relation_mean(
    adjacency: torch.Tensor, inv_degree: torch.Tensor, node_values: torch.Tensor
) -> torch.Tensor:
    """Mean over incoming edges of each relation of the *source* vehicles' values, in dense form.

    adjacency [B, R, N, N] (A[b, r, i, j] = 1 iff edge j → i), inv_degree [B, R, N, 1] (1 / max(deg, 1)),
    node_values [B, N, K]  ->  [B, R, N, K] with out[b, r, i] = Σ_j A[b, r, i, j] · x[b, j] / max(deg, 1).

    Absent edges have A = 0 and so contribute exactly nothing; a vehicle with no incoming edge of relation r
    gets 0 (the clamp avoids 0/0), as the contract's `mean_r` requires.
    """
    return torch.matmul(adjacency, node_values.unsqueeze(1)) * inv_degree


def dense_relation_edge_mean(
    adjacency: torch.Tensor, inv_degree: torch.Tensor, edge_values: torch.Tensor
) -> torch.Tensor:
    """Mean over incoming edges of each relation of the *edge* embeddings, in dense form.

    adjacency [B, R, N, N], inv_degree [B, R, N, 1], edge_values [B, N, N, K] (ẽ[b, i, j] of edge j → i)
    ->  [B, R, N, K] with out[b, r, i] = Σ_j A[b, r, i, j] · ẽ[b, i, j] / max(deg, 1).

    For a fixed target i this is the matrix product A[b, :, i, :] @ ẽ[b, i], so moving the target axis in
    front makes it one batched MatMul (no Einsum, which not every runtime the export feeds supports well).
    """
    per_target = torch.matmul(adjacency.transpose(1, 2), edge_values)  # [B, N, R, K]
    return per_target.transpose(1, 2) * inv_degree


class RelationalConv(nn.Module):
    """One relational graph convolution: `ReLU(W_self x_i + Σ_r W_r agg_{i,r} + b)`.

    The name of the self weight differs between the two layers of the contract (`conv1.self_weight`,
    `conv2.root_weight`), so it is a constructor argument; the parameter is registered under that name.
    """

    def __init__(self, in_features: int, message_features: int, out_features: int, relations: int,
                 self_weight_name: str) -> None:
        super().__init__()
        self.in_features = in_features
        self.message_features = message_features
        self.out_features = out_features
        self.relations = relations
        self.self_weight_name = self_weight_name
        self.register_parameter(self_weight_name, nn.Parameter(torch.empty(out_features, in_features)))
        self.relation_weight = nn.Parameter(torch.empty(relations, out_features, message_features))
        self.bias = nn.Parameter(torch.empty(out_features))
        self.reset_parameters()

    @property
    def self_weight_param(self) -> nn.Parameter:
        """The self/root weight, whatever it is called in the state_dict."""
        return getattr(self, self.self_weight_name)

    def reset_parameters(self) -> None:
        """He-style init over the two summed terms (self and neighbours), so h keeps its scale per layer.

        The self term and the relation terms each get half the variance budget. Per relation the fan-in is
        the message width: a vehicle usually has only one or two non-empty relations, so dividing by all R
        would shrink the neighbour signal to almost nothing.
        """
        half_gain = _RELU_GAIN / math.sqrt(2.0)
        _uniform_(self.self_weight_param, self.in_features, half_gain)
        _uniform_(self.relation_weight, self.message_features, half_gain)
        _uniform_(self.bias, self.in_features, 1.0 / math.sqrt(3.0))

    def combine(self, x: torch.Tensor, relation_means: torch.Tensor) -> torch.Tensor:
        """x [..., V, in], relation_means [..., R, V, message] -> ReLU(W_self x + Σ_r W_r mean_r + b) [..., V, out].

        The relation axis comes before the vehicle axis so that Σ_r W_r mean_r is R plain matrix products
        against `relation_weight` (one batched MatMul, weight used as stored) and a sum over R: no reshape of
        activations, hence no shape arithmetic in the exported graph.
        """
        per_relation = torch.matmul(relation_means, self.relation_weight.transpose(-1, -2))  # [..., R, V, out]
        return F.relu(F.linear(x, self.self_weight_param) + per_relation.sum(dim=-3) + self.bias)


class GraphTrunk(nn.Module):
    """Encoders, RGCN⁺, RGCN, FF head on [h2 ‖ o] and a linear decoder to one scalar per node.

    The actor is one trunk (on x_i) and each critic head another (on [x_i ‖ a_i]); the attribute names are the
    contract's parameter names, and they are created in this order so that a seed gives the same actor
    parameters as before the trunk was factored out (the export's reproducibility depends on it).
    """

    def __init__(self, node_features: int, hidden: int, edge_hidden: int, relations: int,
                 decoder_gain: float) -> None:
        super().__init__()
        self.hidden = hidden
        self.edge_hidden = edge_hidden
        self.relations = relations
        self.node_encoder = _init_linear(nn.Linear(node_features, hidden), _RELU_GAIN)
        self.edge_encoder = _init_linear(nn.Linear(contract.EDGE_FEATURES, edge_hidden), _RELU_GAIN)
        self.omega_encoder = _init_linear(nn.Linear(2, hidden), _RELU_GAIN)
        self.conv1 = RelationalConv(hidden, hidden + edge_hidden, hidden, relations, "self_weight")
        self.conv2 = RelationalConv(hidden, hidden, hidden, relations, "root_weight")
        self.head = _init_linear(nn.Linear(2 * hidden, hidden), _RELU_GAIN)
        self.decoder = _init_linear(nn.Linear(hidden, 1), decoder_gain)

    def packed_output(self, batch: PackedBatch, node_input: torch.Tensor) -> torch.Tensor:
        """The decoder's output per node on a packed batch: node_input [V, in] -> [V] (before any squashing)."""
        return trunk_packed(dict(self.named_parameters()), batch, node_input)


TRUNK_PARAMETERS: tuple[str, ...] = (
    "node_encoder.weight", "node_encoder.bias", "edge_encoder.weight", "edge_encoder.bias",
    "omega_encoder.weight", "omega_encoder.bias", "conv1.self_weight", "conv1.relation_weight", "conv1.bias",
    "conv2.root_weight", "conv2.relation_weight", "conv2.bias", "head.weight", "head.bias",
    "decoder.weight", "decoder.bias")
"""GraphTrunk's parameters in `named_parameters` order: the argument order of the packed pass."""


def _relation_blocks(batch: PackedBatch) -> list[int]:
    """(relation, first pair, end) of every relation with pairs in the batch, flattened."""
    offsets = batch.relation_offsets
    return [v for r in range(len(offsets) - 1) if offsets[r + 1] > offsets[r] for v in (r, offsets[r], offsets[r + 1])]


_NO_WEIGHTS = torch.empty(0)  # a map without weights (all ones), as the C++ side reads it


@dataclass(frozen=True)
class TrunkInputs:
    """A packed batch as the C++ pass takes it, built once per batch and shared by every pass over it (a TD3
    update runs 4–6 passes on the same s or s').

    `maps`: for source_mean, edge_mean, pair_to_target and graph_broadcast, the matrix then its transpose, each
    (offsets, indices, weights); `columns` their column counts; `blocks` `_relation_blocks`.
    """

    maps: list[torch.Tensor]
    columns: list[int]
    blocks: list[int]
    edge_feat: torch.Tensor
    omega_pair: torch.Tensor

    @classmethod
    def of(cls, batch: PackedBatch) -> TrunkInputs:
        maps: list[torch.Tensor] = []
        columns: list[int] = []
        for sparse_map in (batch.source_mean, batch.edge_mean, batch.pair_to_target, batch.graph_broadcast):
            for index in (sparse_map.matrix, sparse_map.transpose):
                maps += (index.offsets, index.indices, _NO_WEIGHTS if index.weights is None else index.weights)
                columns.append(index.shape[1])
        return cls(maps, columns, _relation_blocks(batch), batch.edge_feat, batch.omega_pair)


def trunk_forward(params: Sequence[torch.Tensor], inputs: TrunkInputs,
                  node_input: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """The packed pass without autograd: params in TRUNK_PARAMETERS order, each [H, ...] -> (out [H, V], the
    activations `trunk_backward` needs)."""
    out, *saved = native.packed_trunk().trunk_forward(inputs.maps, inputs.columns, inputs.blocks, node_input,
                                                      inputs.edge_feat, inputs.omega_pair, list(params))
    return out, saved


def trunk_backward(grad: torch.Tensor, params: Sequence[torch.Tensor], inputs: TrunkInputs,
                   node_input: torch.Tensor, saved: list[torch.Tensor], need_input: bool,
                   need_weights: bool) -> tuple[torch.Tensor | None, list[torch.Tensor]]:
    """The gradients of Σ grad ⊙ out through `trunk_forward`: (d node_input if `need_input`, the parameters'
    gradients [H, ...] in TRUNK_PARAMETERS order if `need_weights`, else [])."""
    grad_input, *grad_params = native.packed_trunk().trunk_backward(
        grad.contiguous(), inputs.maps, inputs.columns, inputs.blocks, node_input, inputs.edge_feat,
        inputs.omega_pair, list(params), saved, need_input, need_weights)
    return (grad_input if need_input else None), (grad_params if need_weights else [])


class _PackedTrunk(torch.autograd.Function):
    """GraphTrunk's packed pass with its backward written out, in C++ (`csrc/packed_trunk.cpp`, the arithmetic
    of the module docs), as an autograd function (the trainer's TD3 update, `td3_fast`, calls `trunk_forward` /
    `trunk_backward` directly and chains the gradients itself; this wrapper serves everything else: the
    reference update `td3.TD3`, the gradient checks).

    Why by hand: the update is bound by per-op cost. Autograd would record and replay ~120 ops per pass, each
    with a node, saved tensors and an accumulation; written out, the backward skips what is not needed (the
    edge and ω branches when only the input gradient is, the input gradient when only the weights' are) and
    fuses bias and sum into in-place products. In C++ the ~100 ops per pass go to ATen without the interpreter
    and the sparse maps are one loop each (no embedding-bag set-up, no block-diagonal copies per head, no
    concatenation). tests/test_packed.py checks it with gradcheck (both layouts, input and weight gradients)
    and against autograd through the dense pass.

    forward(batch, node_input [V, in], *parameters in TRUNK_PARAMETERS order, each [H, ...] or headless) ->
    [H, V] (or [V] headless).
    """

    @staticmethod
    def forward(ctx: Any, batch: PackedBatch, node_input: torch.Tensor, *parameters: torch.Tensor) -> torch.Tensor:
        headless = parameters[0].dim() == 2  # the actor: a head axis of 1, so that one code path serves both
        params = [p.unsqueeze(0) for p in parameters] if headless else list(parameters)
        inputs = TrunkInputs.of(batch)
        out, saved = trunk_forward(params, inputs, node_input)
        ctx.inputs = inputs
        ctx.headless = headless
        ctx.save_for_backward(node_input, *params, *saved)
        return out.squeeze(0) if headless else out

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        node_input, *rest = ctx.saved_tensors
        params, saved = rest[: len(TRUNK_PARAMETERS)], rest[len(TRUNK_PARAMETERS):]
        need_input = ctx.needs_input_grad[1]
        need_weights = any(ctx.needs_input_grad[2:])
        grad_input, grad_params = trunk_backward(grad, params, ctx.inputs, node_input, saved, need_input,
                                                 need_weights)
        if not need_weights:
            return (None, grad_input, *([None] * len(TRUNK_PARAMETERS)))
        if ctx.headless:
            grad_params = [g.squeeze(0) for g in grad_params]
        return (None, grad_input, *grad_params)


def trunk_packed(params: Mapping[str, torch.Tensor], batch: PackedBatch, node_input: torch.Tensor) -> torch.Tensor:
    """GraphTrunk's packed pass on explicit parameters (named as GraphTrunk's `named_parameters`).

    The one implementation of the packed arithmetic: the actor calls it with its own parameters, the twin critic
    with parameters stacked on a leading head axis, computing every head in one pass (each op runs once for
    both heads: the update is bound by per-op overhead, not arithmetic). node_input [V, in] (shared by the
    heads) -> [V], or [H, V] with H heads. The same arithmetic as the dense pass, with the adjacency matmuls
    replaced by the batch's sparse maps; differentiable (`_PackedTrunk`).
    """
    return _PackedTrunk.apply(batch, node_input, *(params[name] for name in TRUNK_PARAMETERS))


class Actor(GraphTrunk):
    """The deterministic actor: per-vehicle acceleration in [a_min, a_max], 0 for padding slots."""

    def __init__(self, a_min: float = contract.A_MIN, a_max: float = contract.A_MAX,
                 hidden: int = contract.HIDDEN, edge_hidden: int = contract.EDGE_HIDDEN,
                 relations: int = contract.RELATIONS) -> None:
        if not a_min < a_max:
            raise ValueError(f"need a_min < a_max, got a_min={a_min}, a_max={a_max}")
        # Gain ½ before tanh: the ReLU features share a large common component, so the seeded-init outputs
        # get a seed-specific offset; a smaller gain keeps most of them off saturation, where tanh is steep
        # and the golden comparison is sensitive to any runtime error.
        super().__init__(contract.NODE_FEATURES, hidden, edge_hidden, relations, decoder_gain=0.5)
        # Plain floats, not buffers: buffers would become extra ONNX initializers outside the contract;
        # the bounds travel in the ONNX metadata instead.
        self.a_min = float(a_min)
        self.a_max = float(a_max)

    @property
    def action_mid(self) -> float:
        return 0.5 * (self.a_max + self.a_min)

    @property
    def action_half_range(self) -> float:
        return 0.5 * (self.a_max - self.a_min)

    def _check_dense_shapes(self, node_features: torch.Tensor, node_mask: torch.Tensor,
                            adjacency: torch.Tensor, edge_features: torch.Tensor, omega: torch.Tensor) -> None:
        """Fail early on a layout mix-up (e.g. [B, N, N, R] adjacency) instead of broadcasting silently."""
        batch, slots = node_features.shape[0], node_features.shape[1]
        expected = {
            "node_features": (batch, slots, contract.NODE_FEATURES),
            "node_mask": (batch, slots),
            "adjacency": (batch, self.relations, slots, slots),
            "edge_features": (batch, slots, slots, contract.EDGE_FEATURES),
            "omega": (batch, 1),
        }
        actual = {"node_features": node_features, "node_mask": node_mask, "adjacency": adjacency,
                  "edge_features": edge_features, "omega": omega}
        for name, shape in expected.items():
            if tuple(actual[name].shape) != shape:
                raise ValueError(f"{name}: expected shape {list(shape)}, got {list(actual[name].shape)}")

    def forward_dense(self, node_features: torch.Tensor, node_mask: torch.Tensor, adjacency: torch.Tensor,
                      edge_features: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
        """The contract's fixed-shape formulation (what `pareto.onnx` computes).

        node_features [B, N, 4], node_mask [B, N], adjacency [B, R, N, N], edge_features [B, N, N, 2],
        omega [B, 1]  ->  acceleration [B, N].

        Padding slots and absent edges still get encoded (to ReLU(bias), not 0), but every path from them to a
        real vehicle goes through an adjacency entry that is 0, and the final mask zeroes the padding outputs.
        """
        if not torch.jit.is_tracing():
            self._check_dense_shapes(node_features, node_mask, adjacency, edge_features, omega)

        degree = adjacency.sum(dim=-1, keepdim=True)  # [B, R, N, 1]: incoming edges of relation r at target i
        inv_degree = degree.clamp(min=1.0).reciprocal()

        nodes = F.relu(self.node_encoder(node_features))  # [B, N, H]
        edges = F.relu(self.edge_encoder(edge_features))  # [B, N, N, E]
        omega_pair = torch.cat([omega, 1.0 - omega], dim=-1)  # [B, 2]
        omega_code = F.relu(self.omega_encoder(omega_pair))  # [B, H]

        messages1 = torch.cat(
            [dense_relation_mean(adjacency, inv_degree, nodes),
             dense_relation_edge_mean(adjacency, inv_degree, edges)],
            dim=-1,
        )  # [B, R, N, H + E]: first H columns act on mean n_j, last E on mean ẽ_ij (contract order)
        h1 = self.conv1.combine(nodes, messages1)
        h2 = self.conv2.combine(h1, dense_relation_mean(adjacency, inv_degree, h1))

        z = F.relu(self.head_on_vehicles(h2, omega_code))
        pre_tanh = self.decoder(z).squeeze(-1)  # [B, N]
        acceleration = self.action_mid + self.action_half_range * torch.tanh(pre_tanh)
        return acceleration * node_mask

    def head_on_vehicles(self, h2: torch.Tensor, omega_code: torch.Tensor) -> torch.Tensor:
        """FF layer on [h2_i ‖ o] without materialising the concatenation: W_z[:, :H] h2_i + (W_z[:, H:] o + b_z).

        The ω half is the same for every vehicle, so it is computed once and broadcast (the native runtime
        does the same). Equal to `self.head(cat([h2, o.expand(...)]))`, but exports without Expand + Concat
        before a MatMul, which tract 0.23.10's optimiser mis-handles ("Trying to substitute a 32,64 by 1,64").
        h2 [B, N, H], omega_code [B, H] -> [B, N, H] (before the ReLU).
        """
        hidden = h2.shape[-1]
        weight = self.head.weight  # [H, 2H]
        vehicle_part = torch.matmul(h2, weight[:, :hidden].transpose(0, 1))  # [B, N, H]
        omega_part = torch.matmul(omega_code, weight[:, hidden:].transpose(0, 1)) + self.head.bias  # [B, H]
        return vehicle_part + omega_part.unsqueeze(1)

    def forward_packed(self, batch: PackedBatch) -> torch.Tensor:
        """The training pass: acceleration per node [V] of a packed batch (no padding, so no mask)."""
        return self.squash(self.packed_output(batch, batch.nodes))

    def squash(self, pre_tanh: torch.Tensor) -> torch.Tensor:
        """The output layer of the packed pass: the decoder's value to [a_min, a_max]."""
        return self.action_mid + self.action_half_range * torch.tanh(pre_tanh)

    # The export traces `forward`, so it must stay the contract's dense pass.
    forward = forward_dense


class TwinCritic(nn.Module):
    """TD3's two Q heads, Q(s, a, ω) = mean over the graph's nodes of a per-node q_i (0 for an empty graph).

    Each head is a GraphTrunk on [x_i ‖ a_i / a_scale]; a_scale = max(|a_min|, |a_max|) puts the action on the
    node features' scale. The two heads' parameters are stored stacked, [2, ...] under GraphTrunk's names (dots
    as underscores), so that both heads run in one pass. Packed only: the critic is never exported.
    """

    heads = 2

    def __init__(self, a_min: float = contract.A_MIN, a_max: float = contract.A_MAX,
                 hidden: int = contract.HIDDEN, edge_hidden: int = contract.EDGE_HIDDEN,
                 relations: int = contract.RELATIONS) -> None:
        super().__init__()
        if not a_min < a_max:
            raise ValueError(f"need a_min < a_max, got a_min={a_min}, a_max={a_max}")
        self.a_scale = max(abs(float(a_min)), abs(float(a_max)))
        # Two independently initialised trunks, as two separate heads would be; only their storage is shared.
        # Decoder gain 1: q is linear, unlike the actor's output there is no tanh to keep off saturation.
        trunks = [GraphTrunk(contract.NODE_FEATURES + 1, hidden, edge_hidden, relations, decoder_gain=1.0)
                  for _ in range(self.heads)]
        self._names = [name for name, _ in trunks[0].named_parameters()]
        self.stacked = nn.ParameterDict({
            name.replace(".", "_"): nn.Parameter(torch.stack([trunk.get_parameter(name).detach() for trunk in trunks]))
            for name in self._names
        })

    def parameters_by_name(self) -> dict[str, torch.Tensor]:
        """The stacked parameters [2, ...] under GraphTrunk's names (what `trunk_packed` takes)."""
        return {name: self.stacked[name.replace(".", "_")] for name in self._names}

    def head(self, index: int) -> dict[str, torch.Tensor]:
        """One head's parameters (views of the stacked ones) under GraphTrunk's names."""
        return {name: parameter[index] for name, parameter in self.parameters_by_name().items()}

    def node_input(self, batch: PackedBatch, actions: torch.Tensor) -> torch.Tensor:
        """A head's input [V, 5]: the node features and the node's action on their scale."""
        if tuple(actions.shape) != (batch.num_nodes,):
            raise ValueError(f"actions: expected shape [{batch.num_nodes}], got {list(actions.shape)}")
        return torch.cat([batch.nodes, (actions / self.a_scale).unsqueeze(-1)], dim=-1)  # [V, 5]

    def _q(self, params: Mapping[str, torch.Tensor], batch: PackedBatch, actions: torch.Tensor) -> torch.Tensor:
        per_node = trunk_packed(params, batch, self.node_input(batch, actions))  # [.., V]
        return batch.graph_mean.apply(per_node.unsqueeze(-1)).squeeze(-1)  # [.., G]

    def forward(self, batch: PackedBatch, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """actions [V] -> (Q1 [G], Q2 [G]), both heads in one pass."""
        q1, q2 = self._q(self.parameters_by_name(), batch, actions).unbind(0)
        return q1, q2

    def q1(self, batch: PackedBatch, actions: torch.Tensor) -> torch.Tensor:
        """Q1 alone [G] (the actor loss needs only the first head)."""
        return self._q(self.head(0), batch, actions)
