"""The TensorBoard writer of training runs: what it writes reads back, a resume purges what came after the
checkpoint, a new run starts its event files anew, and a missing tensorboard package is a clear error."""

from __future__ import annotations

import builtins
import math
from pathlib import Path
from typing import Any

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from model_export import board
from model_export.board import Board, BoardError


def read_scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar series of a run's event files, as TensorBoard reads them (purges applied)."""
    accumulator = EventAccumulator(str(run_dir / board.TB_DIR), size_guidance={"scalars": 0})
    accumulator.Reload()
    return {tag: [(e.step, e.value) for e in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}


def test_scalars_read_back_and_nothing_is_written_for_none_or_nan(tmp_path: Path) -> None:
    writer = Board(tmp_path, resume_step=None)
    for step in range(3):
        writer.scalars(step, {"a/x": step * 0.5, "a/y": None, "a/z": math.nan if step == 1 else step})
    writer.close()
    scalars = read_scalars(tmp_path)
    assert scalars == {"a/x": [(0, 0.0), (1, 0.5), (2, 1.0)], "a/z": [(0, 0.0), (2, 2.0)]}


def test_a_resume_purges_the_events_after_its_checkpoint(tmp_path: Path) -> None:
    first = Board(tmp_path, resume_step=None)
    for step in range(1, 9):
        first.scalars(step, {"episode/r": float(step)})
    first.close()  # the process that wrote steps 6..8 died after its checkpoint at step 5
    resumed = Board(tmp_path, resume_step=5)
    for step in range(6, 10):
        resumed.scalars(step, {"episode/r": 100.0 + step})
    resumed.close()
    assert len(list((tmp_path / board.TB_DIR).iterdir())) == 2  # appended: a second event file
    assert read_scalars(tmp_path)["episode/r"] == [(s, float(s)) for s in range(1, 6)] + \
        [(s, 100.0 + s) for s in range(6, 10)]
    # A new run (no resume) in the same directory starts over.
    fresh = Board(tmp_path, resume_step=None)
    fresh.scalars(1, {"episode/r": -1.0})
    fresh.close()
    assert read_scalars(tmp_path) == {"episode/r": [(1, -1.0)]}


def test_without_tensorboard_the_error_says_what_to_do(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real_import = builtins.__import__

    def no_tensorboard(name: str, *args: Any, **kwargs: Any) -> Any:
        if name.startswith("torch.utils.tensorboard"):
            raise ImportError("No module named 'tensorboard'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_tensorboard)
    with pytest.raises(BoardError, match=r"tensorboard==2\.21\.0.*--tensorboard off"):
        Board(tmp_path, resume_step=None)
