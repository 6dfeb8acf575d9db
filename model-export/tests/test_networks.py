"""Properties of the actor's dense forward pass that the contract promises."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from conftest import run_actor
from model_export import contract
from model_export.networks import Actor
from model_export.scenes import Scene, random_scene, validate_scene


def test_state_dict_is_the_contract(actor: Actor) -> None:
    shapes = {name: tuple(tensor.shape) for name, tensor in actor.state_dict().items()}
    assert shapes == contract.PARAMETER_SHAPES
    assert sum(tensor.numel() for tensor in actor.state_dict().values()) == contract.PARAMETER_COUNT


def test_forward_is_the_dense_pass() -> None:
    assert Actor.forward is Actor.forward_dense


def test_seeded_init_is_reproducible() -> None:
    torch.manual_seed(7)
    first = Actor().state_dict()
    torch.manual_seed(7)
    second = Actor().state_dict()
    assert all(torch.equal(first[name], second[name]) for name in first)


def test_output_shape_range_and_padding_zero(actor: Actor, rng: np.random.Generator) -> None:
    for vehicles in (0, 1, 5, 31, 32):
        scene = random_scene(rng, "s", vehicles=vehicles, edge_probability=0.3)
        feeds = {name: torch.from_numpy(array) for name, array in scene.inputs().items()}
        with torch.no_grad():
            out = actor(*(feeds[name] for name in contract.INPUT_NAMES))
        assert out.shape == (1, contract.N_MAX) and out.dtype == torch.float32
        assert torch.all(out >= actor.a_min) and torch.all(out <= actor.a_max)
        assert torch.all(out[0, vehicles:] == 0.0)


def test_custom_bounds_are_respected(rng: np.random.Generator) -> None:
    torch.manual_seed(0)
    actor = Actor(a_min=-3.0, a_max=2.0).eval()
    out = np.concatenate([run_actor(actor, random_scene(rng, "s", vehicles=32)) for _ in range(10)])
    assert out.min() >= -3.0 and out.max() <= 2.0
    with pytest.raises(ValueError, match="a_min < a_max"):
        Actor(a_min=1.0, a_max=1.0)


def test_padding_slot_contents_never_matter(actor: Actor, rng: np.random.Generator) -> None:
    """Garbage in padding slots' features and in absent edges' features leaves real outputs bit-identical."""
    scene = random_scene(rng, "s", vehicles=12, edge_probability=0.3)
    node_features = scene.node_features.copy()
    node_features[12:] = rng.normal(size=node_features[12:].shape) * 10
    has_edge = scene.adjacency.max(axis=0) != 0
    edge_features = scene.edge_features.copy()
    edge_features[~has_edge] = rng.normal(size=edge_features[~has_edge].shape) * 10
    noisy = dataclasses.replace(scene, node_features=node_features, edge_features=edge_features)
    np.testing.assert_array_equal(run_actor(actor, noisy)[:12], run_actor(actor, scene)[:12])
    assert np.all(run_actor(actor, noisy)[12:] == 0.0)


def test_adding_an_unconnected_vehicle_changes_no_one_else(actor: Actor, rng: np.random.Generator) -> None:
    scene = random_scene(rng, "s", vehicles=9, edge_probability=0.3)
    node_features = scene.node_features.copy()
    node_features[9] = (-0.4, 0.7, 0.1, 1.0)
    node_mask = scene.node_mask.copy()
    node_mask[9] = 1.0
    grown = dataclasses.replace(scene, node_features=node_features, node_mask=node_mask)
    validate_scene(grown)
    before, after = run_actor(actor, scene), run_actor(actor, grown)
    np.testing.assert_array_equal(after[:9], before[:9])
    assert after[9] != 0.0


def _permuted(scene: Scene, order: np.ndarray) -> Scene:
    """The same graph with slot order[p] moved to slot p."""
    return dataclasses.replace(
        scene,
        node_features=scene.node_features[order],
        node_mask=scene.node_mask[order],
        adjacency=scene.adjacency[:, order][:, :, order],
        edge_features=scene.edge_features[order][:, order],
    )


def test_permuting_slots_permutes_outputs(actor: Actor, rng: np.random.Generator) -> None:
    scene = random_scene(rng, "s", vehicles=20, edge_probability=0.25)
    order = rng.permutation(contract.N_MAX)  # mixes real and padding slots on purpose
    np.testing.assert_allclose(run_actor(actor, _permuted(scene, order)), run_actor(actor, scene)[order],
                               rtol=0, atol=1e-5)


def test_empty_relations_contribute_nothing(actor: Actor, rng: np.random.Generator) -> None:
    """Weights of a relation with no edges are never used: an empty mean is 0, not 0/0 or a bias."""
    scene = random_scene(rng, "s", vehicles=16, edge_probability=0.3)
    adjacency = scene.adjacency.copy()
    adjacency[[1, 5, 6]] = 0.0  # empty these relations entirely ...
    has_edge = adjacency.max(axis=0) != 0
    edge_features = np.where(has_edge[..., None], scene.edge_features, 0.0).astype(np.float32)
    scene = dataclasses.replace(scene, adjacency=adjacency, edge_features=edge_features)
    validate_scene(scene)
    before = run_actor(actor, scene)
    with torch.no_grad():  # ... then their weights may hold anything
        for r in (1, 5, 6):
            actor.conv1.relation_weight[r].normal_(std=100.0)
            actor.conv2.relation_weight[r].normal_(std=100.0)
    np.testing.assert_array_equal(run_actor(actor, scene), before)


def test_vehicle_without_neighbours_sees_only_itself(actor: Actor, rng: np.random.Generator) -> None:
    """With no edges at all, each vehicle's output equals its output alone in the scene."""
    scene = random_scene(rng, "s", vehicles=6, edge_probability=0.0)
    together = run_actor(actor, scene)
    for i in range(6):
        alone = dataclasses.replace(scene, node_features=np.zeros_like(scene.node_features),
                                    node_mask=np.zeros_like(scene.node_mask))
        alone.node_features[0] = scene.node_features[i]
        alone.node_mask[0] = 1.0
        np.testing.assert_allclose(run_actor(actor, alone)[0], together[i], rtol=0, atol=1e-6)


def test_mean_aggregation_is_degree_normalised(actor: Actor) -> None:
    """Two identical neighbours on one relation count as one: mean, not sum."""
    def scene_with(sources: int) -> Scene:
        node_features = np.zeros((contract.N_MAX, 4), dtype=np.float32)
        node_features[: sources + 1] = (-0.3, 0.5, 0.0, 0.0)
        node_mask = np.zeros(contract.N_MAX, dtype=np.float32)
        node_mask[: sources + 1] = 1.0
        adjacency = np.zeros((contract.RELATIONS, contract.N_MAX, contract.N_MAX), dtype=np.float32)
        edge_features = np.zeros((contract.N_MAX, contract.N_MAX, 2), dtype=np.float32)
        for j in range(1, sources + 1):  # edges j -> 0, same lane, petrol -> petrol
            adjacency[0, 0, j] = 1.0
            edge_features[0, j] = (0.5, 0.25)
        return Scene("s", 0.5, node_features, node_mask, adjacency, edge_features)

    np.testing.assert_allclose(run_actor(actor, scene_with(1))[0], run_actor(actor, scene_with(3))[0],
                               rtol=0, atol=1e-6)


def test_layout_mix_up_is_rejected(actor: Actor) -> None:
    feeds = {name: torch.zeros(shape) for name, shape in contract.INPUT_SHAPES.items()}
    feeds["adjacency"] = torch.zeros(1, contract.N_MAX, contract.N_MAX, contract.RELATIONS)
    with pytest.raises(ValueError, match="adjacency: expected shape"):
        actor(*(feeds[name] for name in contract.INPUT_NAMES))


def test_split_head_equals_the_linear_on_the_concatenation() -> None:
    """The export-friendly head is the FF layer of Fig. 2 on [h2 ‖ o], just without the Concat."""
    import torch

    from model_export.networks import Actor

    torch.manual_seed(3)
    actor = Actor()
    h2 = torch.randn(2, 5, 64)
    omega_code = torch.randn(2, 64)
    expected = actor.head(torch.cat([h2, omega_code.unsqueeze(1).expand_as(h2)], dim=-1))
    torch.testing.assert_close(actor.head_on_vehicles(h2, omega_code), expected, rtol=1e-5, atol=1e-5)
