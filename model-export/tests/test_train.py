"""Short real training runs: real SUMO through the debug `sim-harness` (built by `cargo test` before pytest),
in-training evaluation through `sim-harness eval`, checkpoints, and resume equivalence."""

from __future__ import annotations

import csv
import itertools
import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from model_export import board, contract, export, train
from model_export.scenes import random_scene

HARNESS = Path(__file__).resolve().parents[2] / "target" / "debug" / "sim-harness"
pytestmark = pytest.mark.skipif(not HARNESS.is_file(),
                                reason=f"{HARNESS} not built (cargo test builds it before pytest runs)")

# Reference scenario with 10 s episodes (99 transitions each, fewer where a crash ends one), so that a few
# hundred steps span several episodes: evaluations fall at step 0 and at the first episode end past 150 and
# past 300, where a run of 150 or 300 steps stops.
COMMON = ["--scenario", "reference", "--seed", "3", "--harness", str(HARNESS), "--start-steps", "100",
          "--batch-size", "32", "--eval-every", "150", "--eval-omegas", "3", "--eval-episodes", "1",
          "--eval-jobs", "2", "--episode-duration", "10"]
TIMING_COLUMNS = ("wall_s", "eval_wall_s", "act_s", "env_s", "learn_s", "learn_wait_s")


def run(out: Path, steps: int, *extra: str) -> train.RunState:
    return train.train(train.parse_args([*COMMON, "--steps", str(steps), "--out", str(out), *extra]))


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def episode_ends(run_dir: Path) -> list[int]:
    """The step at which each episode of a run ended."""
    return np.cumsum([int(e["steps"]) for e in read_csv(run_dir / "episodes.csv")]).tolist()


def first_end_past(ends: list[int], step: int) -> int:
    return next(end for end in ends if end >= step)


def board_scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """The run's TensorBoard series as TensorBoard reads them (a resume's purge applied)."""
    accumulator = EventAccumulator(str(run_dir / board.TB_DIR), size_guidance={"scalars": 0})
    accumulator.Reload()
    return {tag: [(e.step, e.value) for e in accumulator.Scalars(tag)] for tag in accumulator.Tags()["scalars"]}


def f32(value: str | float) -> float:
    """What an event file keeps of a number (float32)."""
    return float(np.float32(float(value)))


@pytest.fixture(scope="module")
def straight(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    threads = torch.get_num_threads()  # train() sets one thread; give the rest of the session its own
    out = tmp_path_factory.mktemp("straight")
    run(out, 300)
    yield out
    torch.set_num_threads(threads)


def test_a_short_run_writes_its_logs_checkpoint_and_best_model(straight: Path, tmp_path: Path) -> None:
    ends = episode_ends(straight)
    final = ends[-1]
    rows = read_csv(straight / "training.csv")
    # Step 0, then the first episode end past 150 and past 300; the run stops at the latter.
    assert [int(r["step"]) for r in rows] == [0, first_end_past(ends, 150), first_end_past(ends, 300)]
    assert final == first_end_past(ends, 300)
    assert set(train.TRAINING_COLUMNS) <= set(rows[0])
    for row in rows:
        assert float(row["hypervolume"]) >= 0 and int(row["front_size"]) >= 1 and int(row["collisions"]) >= 0
    assert rows[0]["critic_loss"] == "nan" and float(rows[2]["critic_loss"]) > 0  # updates after step 100
    assert int(rows[2]["updates"]) == final - 100
    assert sum(int(r["best"]) for r in rows) >= 1 and rows[0]["best"] == "1"
    # The phase times cover the interval since the previous evaluation: nothing before step 0, then positive
    # parts that together fit inside the wall time between the two evaluations (which also holds episode resets
    # and the evaluation itself).
    phases = ("act_s", "env_s", "learn_s")
    assert all(float(rows[0][p]) == 0.0 for p in phases)
    for before, row in itertools.pairwise(rows):
        assert all(float(row[p]) > 0.0 for p in phases)
        assert sum(float(row[p]) for p in phases) <= float(row["wall_s"]) - float(before["wall_s"])
    assert all(float(row["learn_wait_s"]) == 0.0 for row in rows)  # one learner: nobody to wait for

    episodes = read_csv(straight / "episodes.csv")
    # An episode runs its 99 transitions unless a crash ends it, and then it is terminal.
    for e in episodes:
        crashed = int(e["collisions"]) >= 1 and e["terminated"] == "1"
        assert int(e["steps"]) == 99 or (int(e["steps"]) < 99 and crashed), e
    k = len(episodes)
    assert len({e["seed"] for e in episodes}) == k and len({e["omega"] for e in episodes}) == k
    assert [int(e["seed"]) for e in episodes] == [train.episode_seed(3, i) for i in range(k)]

    state = torch.load(straight / "checkpoint" / "state.pt", weights_only=True)
    assert state["run"]["step"] == final and state["replay"] == f"replay-{final:08d}.npz"
    assert [p.name for p in (straight / "checkpoint").glob("replay-*.npz")] == [f"replay-{final:08d}.npz"]
    # Every transition had vehicles on this scenario (4 vehicles, 10 s): all of them are in the buffer.
    assert state["replay_added"] == final

    # best.onnx runs in onnxruntime and equals the best actor's torch output; best_actor.pt re-exports.
    session = ort.InferenceSession(str(straight / "best.onnx"), providers=["CPUExecutionProvider"])
    scene = random_scene(np.random.default_rng(0), "check", vehicles=6)
    (onnx_out,) = session.run([contract.OUTPUT_NAME], scene.inputs())
    actor, _ = export.build_actor(0, straight / "best_actor.pt", contract.A_MIN, contract.A_MAX)
    with torch.no_grad():
        torch_out = actor(*(torch.from_numpy(scene.inputs()[name]) for name in contract.INPUT_NAMES)).numpy()
    np.testing.assert_allclose(onnx_out, torch_out, atol=export.TOLERANCE)
    assert export.main(["--checkpoint", str(straight / "best_actor.pt"), "--out", str(tmp_path / "re.onnx"),
                        "--golden-scenes", str(tmp_path / "none.json")]) == 0


def test_a_run_writes_tensorboard_events_that_match_its_csvs(straight: Path) -> None:
    scalars = board_scalars(straight)
    rows = read_csv(straight / "training.csv")
    for tag, column in (("eval/hypervolume", "hypervolume"), ("eval/front_size", "front_size"),
                        ("eval/collisions", "collisions"), ("eval/crash_steps", "crash_steps"),
                        ("eval/best", "best")):
        assert scalars[tag] == [(int(r["step"]), f32(r[column])) for r in rows], tag
    episodes = read_csv(straight / "episodes.csv")
    ends = episode_ends(straight)
    for tag, column in (("episode/return", "return"), ("episode/r_eff", "r_eff"), ("episode/r_env", "r_env"),
                        ("episode/r_saf", "r_saf"), ("episode/omega", "omega"), ("episode/steps", "steps"),
                        ("episode/collisions", "collisions"), ("episode/arrivals", "arrivals")):
        assert scalars[tag] == [(end, f32(e[column])) for end, e in zip(ends, episodes, strict=True)], tag
    # Updates start at step 100 (--start-steps): the losses and Q estimates of the episodes that had any.
    learning = [end for end, e in zip(ends, episodes, strict=True) if end > 100]
    for tag in ("train/critic_loss", "train/q_mean", "train/td_target_mean", "train/actor_loss"):
        assert [step for step, _ in scalars[tag]] == learning, tag
        assert all(math.isfinite(v) for _, v in scalars[tag]), tag
    assert all(v > 0 for _, v in scalars["train/critic_loss"])
    assert [v for _, v in scalars["train/buffer"]] == [float(end) for end in ends]  # every transition had vehicles
    for tag in ("speed/steps_per_s", "speed/act_ms", "speed/env_ms"):
        assert len(scalars[tag]) == len(ends) and all(v > 0 for _, v in scalars[tag]), tag


def evaluated_with_shield(run_dir: Path) -> set[bool]:
    return {json.loads(path.read_text())["config"]["shield"] for path in run_dir.glob("evals/step*/report.json")}


def test_evaluations_use_the_runs_shield_setting(straight: Path, tmp_path: Path) -> None:
    assert evaluated_with_shield(straight) == {False}  # the default: the policy's own collisions count
    shielded = tmp_path / "shielded"
    run(shielded, 150, "--shield", "on")
    assert evaluated_with_shield(shielded) == {True}
    assert all(int(e["collisions"]) == 0 for e in read_csv(shielded / "episodes.csv"))
    assert all(int(r["collisions"]) == 0 for r in read_csv(shielded / "training.csv"))


def assert_same_run(a: Path, b: Path) -> None:
    """Same actor bits, same episodes, same evaluations (but their timings)."""
    actor_a = torch.load(a / "actor.pt", weights_only=True)
    actor_b = torch.load(b / "actor.pt", weights_only=True)
    assert actor_a.keys() == actor_b.keys()
    for name, tensor in actor_a.items():
        assert torch.equal(tensor, actor_b[name]), name
    assert read_csv(a / "episodes.csv") == read_csv(b / "episodes.csv")

    def without_timing(rows: list[dict[str, str]]) -> list[dict[str, str]]:
        return [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in rows]

    assert without_timing(read_csv(a / "training.csv")) == without_timing(read_csv(b / "training.csv"))


def test_resumed_run_equals_an_uninterrupted_one(straight: Path, tmp_path: Path) -> None:
    ends = episode_ends(straight)
    first = run(tmp_path, 150)
    assert first.step == first_end_past(ends, 150)  # stopped at the end of the episode in which it reached 150
    resumed = run(tmp_path, 300, "--resume")
    assert resumed.step == ends[-1]
    assert_same_run(tmp_path, straight)
    assert (tmp_path / "best.onnx").read_bytes() == (straight / "best.onnx").read_bytes()
    assert_same_board(tmp_path, straight)


def assert_same_board(a: Path, b: Path) -> None:
    """The same TensorBoard series but those of timings: a resumed run's board reads as the uninterrupted one's."""
    timing = ("speed/", "eval/wall_s")
    series_a, series_b = board_scalars(a), board_scalars(b)
    assert series_a.keys() == series_b.keys()
    for tag in series_a:
        if not tag.startswith(timing):
            assert series_a[tag] == series_b[tag], tag
        else:
            assert [s for s, _ in series_a[tag]] == [s for s, _ in series_b[tag]], tag


class Killed(BaseException):
    """Stands for the process being killed: not an Exception, so nothing in the trainer handles it."""


def test_a_run_killed_while_writing_a_checkpoint_resumes_from_the_one_before(
        straight: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Checkpoints at every episode end (`--checkpoint-every-s 0`); the run is killed after the third one's
    replay file is written but before its state is: the resumed run starts from the second checkpoint, redoes
    the episodes since, and ends as the uninterrupted run."""
    real_save = train.atomic_torch_save
    states_written: list[int] = []

    def killed_on_third_state(obj: object, path: Path) -> None:
        if path.name == "state.pt":
            if len(states_written) == 2:
                raise Killed
            states_written.append(obj["run"]["step"])  # type: ignore[index]
        real_save(obj, path)

    monkeypatch.setattr(train, "atomic_torch_save", killed_on_third_state)
    with pytest.raises(Killed):
        run(tmp_path, 300, "--checkpoint-every-s", "0")
    monkeypatch.setattr(train, "atomic_torch_save", real_save)
    checkpoint = tmp_path / "checkpoint"
    # The previous checkpoint is whole: its state and its replay file; the third's replay file is an orphan.
    state = torch.load(checkpoint / "state.pt", weights_only=True)
    assert state["run"]["step"] == states_written[-1]
    assert (checkpoint / state["replay"]).is_file() and len(list(checkpoint.glob("replay-*.npz"))) == 2
    status = json.loads((tmp_path / "status.json").read_text())
    assert status["step"] == states_written[-1] and not status["finished"]
    resumed = run(tmp_path, 300, "--resume", "--checkpoint-every-s", "0")
    assert resumed.step == episode_ends(straight)[-1]
    assert_same_run(tmp_path, straight)
    assert len(list(checkpoint.glob("replay-*.npz"))) == 1  # the orphan went with the next checkpoint
    assert json.loads((tmp_path / "status.json").read_text())["finished"]
    # The killed process had logged the episode after its last checkpoint; the resume purged it and redid it.
    assert len(list((tmp_path / board.TB_DIR).iterdir())) == 2
    assert_same_board(tmp_path, straight)


def test_the_checkpoint_interval_bounds_the_gap_between_checkpoints(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """With a bound far above the run's length only the evaluation (step 0) and the run's end checkpoint; with 0
    every episode end does."""
    steps_saved: list[int] = []
    real_save = train.atomic_torch_save

    def recording(obj: object, path: Path) -> None:
        if path.name == "state.pt":
            steps_saved.append(obj["run"]["step"])  # type: ignore[index]
        real_save(obj, path)

    monkeypatch.setattr(train, "atomic_torch_save", recording)
    run(tmp_path / "rare", 120, "--eval-every", "1000", "--checkpoint-every-s", "100000", "--tensorboard", "off")
    assert [int(r["step"]) for r in read_csv(tmp_path / "rare" / "training.csv")] == [0]
    assert not (tmp_path / "rare" / board.TB_DIR).exists()
    assert steps_saved == [0, episode_ends(tmp_path / "rare")[-1]]
    steps_saved.clear()
    run(tmp_path / "every", 120, "--eval-every", "1000", "--checkpoint-every-s", "0")
    assert steps_saved == [0, *episode_ends(tmp_path / "every")]


def test_the_default_run_directory_is_outside_the_work_tree(monkeypatch: pytest.MonkeyPatch,
                                                            tmp_path: Path) -> None:
    monkeypatch.setenv(train.RUNS_ENV, str(tmp_path / "runs"))
    args = train.parse_args(["--scenario", "paper", "--seed", "4"])
    assert args.out == tmp_path / "runs" / "paper" / "seed4"
    monkeypatch.delenv(train.RUNS_ENV)
    assert train.default_run_dir("reference", 2) == Path.home() / "rsu-runs" / "reference" / "seed2"
    with pytest.raises(SystemExit):
        train.parse_args(["--scenario", "paper", "--seed", "4", "--checkpoint-every-s", "-1"])


def test_paper_training_episodes_default_to_300_simulated_seconds() -> None:
    # The paper scenario's own duration is an hour: as a training episode it would draw ω and evaluate once per
    # 36 000 steps as soon as the policy stops colliding.
    paper = train.parse_args(["--scenario", "paper", "--seed", "1"])
    assert paper.episode_duration == 300.0
    assert train.parse_args(["--scenario", "reference", "--seed", "1"]).episode_duration == 0.0
    kept = train.parse_args(["--scenario", "paper", "--seed", "1", "--episode-duration", "0"])
    assert kept.episode_duration == 0.0  # what runs begun with the scenario's own duration resume with
    for bad in ("-1", "nan", "inf"):
        with pytest.raises(SystemExit):
            train.parse_args(["--scenario", "paper", "--seed", "1", "--episode-duration", bad])


def test_a_run_with_every_option_of_the_plan_resumes_exactly(tmp_path: Path) -> None:
    """The options the training plan uses together, in one run: `--learners 2` (every update shared by a second
    process; unequal shares take the split's other path), `--update-every 2` (one update every second step after
    the start steps) and `--batch-vehicles` (minibatches sized by vehicles instead of graphs). The run is as
    reproducible and resumable as any: the learners restart as copies of the checkpoint's agent."""
    options = ("--learners", "2", "--lead-share", "0.4", "--update-every", "2", "--batch-vehicles", "60")
    uninterrupted = run(tmp_path / "straight", 300, *options)
    rows = read_csv(tmp_path / "straight" / "training.csv")
    assert int(rows[-1]["updates"]) == (uninterrupted.step - 100 + 1) // 2
    # Learner 0's waits at the gradient barriers are a part of its learning time.
    assert all(0.0 <= float(r["learn_wait_s"]) <= float(r["learn_s"]) for r in rows)
    run(tmp_path / "resumed", 150, *options)
    resumed = run(tmp_path / "resumed", 300, *options, "--resume")
    assert resumed.step == uninterrupted.step and resumed.episodes == uninterrupted.episodes
    assert_same_run(tmp_path / "resumed", tmp_path / "straight")
    # A checkpoint keeps how it was trained.
    with pytest.raises(train.TrainError, match="batch_vehicles"):
        run(tmp_path / "resumed", 450, "--learners", "2", "--lead-share", "0.4", "--update-every", "2", "--resume")


@pytest.mark.parametrize("extra", [["--lead-share", "0.4"], ["--learners", "2", "--lead-share", "1"]])
def test_a_lead_share_needs_learners_and_a_fraction(extra: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        train.parse_args([*COMMON, "--steps", "10", *extra])
    assert "--lead-share needs --learners 2 or more and a fraction strictly between 0 and 1" in capsys.readouterr().err


def test_resume_refuses_other_settings(straight: Path) -> None:
    with pytest.raises(train.TrainError, match="settings other than the checkpoint"):
        train.train(train.parse_args([*COMMON[:-2], "--episode-duration", "20", "--steps", "600",
                                      "--out", str(straight), "--resume"]))


def test_a_failed_evaluation_is_retried(tmp_path: Path) -> None:
    """The first `eval` fails (as a SUMO that does not start would); the trainer reruns it and goes on."""
    flag = tmp_path / "failed-once"
    wrapper = tmp_path / "flaky-harness"
    wrapper.write_text(
        "#!/bin/sh\n"
        f'if [ "$1" = eval ] && [ ! -e "{flag}" ]; then touch "{flag}"; '
        'echo "sim-harness: error: 1 of 3 jobs failed (simulated)" >&2; exit 1; fi\n'
        f'exec "{HARNESS}" "$@"\n'
    )
    wrapper.chmod(0o755)
    threads = torch.get_num_threads()
    try:
        state = train.train(train.parse_args([*COMMON, "--harness", str(wrapper), "--steps", "10",
                                              "--out", str(tmp_path / "run")]))
    finally:
        torch.set_num_threads(threads)
    assert flag.exists()
    assert len(state.training_rows) >= 1
    log = (tmp_path / "run" / "evals" / "step0000000" / "eval.log").read_text()
    assert "failed (simulated)" in log


def test_in_training_parity_tolerance_follows_rounding_and_still_catches_a_wrong_export(tmp_path: Path) -> None:
    """The tolerance of an in-training export is the floor for a seeded actor (its float32 rounding is far below
    it); a grown actor's export passes with its own tolerance, and with that tolerance an export whose decoder
    bias is off by 0.01 is still refused."""
    import copy

    import onnx
    from onnx import numpy_helper

    from model_export.networks import Actor

    torch.manual_seed(3)
    actor = Actor()
    scenes = [random_scene(np.random.default_rng(4), f"r{i}") for i in range(4)]
    assert train.parity_tolerance(actor, scenes) == train.EVAL_PARITY_TOLERANCE
    grown = copy.deepcopy(actor)
    with torch.no_grad():  # larger activations, as training grows them; the decoder keeps tanh off saturation
        for name, parameter in grown.named_parameters():
            parameter.mul_(0.05 if name.startswith("decoder") else 2.0)
    tolerance = train.parity_tolerance(grown, scenes)
    assert tolerance >= train.EVAL_PARITY_TOLERANCE
    model_bytes = train.export_actor(grown, tmp_path / "grown.onnx", "test", seed=4)
    model = onnx.load_from_string(model_bytes)
    for initializer in model.graph.initializer:
        if initializer.name == "decoder.bias":
            initializer.CopyFrom(numpy_helper.from_array(numpy_helper.to_array(initializer) + np.float32(0.01),
                                                         initializer.name))
    with pytest.raises(export.ExportError, match="differ by"):
        export.compare_backends(grown, model.SerializeToString(), scenes, tolerance=tolerance)
