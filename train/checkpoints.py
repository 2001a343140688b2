"""Per-phase orbax checkpoints: exactly the latest epoch (for --resume) and the best by validation mAcc.

    RUN/checkpoints/<phase>/<epoch>/   the train state {"params", "opt"} after that epoch (1-based)

Uses `orbax.checkpoint.v1.training.Checkpointer` with FixedIntervalPolicy(1) (every save happens: the default
continuous policy skips saves while one is in flight) and AnyPreservationPolicy([LatestN(1), BestN(1)]); the best
is ranked by (val mAcc, -epoch), so the first epoch to reach the best score is kept, like Lightning's
ModelCheckpoint(mode="max"). A save is atomic (orbax writes `<epoch>.orbax-checkpoint-tmp-*` and renames it), so
a run killed mid-save keeps its previous latest checkpoint. Restoring always passes the abstract state, so optax
NamedTuples come back as NamedTuples.

Every orbax failure (a damaged checkpoint, a full disk, any storage error) becomes one `CheckpointError` with a
one-line message; orbax's own log records and traceback prints of a failed operation are kept off stderr
(`quiet_orbax_leftovers`, `orbax_quiet`). `survey` tells intact from damaged checkpoints by loading each one, and
`set_aside` moves a damaged one out of orbax's sight (to RUN/checkpoints/damaged/), never deleting it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import re
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

from vitjax import store

training = ocp.v1.training


class CheckpointError(store.CheckpointFormatError):
    """A checkpoint that cannot be read or written; the message is one line, `why` its cause alone."""

    def __init__(self, message: str, why: str = ""):
        super().__init__(message)
        self.why = why or message


def reason(error: BaseException) -> str:
    """One line for an orbax/tensorstore failure: the innermost cause (orbax wraps it several times over), with an
    OS error (e.g. a full disk) spelled as the OS spells it."""
    while (error.__cause__ or error.__context__) is not None:
        error = error.__cause__ or error.__context__
    text = str(error).strip()
    code = re.search(r"os_error_code='(\d+)'", text)
    if code:
        return f"{os.strerror(int(code.group(1)))} (errno {code.group(1)})"
    if isinstance(error, OSError) and error.strerror:
        return error.strerror
    first = text.splitlines()[0] if text else type(error).__name__
    return first if len(first) <= 300 else first[:297] + "..."


quiet_orbax_leftovers = store.quiet_orbax_leftovers  # one definition: the store's, which every reader uses


@contextlib.contextmanager
def orbax_quiet():
    """Hold back absl/orbax log records during one orbax operation: replayed if it succeeds, dropped if it fails
    (orbax logs each failure with a full traceback from its threads; the caller reports it on one line)."""
    logger = logging.getLogger("absl")
    held = []

    def hold(record):
        held.append(record)
        return False

    logger.addFilter(hold)
    try:
        yield
    except BaseException:
        logger.removeFilter(hold)
        raise
    logger.removeFilter(hold)
    for record in held:  # a damaged _CHECKPOINT_METADATA is reported by load(), naming the checkpoint
        if not store.is_orbax_metadata_report(record):
            logger.handle(record)


def _rank(metrics):
    return (metrics["val_macc"], -metrics["epoch"])


class PhaseCheckpoints:
    """A phase's checkpoints: the latest and the best (validation mAcc) epoch are kept."""

    def __init__(self, directory):
        self.directory = Path(directory).absolute()
        try:
            with orbax_quiet():
                self._ckptr = training.Checkpointer(
                    self.directory,
                    save_decision_policy=training.save_decision_policies.FixedIntervalPolicy(1),
                    preservation_policy=self._preservation(),
                    cleanup_tmp_directories=True,  # remove what a killed save left behind
                )
        except Exception as e:
            raise CheckpointError(f"cannot open the checkpoints in {self.directory}: {reason(e)}", reason(e)) from None

    @staticmethod
    def _preservation():
        policies = training.preservation_policies
        return policies.AnyPreservationPolicy([policies.LatestN(1), policies.BestN(get_metric_fn=_rank, n=1)])

    def held(self) -> dict:
        """{epoch: its metrics (None if orbax has none)} of every checkpoint orbax holds, ascending."""
        return {int(c.step): c.metrics for c in self._ckptr.checkpoints}

    @property
    def latest_epoch(self) -> int:
        latest = self._ckptr.latest
        return 0 if latest is None else int(latest.step)

    @property
    def best_epoch(self) -> int | None:
        scored = [c for c in self._ckptr.checkpoints if c.metrics]
        return int(max(scored, key=lambda c: _rank(c.metrics)).step) if scored else None

    def best_metrics(self) -> dict | None:
        scored = [c for c in self._ckptr.checkpoints if c.metrics]
        return dict(max(scored, key=lambda c: _rank(c.metrics)).metrics) if scored else None

    def save(self, epoch: int, state, val_macc: float | None) -> None:
        """Atomic (orbax renames a finished temporary directory), so a failed save keeps the earlier checkpoints."""
        host = jax.tree.map(np.asarray, state)  # copies to host: `state` may be donated by the next step
        metrics = None if val_macc is None else {"val_macc": float(val_macc), "epoch": int(epoch)}
        try:
            with orbax_quiet():
                saved = self._ckptr.save(epoch, host, metrics=metrics)
        except Exception as e:
            raise CheckpointError(f"cannot save checkpoint {self.directory / str(epoch)}: {reason(e)}; the earlier "
                                  "checkpoints are kept", reason(e)) from None
        if not saved:
            raise CheckpointError(f"orbax did not save epoch {epoch} in {self.directory}")

    def load(self, epoch: int, abstract_state):
        if problem := store.orbax_metadata_problem(self.directory / str(epoch)):  # its metrics would be lost
            raise CheckpointError(f"cannot read checkpoint {self.directory / str(epoch)}: {problem}", problem)
        try:
            with orbax_quiet():
                return self._ckptr.load(epoch, abstract_state)
        except Exception as e:
            why = reason(e)
            raise CheckpointError(f"cannot read checkpoint {self.directory / str(epoch)}: {why}", why) from None

    def close(self):
        """Waits for orbax's background work; after a failed save orbax raises that failure again here."""
        try:
            with orbax_quiet():
                self._ckptr.close()
        except Exception as e:
            raise CheckpointError(f"cannot finish writing the checkpoints in {self.directory}: {reason(e)}",
                                  reason(e)) from None


@dataclasses.dataclass(frozen=True)
class Survey:
    """What one phase directory holds: the intact epochs with their metrics, and the damaged ones with why."""

    intact: dict  # epoch -> metrics {"val_macc", "epoch"} (None if orbax has none)
    damaged: dict  # epoch -> one-line reason

    @property
    def best(self) -> int | None:
        scored = {e: m for e, m in self.intact.items() if m}
        return max(scored, key=lambda e: _rank(scored[e])) if scored else None


def survey(directory, abstract_state) -> Survey:
    """Load every checkpoint orbax holds in `directory` (nothing is written): which are intact, which damaged."""
    ck = PhaseCheckpoints(directory)
    try:
        metrics = ck.held()
        intact, damaged = {}, {}
        for epoch in sorted(metrics, reverse=True):
            try:
                ck.load(epoch, abstract_state)
                intact[epoch] = metrics[epoch]
            except CheckpointError as e:
                damaged[epoch] = e.why
    finally:
        ck.close()
    return Survey(intact, damaged)


def set_aside(directory, epoch: int, run_dir) -> Path:
    """Move checkpoint `epoch` of phase directory `directory` to RUN/checkpoints/damaged/<phase>-<epoch>[-n]: out
    of orbax's sight (it would otherwise stay the latest, or clash with the epoch being saved again), not lost."""
    source = Path(directory) / str(epoch)
    aside = Path(run_dir) / "checkpoints" / "damaged"
    aside.mkdir(parents=True, exist_ok=True)
    target, n = aside / f"{Path(directory).name}-{epoch}", 1
    while target.exists():
        n += 1
        target = aside / f"{Path(directory).name}-{epoch}-{n}"
    source.rename(target)
    return target


def abstract(tree):
    """ShapeDtypeStruct leaves on this process's first device, keeping the container types (optax NamedTuples):
    with several processes each restores its own copy (train/steps.py's Placement then replicates it)."""
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=device), tree)


class LatestCheckpoint(PhaseCheckpoints):
    """Only the newest epoch's state, unscored (a DINO pretraining run: DINO's checkpoint.pth):
    `save(epoch, state)`."""

    @staticmethod
    def _preservation():
        return training.preservation_policies.LatestN(1)

    def save(self, epoch: int, state, val_macc: float | None = None) -> None:
        super().save(epoch, state, val_macc)
