"""The latest DINO train state of a pretraining run, after every epoch: RUN/checkpoints/<epochs done>/ (orbax).

Only the newest is kept (DINO's checkpoint.pth); a save is atomic (orbax renames a finished temporary directory),
so a run killed mid-save resumes from the previous epoch. Failures are train/checkpoints.py's one-line
CheckpointError, with orbax's own log records held back (`orbax_quiet`).
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from train.checkpoints import CheckpointError, orbax_quiet, reason, training


class LatestCheckpoint:
    def __init__(self, directory):
        self.directory = Path(directory).absolute()
        try:
            with orbax_quiet():
                self._ckptr = training.Checkpointer(
                    self.directory,
                    save_decision_policy=training.save_decision_policies.FixedIntervalPolicy(1),
                    preservation_policy=training.preservation_policies.LatestN(1),
                    cleanup_tmp_directories=True)
        except Exception as e:
            raise CheckpointError(f"cannot open the checkpoints in {self.directory}: {reason(e)}") from None

    @property
    def latest_epoch(self) -> int:
        latest = self._ckptr.latest
        return 0 if latest is None else int(latest.step)

    def save(self, epoch: int, state) -> None:
        host = jax.tree.map(np.asarray, state)  # a host copy: the next step donates `state`
        try:
            with orbax_quiet():
                saved = self._ckptr.save(epoch, host)
        except Exception as e:
            raise CheckpointError(f"cannot save checkpoint {self.directory / str(epoch)}: {reason(e)}; the earlier "
                                  "checkpoint is kept") from None
        if not saved:
            raise CheckpointError(f"orbax did not save epoch {epoch} in {self.directory}")

    def load(self, epoch: int, abstract_state):
        try:
            with orbax_quiet():
                return self._ckptr.load(epoch, abstract_state)
        except Exception as e:
            raise CheckpointError(f"cannot read checkpoint {self.directory / str(epoch)}: {reason(e)}") from None

    def close(self) -> None:
        try:
            with orbax_quiet():
                self._ckptr.close()
        except Exception as e:
            raise CheckpointError(f"cannot finish writing the checkpoints in {self.directory}: {reason(e)}") from None
