"""TensorBoard event files of a training run (`OUT/tb/`), written with torch's `SummaryWriter`.

    tensorboard --logdir ~/rsu-runs        # every run, each under <scenario>/seed<S>/tb

What `model_export.train` writes, all against the environment step:

- `episode/*` at each episode's end: `return` (the scalarised `R_ω` of the episode), `r_eff`, `r_env`, `r_saf`
  (the reward vector's sums per objective), `omega`, `steps`, `collisions`, `arrivals`;
- `train/*`, means over the episode's TD3 updates (none in the start steps): `critic_loss`, `actor_loss`,
  `q_mean` (Q(s, a) of the minibatch, both critic heads), `td_target_mean`, and `buffer` (transitions stored);
- `speed/*` per episode: `steps_per_s` (environment steps over the episode's wall time, learning included),
  `act_ms`, `env_ms`, `learn_ms` per step;
- `eval/*` at each in-training evaluation, as in `training.csv`: `hypervolume`, `front_size`, `collisions`,
  `crash_steps`, `wall_s`, `best`.

The writer only reads numbers the loop has already computed: it draws from no generator and changes nothing a
checkpoint holds, so a run writes the same checkpoints and CSVs with or without it. Event files are flushed at
every checkpoint; a resumed run appends a new event file whose first event purges what the interrupted process
wrote after its last checkpoint (`purge_step`), so TensorBoard shows each step once, as the CSVs do.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Final

if TYPE_CHECKING:
    from torch.utils.tensorboard import SummaryWriter

TB_DIR: Final[str] = "tb"
"""The event files' folder inside a run directory."""
FLUSH_SECS: Final[int] = 30
TENSORBOARD_PIN: Final[str] = "tensorboard==2.21.0"
"""As pinned in model-export/pyproject.toml."""


class BoardError(RuntimeError):
    """The event files cannot be written (TensorBoard is not installed); the message says what to do."""


class Board:
    """One run's `SummaryWriter`: `scalars` at a step, `flush` with each checkpoint, `close` at the end."""

    def __init__(self, run_dir: Path, resume_step: int | None) -> None:
        """`resume_step`: the checkpoint's step when resuming (events after it are purged), None for a new run,
        whose leftover event files (an earlier run in the same directory) are removed."""
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as error:
            raise BoardError(f"TensorBoard logging needs the tensorboard package ({error}): install "
                             f"{TENSORBOARD_PIN} (scripts/setup.sh does), or train with --tensorboard off") from None
        self.log_dir = run_dir / TB_DIR
        if resume_step is None:
            shutil.rmtree(self.log_dir, ignore_errors=True)
        # Events at the checkpoint's own step were written before it and stay; later ones are redone.
        purge_step = None if resume_step is None else resume_step + 1
        self._writer: SummaryWriter = SummaryWriter(log_dir=str(self.log_dir), purge_step=purge_step,
                                                    flush_secs=FLUSH_SECS)

    def scalars(self, step: int, values: Mapping[str, float | int | None]) -> None:
        """One scalar per tag at `step`; None and NaN (a mean over nothing) are left out."""
        for tag, value in values.items():
            if value is None:
                continue
            number = float(value)
            if math.isnan(number):
                continue
            self._writer.add_scalar(tag, number, global_step=step)

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()
