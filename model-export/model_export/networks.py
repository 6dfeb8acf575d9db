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
edges, never V·R or N_MAX².
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from model_export import contract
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


def _affine(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """x [H, N, in] (or [N, in], shared by the heads), weight [H, out, in], bias [H, out] -> [H, N, out]."""
    if x.dim() == 2:
        x = x.expand(weight.shape[0], *x.shape)
    return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))


def _relation_product(means: torch.Tensor, weight: torch.Tensor, blocks: tuple[tuple[int, int, int], ...]
                      ) -> torch.Tensor:
    """Row p of relation r's block times W_r: means [H, P, in], weight [H, R, out, in] -> [H, P, out], one
    batched product per non-empty relation written straight into its rows (no split and cat of the blocks)."""
    out = means.new_empty(means.shape[0], means.shape[1], weight.shape[-2])
    for relation, start, end in blocks:
        torch.bmm(means[:, start:end], weight[:, relation].transpose(1, 2), out=out[:, start:end])
    return out


def _relation_product_backward(grad: torch.Tensor, means: torch.Tensor, weight: torch.Tensor,
                               blocks: tuple[tuple[int, int, int], ...], need_weight: bool
                               ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The input gradient [H, P, in] and, if asked, the weight gradient [H, R, out, in] (0 for relations without
    pairs) of `_relation_product`."""
    grad_means = torch.empty_like(means)
    for relation, start, end in blocks:
        torch.bmm(grad[:, start:end], weight[:, relation], out=grad_means[:, start:end])
    grad_weight = None
    if need_weight:
        grad_weight = torch.zeros_like(weight)
        for relation, start, end in blocks:
            torch.bmm(grad[:, start:end].transpose(1, 2), means[:, start:end], out=grad_weight[:, relation])
    return grad_means, grad_weight


def _relation_blocks(batch: PackedBatch) -> tuple[tuple[int, int, int], ...]:
    """(relation, first pair, end) of every relation with pairs in the batch."""
    offsets = batch.relation_offsets
    return tuple((r, offsets[r], offsets[r + 1]) for r in range(len(offsets) - 1) if offsets[r + 1] > offsets[r])


_relu_backward = torch.ops.aten.threshold_backward  # grad · [out > 0], one kernel, given ReLU's output


class _PackedTrunk(torch.autograd.Function):
    """GraphTrunk's packed pass with its backward written out (the arithmetic of the module docs).

    Why by hand: the update is bound by per-op cost, and autograd records and replays ~120 ops per pass, each
    with a node, saved tensors and an accumulation; written out, the backward skips what is not needed (the
    edge and ω branches when only the input gradient is, the input gradient when only the weights' are), fuses
    bias and sum into in-place products, and the forward runs without recording. Measured, one twin-critic
    forward + backward on 128 reference graphs: 7.6 → 6.5 ms; the actor step through the frozen critic 7.0 →
    6.2 ms. tests/test_packed.py checks it with gradcheck (both layouts, input and weight gradients) and
    against autograd through the dense pass.

    forward(batch, blocks, node_input [V, in], *parameters in TRUNK_PARAMETERS order, each [H, ...] or
    headless) -> [H, V] (or [V] headless).
    """

    @staticmethod
    def forward(ctx: Any, batch: PackedBatch, blocks: tuple[tuple[int, int, int], ...], node_input: torch.Tensor,
                *parameters: torch.Tensor) -> torch.Tensor:
        headless = parameters[0].dim() == 2  # the actor: a head axis of 1, so that one code path serves both
        params = [p.unsqueeze(0) for p in parameters] if headless else list(parameters)
        (node_w, node_b, edge_w, edge_b, omega_w, omega_b, conv1_self, conv1_rel, conv1_b,
         conv2_root, conv2_rel, conv2_b, head_w, head_b, decoder_w, decoder_b) = params
        hidden = node_w.shape[1]
        nodes = _affine(node_input, node_w, node_b).relu_()  # [H, V, hidden]
        edges = _affine(batch.edge_feat, edge_w, edge_b).relu_()  # [H, E, edge_hidden]
        omega_code = _affine(batch.omega_pair, omega_w, omega_b).relu_()  # [H, G, hidden]
        messages1 = torch.cat([batch.source_mean.product(nodes), batch.edge_mean.product(edges)], dim=-1)
        # h = ReLU(Σ_r W_r mean_r + W_self x + b): the sum onto targets first, then the self term added in place.
        h1 = batch.pair_to_target.product(_relation_product(messages1, conv1_rel, blocks))
        h1.baddbmm_(nodes, conv1_self.transpose(1, 2)).add_(conv1_b.unsqueeze(1)).relu_()
        messages2 = batch.source_mean.product(h1)
        h2 = batch.pair_to_target.product(_relation_product(messages2, conv2_rel, blocks))
        h2.baddbmm_(h1, conv2_root.transpose(1, 2)).add_(conv2_b.unsqueeze(1)).relu_()
        # The ω half of the FF layer once per graph, broadcast to its nodes (as head_on_vehicles does).
        omega_part = torch.baddbmm(head_b.unsqueeze(1), omega_code, head_w[..., hidden:].transpose(1, 2))
        z = batch.graph_broadcast.product(omega_part)
        z.baddbmm_(h2, head_w[..., :hidden].transpose(1, 2)).relu_()
        out = torch.baddbmm(decoder_b.unsqueeze(1), z, decoder_w.transpose(1, 2)).squeeze(-1)  # [H, V]
        ctx.batch, ctx.blocks, ctx.headless = batch, blocks, headless
        ctx.save_for_backward(node_input, nodes, edges, omega_code, messages1, h1, messages2, h2, z, *params)
        return out.squeeze(0) if headless else out

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        (node_input, nodes, edges, omega_code, messages1, h1, messages2, h2, z, node_w, node_b, edge_w, edge_b,
         omega_w, omega_b, conv1_self, conv1_rel, conv1_b, conv2_root, conv2_rel, conv2_b, head_w, head_b,
         decoder_w, decoder_b) = ctx.saved_tensors
        batch, blocks = ctx.batch, ctx.blocks
        need_input = ctx.needs_input_grad[2]
        need_weights = any(ctx.needs_input_grad[3:])
        heads, hidden = node_w.shape[0], node_w.shape[1]
        grad_out = grad.reshape(heads, -1, 1)  # [H, V, 1]
        grad_z = _relu_backward(grad_out * decoder_w, z, 0)  # [H, V, hidden]
        grad_h2 = _relu_backward(torch.bmm(grad_z, head_w[..., :hidden]), h2, 0)
        grad_pairs2 = batch.pair_to_target.product(grad_h2, transpose=True)
        grad_messages2, grad_conv2_rel = _relation_product_backward(grad_pairs2, messages2, conv2_rel, blocks,
                                                                    need_weights)
        grad_h1 = batch.source_mean.product(grad_messages2, transpose=True)
        grad_h1 = _relu_backward(grad_h1.baddbmm_(grad_h2, conv2_root), h1, 0)
        grad_pairs1 = batch.pair_to_target.product(grad_h1, transpose=True)
        grad_messages1, grad_conv1_rel = _relation_product_backward(grad_pairs1, messages1, conv1_rel, blocks,
                                                                    need_weights)
        grad_nodes = batch.source_mean.product(grad_messages1[..., :hidden], transpose=True)
        grad_nodes = _relu_backward(grad_nodes.baddbmm_(grad_h1, conv1_self), nodes, 0)

        grad_input = None
        if need_input:
            grad_input = torch.bmm(grad_nodes, node_w)  # [H, V, in]
            if node_input.dim() == 2:  # one input shared by the heads
                grad_input = grad_input.sum(0)
        grad_params: list[torch.Tensor | None] = [None] * len(TRUNK_PARAMETERS)
        if need_weights:
            grad_omega_part = batch.graph_broadcast.product(grad_z, transpose=True)  # [H, G, hidden]
            grad_omega = _relu_backward(torch.bmm(grad_omega_part, head_w[..., hidden:]), omega_code, 0)
            grad_edges = _relu_backward(batch.edge_mean.product(grad_messages1[..., hidden:], transpose=True),
                                        edges, 0)

            def weight_grad(grad_rows: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
                """Σ over rows of grad ⊗ input, [H, out, in]; an input shared by the heads broadcasts."""
                if rows.dim() == 2:
                    rows = rows.expand(heads, *rows.shape)
                return torch.bmm(grad_rows.transpose(1, 2), rows)

            grad_params = [
                weight_grad(grad_nodes, node_input), grad_nodes.sum(1),
                weight_grad(grad_edges, batch.edge_feat), grad_edges.sum(1),
                weight_grad(grad_omega, batch.omega_pair), grad_omega.sum(1),
                weight_grad(grad_h1, nodes), grad_conv1_rel, grad_h1.sum(1),
                weight_grad(grad_h2, h1), grad_conv2_rel, grad_h2.sum(1),
                torch.cat([weight_grad(grad_z, h2), weight_grad(grad_omega_part, omega_code)], dim=-1),
                grad_omega_part.sum(1),
                weight_grad(grad_out, z), grad_out.sum(1),
            ]
            if ctx.headless:
                grad_params = [g.squeeze(0) for g in grad_params]
        return (None, None, grad_input, *grad_params)


def trunk_packed(params: Mapping[str, torch.Tensor], batch: PackedBatch, node_input: torch.Tensor) -> torch.Tensor:
    """GraphTrunk's packed pass on explicit parameters (named as GraphTrunk's `named_parameters`).

    The one implementation of the packed arithmetic: the actor calls it with its own parameters, the twin critic
    with parameters stacked on a leading head axis, computing every head in one pass (each op runs once for
    both heads: the update is bound by per-op overhead, not arithmetic). node_input [V, in] (shared by the
    heads) -> [V], or [H, V] with H heads. The same arithmetic as the dense pass, with the adjacency matmuls
    replaced by the batch's sparse maps; differentiable (`_PackedTrunk`).
    """
    return _PackedTrunk.apply(batch, _relation_blocks(batch), node_input, *(params[name] for name in TRUNK_PARAMETERS))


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
        pre_tanh = self.packed_output(batch, batch.nodes)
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

    def _node_input(self, batch: PackedBatch, actions: torch.Tensor) -> torch.Tensor:
        if tuple(actions.shape) != (batch.num_nodes,):
            raise ValueError(f"actions: expected shape [{batch.num_nodes}], got {list(actions.shape)}")
        return torch.cat([batch.nodes, (actions / self.a_scale).unsqueeze(-1)], dim=-1)  # [V, 5]

    def _q(self, params: Mapping[str, torch.Tensor], batch: PackedBatch, actions: torch.Tensor) -> torch.Tensor:
        per_node = trunk_packed(params, batch, self._node_input(batch, actions))  # [.., V]
        return batch.graph_mean.apply(per_node.unsqueeze(-1)).squeeze(-1)  # [.., G]

    def forward(self, batch: PackedBatch, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """actions [V] -> (Q1 [G], Q2 [G]), both heads in one pass."""
        q1, q2 = self._q(self.parameters_by_name(), batch, actions).unbind(0)
        return q1, q2

    def q1(self, batch: PackedBatch, actions: torch.Tensor) -> torch.Tensor:
        """Q1 alone [G] (the actor loss needs only the first head)."""
        return self._q(self.head(0), batch, actions)
