"""The packed training pass: it equals the exported dense pass, and the twin critic built on it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import run_actor
from model_export import contract, native
from model_export.graphs import EDGE_DTYPE, CompactGraph, CsrIndex, PackedBatch, SparseMap, pack
from model_export.networks import TRUNK_PARAMETERS, Actor, GraphTrunk, TwinCritic, trunk_packed
from model_export.scenes import Scene, load_scenes, random_scene
from tests.transitions import grad_of

GOLDEN_SCENES = Path(__file__).resolve().parents[2] / "onnx" / "golden" / "scenes.json"
TOLERANCE = 1e-5


def compact_from_scene(scene: Scene) -> CompactGraph:
    """The edge-list form of a dense scene (the inverse of CompactGraph.to_dense)."""
    n = int(scene.node_mask.sum())
    rel, dst, src = np.nonzero(scene.adjacency)
    edges = np.zeros(rel.shape[0], EDGE_DTYPE)
    edges["src"], edges["dst"], edges["rel"] = src, dst, rel
    edges["feat"] = scene.edge_features[dst, src]
    graph = CompactGraph(np.ascontiguousarray(scene.node_features[:n]), edges, scene.omega)
    graph.validate()
    return graph


def random_graphs(rng: np.random.Generator, count: int) -> list[CompactGraph]:
    """Random valid graphs of every size, empty ones included, sparse to dense."""
    scenes = [random_scene(rng, f"r{i}", vehicles=int(rng.integers(0, contract.N_MAX + 1)),
                           edge_probability=float(rng.uniform(0.0, 0.5))) for i in range(count)]
    return [compact_from_scene(scene) for scene in scenes]


def dense_outputs(actor: Actor, graphs: list[CompactGraph]) -> list[np.ndarray]:
    """The exported pass, one graph at a time, real slots only."""
    outputs = []
    for graph in graphs:
        feeds = {name: torch.from_numpy(array) for name, array in graph.to_dense().items()}
        with torch.no_grad():
            out = actor(*(feeds[name] for name in contract.INPUT_NAMES))
        outputs.append(out[0, : graph.num_nodes].numpy())
    return outputs


def packed_outputs(actor: Actor, graphs: list[CompactGraph]) -> list[np.ndarray]:
    """The packed pass on one batch of all graphs, split back per graph."""
    with torch.no_grad():
        out = actor.forward_packed(pack(graphs)).numpy()
    bounds = np.cumsum([0] + [graph.num_nodes for graph in graphs])
    return [out[bounds[g]:bounds[g + 1]] for g in range(len(graphs))]


def assert_same(actual: list[np.ndarray], expected: list[np.ndarray]) -> None:
    assert len(actual) == len(expected)
    for a, e in zip(actual, expected):
        assert a.shape == e.shape
        np.testing.assert_allclose(a, e, rtol=0, atol=TOLERANCE)


def test_golden_scenes_packed_equals_dense(actor: Actor) -> None:
    graphs = [compact_from_scene(scene) for scene in load_scenes(GOLDEN_SCENES)]
    assert sum(graph.num_edges for graph in graphs) > 0  # the comparison exercises message passing
    expected = dense_outputs(actor, graphs)
    assert_same(packed_outputs(actor, graphs), expected)  # one batch
    for graph, e in zip(graphs, expected):  # one by one
        assert_same(packed_outputs(actor, [graph]), [e])


def test_random_scenes_packed_equals_dense(actor: Actor, rng: np.random.Generator) -> None:
    graphs = random_graphs(rng, 40)
    expected = dense_outputs(actor, graphs)
    assert_same(packed_outputs(actor, graphs), expected)
    for graph, e in zip(graphs[:10], expected[:10]):
        assert_same(packed_outputs(actor, [graph]), [e])


def test_packed_equals_dense_with_trained_like_weights(rng: np.random.Generator) -> None:
    """Weights far from the init (every relation weight distinct and large) still agree: no term is dropped."""
    torch.manual_seed(5)
    actor = Actor().eval()
    with torch.no_grad():
        for parameter in actor.parameters():
            parameter.add_(torch.randn_like(parameter) * 0.1)
    graphs = random_graphs(rng, 20)
    assert_same(packed_outputs(actor, graphs), dense_outputs(actor, graphs))


def test_a_graph_does_not_see_the_rest_of_the_batch(actor: Actor, rng: np.random.Generator) -> None:
    graphs = random_graphs(rng, 12)
    alone = packed_outputs(actor, graphs[3:4])[0]
    others = random_graphs(rng, 12)
    for batch in ([*others[:5], graphs[3], *others[5:]], [graphs[3], *others], [*others, graphs[3]]):
        position = next(i for i, g in enumerate(batch) if g is graphs[3])
        # Not bit-identical: the GEMMs block differently for other row counts, so rounding may differ.
        np.testing.assert_allclose(packed_outputs(actor, batch)[position], alone, rtol=0, atol=TOLERANCE)


def test_empty_graphs_and_empty_batches(actor: Actor, rng: np.random.Generator) -> None:
    empty = CompactGraph(np.zeros((0, 4), np.float32), np.zeros(0, EDGE_DTYPE), 0.3)
    graphs = random_graphs(rng, 4)
    batch = [empty, graphs[0], empty, empty, graphs[1], graphs[2], empty]
    assert_same(packed_outputs(actor, batch), dense_outputs(actor, batch))
    for only_empty in ([empty], [empty, empty], []):
        packed = pack(only_empty)
        assert packed.num_nodes == packed.num_edges == packed.num_pairs == 0
        assert packed.num_graphs == len(only_empty) and packed.omega.shape == (len(only_empty), 1)
        with torch.no_grad():
            assert actor.forward_packed(packed).shape == (0,)


def test_pack_layout(rng: np.random.Generator) -> None:
    """Global indices, relation-grouped pairs and degrees as the sparse maps assume."""
    graphs = random_graphs(rng, 30)
    batch = pack(graphs)
    counts = [graph.num_nodes for graph in graphs]
    assert batch.num_nodes == sum(counts) and batch.num_edges == sum(graph.num_edges for graph in graphs)
    np.testing.assert_array_equal(batch.graph_index.numpy(), np.repeat(np.arange(len(graphs)), counts))
    np.testing.assert_array_equal(batch.omega[:, 0].numpy(), [graph.omega for graph in graphs])
    # Every edge stays inside its graph, and the pair it feeds has its target and relation.
    graph_index = batch.graph_index.numpy()
    src, dst, rel, pair = (t.numpy() for t in (batch.edge_src, batch.edge_dst, batch.edge_rel, batch.edge_pair))
    assert np.all(graph_index[src] == graph_index[dst])
    np.testing.assert_array_equal(batch.pair_target.numpy()[pair], dst)
    np.testing.assert_array_equal(batch.pair_relation.numpy()[pair], rel)
    degree = np.bincount(pair, minlength=batch.num_pairs)
    assert np.all(degree > 0)  # only non-empty pairs are kept
    np.testing.assert_allclose(batch.pair_inv_degree[:, 0].numpy(), 1.0 / degree)
    offsets = batch.relation_offsets
    assert offsets[0] == 0 and offsets[-1] == batch.num_pairs and len(offsets) == contract.RELATIONS + 1
    for r in range(contract.RELATIONS):
        assert np.all(batch.pair_relation.numpy()[offsets[r]:offsets[r + 1]] == r)
    # The same multiset of (src, dst, rel, feat) as the input, in global indices.
    bases = np.cumsum([0, *counts])
    expected = sorted((int(e["src"]) + bases[g], int(e["dst"]) + bases[g], int(e["rel"]), *e["feat"].tolist())
                      for g, graph in enumerate(graphs) for e in graph.edges)
    actual = sorted(zip(src.tolist(), dst.tolist(), rel.tolist(), *batch.edge_feat.numpy().T.tolist()))
    assert actual == expected


def test_sparse_maps_match_their_transposes(rng: np.random.Generator) -> None:
    """The backward pass uses the stored transposes: each must be the true transpose of its map."""
    batch = pack(random_graphs(rng, 10))
    for name in ("source_mean", "edge_mean", "pair_to_target", "graph_mean", "graph_broadcast"):
        sparse_map = getattr(batch, name)
        np.testing.assert_array_equal(sparse_map.transpose.to_dense().numpy(),
                                      sparse_map.matrix.to_dense().numpy().T, err_msg=name)
        # The per-head (block-diagonal) form applies the map to each head of a stacked input.
        x = torch.from_numpy(rng.normal(size=(3, sparse_map.shape[1], 5)).astype(np.float32))
        stacked = sparse_map.apply(x)
        for h in range(3):
            torch.testing.assert_close(stacked[h], sparse_map.apply(x[h]), rtol=0, atol=1e-6, msg=name)


def test_native_sparse_product_is_the_matrix_product_and_refuses_malformed_maps(rng: np.random.Generator) -> None:
    """The C++ loop the packed trunk applies the maps with (csrc/packed_trunk.cpp) equals the dense product on
    every map of a batch, per head, through strided rows; a malformed map is refused with a message, never read
    out of bounds."""
    module = native.packed_trunk()
    batch = pack(random_graphs(rng, 10))
    for name in ("source_mean", "edge_mean", "pair_to_target", "graph_mean", "graph_broadcast"):
        for index in (getattr(batch, name).matrix, getattr(batch, name).transpose):
            weights = torch.empty(0) if index.weights is None else index.weights
            # Rows of stride 7 (a column slice), as the trunk reads the node half of its messages.
            wide = torch.from_numpy(rng.normal(size=(2, index.shape[1], 7)).astype(np.float32))
            product = module.csr_product(index.offsets, index.indices, weights, index.shape[1], wide[..., :5])
            for h in range(2):
                torch.testing.assert_close(product[h], index.to_dense() @ wide[h, :, :5], rtol=1e-6, atol=1e-6,
                                           msg=name)
    index = batch.source_mean.matrix
    x = torch.zeros(1, index.shape[1], 3)
    ones = torch.ones(index.indices.shape[0])
    bad_column = index.indices.clone()
    bad_column[0] = index.shape[1]
    cases = [
        (index.offsets, bad_column, ones, index.shape[1], x, "outside"),
        (index.offsets.flip(0), index.indices, ones, index.shape[1], x, "offsets"),
        (index.offsets, index.indices, ones[:-1], index.shape[1], x, "weights"),
        (index.offsets.int(), index.indices, ones, index.shape[1], x, "int64"),
        (index.offsets, index.indices, ones, index.shape[1], torch.zeros(1, index.shape[1] + 1, 3), "columns"),
    ]
    for offsets, indices, weights, columns, values, message in cases:
        with pytest.raises(RuntimeError, match=message):
            module.csr_product(offsets, indices, weights, columns, values)


def test_padding_never_changes_real_vehicles(actor: Actor, rng: np.random.Generator) -> None:
    """The same graph in N_MAX slots and on its own in the packed pass: the padding slots change nothing."""
    for vehicles in (1, 7, 20, 32):
        scene = random_scene(rng, "s", vehicles=vehicles, edge_probability=0.3)
        graph = compact_from_scene(scene)
        dense = run_actor(actor, scene)
        assert np.all(dense[vehicles:] == 0.0)
        np.testing.assert_allclose(packed_outputs(actor, [graph])[0], dense[:vehicles], rtol=0, atol=TOLERANCE)


def test_packed_gradients_equal_dense_gradients(rng: np.random.Generator) -> None:
    """The custom sparse backward gives the parameter gradients autograd finds through the dense pass."""
    torch.manual_seed(2)
    actor = Actor()
    graphs = random_graphs(rng, 6)
    weights = [torch.from_numpy(rng.normal(size=graph.num_nodes).astype(np.float32)) for graph in graphs]

    actor.zero_grad()
    (actor.forward_packed(pack(graphs)) * torch.cat(weights)).sum().backward()
    packed = {name: grad_of(p).clone() for name, p in actor.named_parameters()}

    actor.zero_grad()
    for graph, w in zip(graphs, weights):
        feeds = {name: torch.from_numpy(array) for name, array in graph.to_dense().items()}
        out = actor(*(feeds[name] for name in contract.INPUT_NAMES))[0, : graph.num_nodes]
        (out * w).sum().backward()
    for name, p in actor.named_parameters():
        torch.testing.assert_close(packed[name], p.grad, rtol=1e-4, atol=1e-5, msg=name)


def _in_double(batch: PackedBatch) -> PackedBatch:
    """The batch with float64 features and map weights (gradcheck needs double precision)."""
    def csr(index: CsrIndex) -> CsrIndex:
        return CsrIndex(index.offsets, index.indices, None if index.weights is None else index.weights.double(),
                        index.shape)

    def sparse(sparse_map: SparseMap) -> SparseMap:
        return SparseMap(csr(sparse_map.matrix), csr(sparse_map.transpose))

    return dataclasses.replace(
        batch, nodes=batch.nodes.double(), edge_feat=batch.edge_feat.double(), omega=batch.omega.double(),
        omega_pair=batch.omega_pair.double(), pair_inv_degree=batch.pair_inv_degree.double(),
        source_mean=sparse(batch.source_mean), edge_mean=sparse(batch.edge_mean),
        pair_to_target=sparse(batch.pair_to_target), graph_mean=sparse(batch.graph_mean),
        graph_broadcast=sparse(batch.graph_broadcast))


@pytest.mark.parametrize("heads", [None, 2])
def test_packed_trunk_backward_is_the_true_gradient(rng: np.random.Generator, heads: int | None) -> None:
    """The packed trunk's hand-written backward (networks._PackedTrunk) against finite differences: every
    parameter, the input, one head or two stacked, a relation without pairs, an empty graph; and with the
    parameters frozen (the actor step through the critic), the input gradient alone."""
    torch.manual_seed(5)
    trunk = GraphTrunk(contract.NODE_FEATURES + 1, hidden=4, edge_hidden=3, relations=contract.RELATIONS,
                       decoder_gain=1.0).double()
    graphs = [compact_from_scene(random_scene(rng, "g", vehicles=v, edge_probability=0.5)) for v in (3, 0, 5, 2)]
    batch = _in_double(pack(graphs))
    assert any(batch.relation_offsets[r] == batch.relation_offsets[r + 1] for r in range(contract.RELATIONS))
    node_input = torch.randn(batch.num_nodes, contract.NODE_FEATURES + 1, dtype=torch.float64, requires_grad=True)
    names = list(TRUNK_PARAMETERS)
    assert names == [name for name, _ in trunk.named_parameters()]
    base = [trunk.get_parameter(name).detach() for name in names]
    if heads is not None:  # two different heads, as the twin critic stacks them
        base = [torch.stack([p, p + 0.1 * torch.randn_like(p)]) for p in base]
    params = [p.clone().requires_grad_(True) for p in base]

    def run(x: torch.Tensor, *values: torch.Tensor) -> torch.Tensor:
        return trunk_packed(dict(zip(names, values, strict=True)), batch, x)

    assert torch.autograd.gradcheck(run, (node_input, *params))
    out = run(node_input, *params)
    assert out.shape == ((batch.num_nodes,) if heads is None else (heads, batch.num_nodes))
    out.sum().backward()
    empty = [r for r in range(contract.RELATIONS) if batch.relation_offsets[r] == batch.relation_offsets[r + 1]]
    assert torch.all(grad_of(params[names.index("conv1.relation_weight")])[..., empty, :, :] == 0)
    frozen = [p.detach() for p in params]
    assert torch.autograd.gradcheck(lambda x: run(x, *frozen), (node_input,))


# --- twin critic ---------------------------------------------------------------------------------------------


@pytest.fixture
def critic() -> TwinCritic:
    torch.manual_seed(1)
    return TwinCritic()


def _batch_and_actions(rng: np.random.Generator, count: int) -> tuple[list[CompactGraph], PackedBatch, torch.Tensor]:
    graphs = random_graphs(rng, count)
    batch = pack(graphs)
    actions = torch.from_numpy(rng.uniform(-5.0, 5.0, batch.num_nodes).astype(np.float32))
    return graphs, batch, actions


def test_critic_shapes_and_heads_differ(critic: TwinCritic, rng: np.random.Generator) -> None:
    graphs, batch, actions = _batch_and_actions(rng, 16)
    with torch.no_grad():
        q1, q2 = critic(batch, actions)
        q1_alone = critic.q1(batch, actions)
    assert q1.shape == q2.shape == (16,) and q1.dtype == torch.float32
    # Not bit-identical: one head alone runs plain GEMMs, both heads batched ones, which round differently.
    torch.testing.assert_close(q1_alone, q1, rtol=0, atol=1e-6)
    nonempty = torch.tensor([graph.num_nodes > 0 for graph in graphs])
    assert torch.all((q1 - q2)[nonempty].abs() > 1e-4)  # independent parameters, independent estimates
    with pytest.raises(ValueError, match="actions: expected shape"):
        critic(batch, actions[:-1])


def test_critic_is_the_mean_of_per_node_values(critic: TwinCritic, rng: np.random.Generator) -> None:
    """Q of a graph is the mean of q_i over its nodes; an empty graph gets exactly 0; batching changes nothing."""
    empty = CompactGraph(np.zeros((0, 4), np.float32), np.zeros(0, EDGE_DTYPE), 0.6)
    graphs = [*random_graphs(rng, 5), empty]
    batch = pack(graphs)
    actions = torch.from_numpy(rng.uniform(-5.0, 5.0, batch.num_nodes).astype(np.float32))
    node_input = torch.cat([batch.nodes, (actions / critic.a_scale).unsqueeze(-1)], dim=-1)
    with torch.no_grad():
        q1, q2 = critic(batch, actions)
        for head, q in enumerate((q1, q2)):
            per_node = trunk_packed(critic.head(head), batch, node_input)
            expected = [per_node[batch.graph_index == g].mean() if graph.num_nodes else torch.tensor(0.0)
                        for g, graph in enumerate(graphs)]
            torch.testing.assert_close(q, torch.stack(expected), rtol=0, atol=1e-6)
        assert q1[-1] == 0.0 and q2[-1] == 0.0
        start = 0
        for g, graph in enumerate(graphs):  # each graph on its own
            alone1, alone2 = critic(pack([graph]), actions[start:start + graph.num_nodes])
            start += graph.num_nodes
            torch.testing.assert_close(alone1[0], q1[g], rtol=0, atol=1e-6)
            torch.testing.assert_close(alone2[0], q2[g], rtol=0, atol=1e-6)


def test_critic_depends_on_the_actions(critic: TwinCritic, rng: np.random.Generator) -> None:
    _, batch, actions = _batch_and_actions(rng, 8)
    with torch.no_grad():
        before = critic(batch, actions)
        after = critic(batch, -actions)
    assert all(torch.all(b != a) for b, a in zip(before, after))


def test_gradients_reach_every_critic_parameter_and_the_actor(critic: TwinCritic, rng: np.random.Generator) -> None:
    # Dense enough that every relation has edges in the batch, so every relation weight gets a gradient.
    graphs = [compact_from_scene(random_scene(rng, "s", vehicles=24, edge_probability=0.4)) for _ in range(4)]
    batch = pack(graphs)
    assert all(b > a for a, b in zip(batch.relation_offsets, batch.relation_offsets[1:]))
    actions = torch.from_numpy(rng.uniform(-5.0, 5.0, batch.num_nodes).astype(np.float32))
    q1, q2 = critic(batch, actions)
    ((q1 - 1.0) ** 2 + (q2 + 1.0) ** 2).mean().backward()
    for name, parameter in critic.named_parameters():
        assert parameter.grad is not None and torch.all(torch.isfinite(parameter.grad)), name
        assert parameter.grad.abs().sum() > 0, name

    # Actor loss: -mean Q1(s, π(s)): gradients reach every actor parameter through the actions.
    torch.manual_seed(0)
    actor = Actor()
    critic.zero_grad()
    (-critic.q1(batch, actor.forward_packed(batch)).mean()).backward()
    for name, parameter in actor.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name
    # Only head 1 (index 0 of the stacked parameters) is in the actor loss.
    assert all(p.grad is None or p.grad[1].abs().sum() == 0 for p in critic.parameters())


def test_stacked_critic_is_two_independent_trunks(rng: np.random.Generator) -> None:
    """The stacked parameters are those of two GraphTrunks built in sequence from the same seed, and each head
    of the one-pass forward equals that trunk's own packed pass (values and parameter gradients)."""
    torch.manual_seed(4)
    critic = TwinCritic()
    torch.manual_seed(4)
    trunks = [GraphTrunk(contract.NODE_FEATURES + 1, contract.HIDDEN, contract.EDGE_HIDDEN, contract.RELATIONS,
                         decoder_gain=1.0) for _ in range(2)]
    for name, stacked in critic.parameters_by_name().items():
        assert stacked.shape[0] == 2
        for h, trunk in enumerate(trunks):
            assert torch.equal(stacked[h], trunk.get_parameter(name)), (name, h)
    graphs = [compact_from_scene(random_scene(rng, "s", vehicles=24, edge_probability=0.4)) for _ in range(3)]
    batch = pack([*graphs, *random_graphs(rng, 5)])
    actions = torch.from_numpy(rng.uniform(-5.0, 5.0, batch.num_nodes).astype(np.float32))
    q1, q2 = critic(batch, actions)
    (q1.square().sum() + 2.0 * q2.square().sum()).backward()
    node_input = torch.cat([batch.nodes, (actions / critic.a_scale).unsqueeze(-1)], dim=-1)
    for h, (trunk, q, weight) in enumerate(zip(trunks, (q1, q2), (1.0, 2.0))):
        alone = batch.graph_mean.apply(trunk.packed_output(batch, node_input).unsqueeze(-1)).squeeze(-1)
        torch.testing.assert_close(q, alone, rtol=0, atol=1e-5)
        (weight * alone.square().sum()).backward()
        for name, stacked in critic.parameters_by_name().items():
            torch.testing.assert_close(grad_of(stacked)[h], trunk.get_parameter(name).grad, rtol=1e-4, atol=1e-5,
                                       msg=f"{name}[{h}]")


def test_critic_action_scale() -> None:
    assert TwinCritic(a_min=-3.0, a_max=2.0).a_scale == 3.0
    with pytest.raises(ValueError, match="a_min < a_max"):
        TwinCritic(a_min=2.0, a_max=2.0)
