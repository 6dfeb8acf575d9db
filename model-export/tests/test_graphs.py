"""CompactGraph.validate names what is wrong with a graph instead of letting it reach the networks."""

from __future__ import annotations

import numpy as np
import pytest

from model_export.graphs import EDGE_DTYPE, CompactGraph


def _graph(edges: list[tuple[int, int, int]], nodes: int = 3, omega: float = 0.5) -> CompactGraph:
    array = np.zeros(len(edges), EDGE_DTYPE)
    for k, (src, dst, rel) in enumerate(edges):
        array[k] = (src, dst, rel, (0.5, 0.25))
    return CompactGraph(np.zeros((nodes, 4), np.float32), array, omega)


def test_a_valid_graph_passes() -> None:
    _graph([(0, 1, 4), (1, 0, 4), (2, 1, 0)]).validate()


@pytest.mark.parametrize(("graph", "message"), [
    (_graph([(0, 0, 4)]), "self-loop"),
    (_graph([(0, 3, 4)]), "dst slot 3 out of 3"),
    (_graph([(0, 1, 8)]), "relation 8 out of 8"),
    (_graph([(0, 1, 4), (0, 1, 0)]), "more than one edge"),
    (_graph([(0, 1, 4), (0, 1, 4)]), "more than one edge"),
    (_graph([], omega=1.5), "outside [0, 1]"),
    (_graph([], nodes=33), "more than N_MAX"),
])
def test_invalid_graphs_are_named(graph: CompactGraph, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
        graph.validate()
