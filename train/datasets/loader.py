"""Batches for training and evaluation, prepared by host threads running ahead of the device.

Training epoch e draws `epoch_size` sample indices uniformly with replacement from
`np.random.default_rng([*stream, e])`; sample k of the epoch is augmented with
`np.random.default_rng([*stream, e, k, 1])`. `stream` is a tuple of ints, e.g. (seed, phase index). The batches
of an epoch are therefore a pure function of (stream, epoch), whatever the number of workers or where a run was
resumed. OpenCV releases the GIL, so threads give real parallelism.

    images uint8 (B, R, R, 3) RGB (normalised on the device), labels int32 (B, R/8, R/8), -1 = ignore
"""

from __future__ import annotations

import collections
import concurrent.futures

import numpy as np

from train.datasets import augment as aug
from train.datasets.voc import Split


def _stream(seed) -> list[int]:
    return [int(s) for s in (seed if isinstance(seed, (tuple, list)) else (seed,))]


def epoch_indices(n: int, seed, epoch: int, epoch_size: int) -> np.ndarray:
    """The samples of training epoch `epoch`: (epoch_size,) indices into the split, drawn with replacement."""
    return np.random.default_rng([*_stream(seed), epoch]).integers(0, n, size=epoch_size)


def _train_sample(split: Split, index: int, resolution: int, seed, epoch: int, k: int, cfg):
    rng = np.random.default_rng([*_stream(seed), epoch, k, 1])
    img, lab = aug.augment(split.images[index], split.labels[index], resolution, rng, cfg)
    return img, aug.targets(lab, resolution)


def _eval_sample(split: Split, index: int, resolution: int):
    img, _ = aug.resize(split.images[index], split.labels[index], resolution)
    return img, aug.targets(split.labels[index], resolution)  # straight from the full-size mask


def batched(pool, jobs, batch_size: int, ahead: int):
    """Run `jobs` (callables returning tuples of arrays) on `pool`, keeping up to `ahead` batches in flight; yield
    the tuples' elements stacked, batch by batch, in order."""
    pending = collections.deque()
    jobs = iter(jobs)
    done = False
    while True:
        while not done and len(pending) < ahead * batch_size:
            job = next(jobs, None)
            if job is None:
                done = True
            else:
                pending.append(pool.submit(job))
        if not pending:
            return
        batch = [pending.popleft().result() for _ in range(min(batch_size, len(pending)))]
        yield tuple(np.stack(parts) for parts in zip(*batch))


class Loader:
    """Owns the worker threads; `train_epoch` and `eval_batches` are generators of (images, labels)."""

    def __init__(self, workers: int = 4, ahead: int = 4):
        self.pool = concurrent.futures.ThreadPoolExecutor(max(1, workers), thread_name_prefix="augment")
        self.ahead = ahead

    def train_epoch(self, split, resolution, batch_size, seed, epoch, epoch_size, cfg=aug.AugmentConfig(),
                    rows: slice | None = None):
        """epoch_size // batch_size full batches (a last partial batch is dropped). seed: int or tuple of ints.
        rows: only these rows of every batch (one process's share of a multi-process run), the same samples and
        augmentations as in the whole batch."""
        idx = epoch_indices(len(split), seed, epoch, epoch_size)
        n = (epoch_size // batch_size) * batch_size
        keep = set(range(batch_size)[rows or slice(None)])
        jobs = [
            (lambda i=int(i), k=k: _train_sample(split, i, resolution, seed, epoch, k, cfg))
            for k, i in enumerate(idx[:n]) if k % batch_size in keep
        ]
        return batched(self.pool, jobs, len(keep), self.ahead)

    def eval_batches(self, split, resolution, batch_size):
        """Every sample once, in file order; the last batch may be smaller."""
        jobs = [(lambda i=i: _eval_sample(split, i, resolution)) for i in range(len(split))]
        return batched(self.pool, jobs, batch_size, self.ahead)

    def close(self):
        self.pool.shutdown(wait=True, cancel_futures=True)
