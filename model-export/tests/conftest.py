"""Shared fixtures: a seeded actor and helpers to run it on `Scene`s, and torch on one thread."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import torch

from model_export import contract
from model_export.networks import Actor
from model_export.scenes import Scene


@pytest.fixture(autouse=True)
def private_runs_root(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> None:
    """No test touches the default run directory (~/rsu-runs, where real training runs live): every default
    run path of a test resolves under a temporary folder."""
    monkeypatch.setenv("RSU_RUNS", str(tmp_path_factory.mktemp("rsu-runs")))


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """As in training (train.py): on a shared 2-core machine, more threads oversubscribe and run 50× slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def actor() -> Actor:
    torch.manual_seed(0)
    return Actor().eval()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def run_actor(actor: Actor, scene: Scene) -> np.ndarray:
    """The actor's [N] output on one scene (batch axis dropped)."""
    feeds = scene.inputs()
    with torch.no_grad():
        out = actor(*(torch.from_numpy(feeds[name]) for name in contract.INPUT_NAMES))
    return out[0].numpy()
