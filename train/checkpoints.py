"""Per-phase orbax checkpoints: exactly the latest epoch (for --resume) and the best by validation mAcc.

    RUN/checkpoints/<phase>/<epoch>/   the train state {"params", "opt"} after that epoch (1-based)

Uses `orbax.checkpoint.v1.training.Checkpointer` with FixedIntervalPolicy(1) (every save happens: the default
continuous policy skips saves while one is in flight) and AnyPreservationPolicy([LatestN(1), BestN(1)]); the best
is ranked by (val mAcc, -epoch), so the first epoch to reach the best score is kept, like Lightning's
ModelCheckpoint(mode="max"). A save is atomic (orbax writes `<epoch>.orbax-checkpoint-tmp-*` and renames it), so
a run killed mid-save keeps its previous latest checkpoint. Restoring always passes the abstract state, so optax
NamedTuples come back as NamedTuples.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp

training = ocp.v1.training


def _rank(metrics):
    return (metrics["val_macc"], -metrics["epoch"])


class PhaseCheckpoints:
    def __init__(self, directory):
        self.directory = Path(directory).absolute()
        policies = training.preservation_policies
        self._ckptr = training.Checkpointer(
            self.directory,
            save_decision_policy=training.save_decision_policies.FixedIntervalPolicy(1),
            preservation_policy=policies.AnyPreservationPolicy(
                [policies.LatestN(1), policies.BestN(get_metric_fn=_rank, n=1)]
            ),
            cleanup_tmp_directories=True,  # remove what a killed save left behind
        )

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

    def save(self, epoch: int, state, val_macc: float) -> None:
        host = jax.tree.map(np.asarray, state)  # copies to host: `state` may be donated by the next step
        saved = self._ckptr.save(epoch, host, metrics={"val_macc": float(val_macc), "epoch": int(epoch)})
        if not saved:
            raise RuntimeError(f"orbax did not save epoch {epoch} in {self.directory}")

    def load(self, epoch: int, abstract_state):
        return self._ckptr.load(epoch, abstract_state)

    def close(self):
        self._ckptr.close()


def abstract(tree):
    """ShapeDtypeStruct leaves on the first device, keeping the container types (optax NamedTuples)."""
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=device), tree)
