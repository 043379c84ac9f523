"""Deterministic batch order: a fixed permutation per (seed, epoch), sharded over ranks.

A batch is a list of ``(frame index, epoch, step in the epoch, GT-Aug on)`` keys: epoch and
step travel with every key so that augmentation (seeded per frame and epoch) follows the
trainer's counters in loader workers too, and a resumed run sees exactly the batches the
interrupted one would have seen; whether GT-Aug pastes is read from the run's current
:class:`~conquer.train.run_span.RunSpan` as each batch is drawn.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
from torch.utils.data import DataLoader, Sampler

from conquer.config import TrainConfig
from conquer.data.dataset import SampleKey
from conquer.train.run_span import RunSpan


def steps_per_epoch(num_frames: int, batch_size: int, world_size: int = 1) -> int:
    """Optimiser steps per epoch: full global batches only (every rank steps together)."""
    return num_frames // (batch_size * world_size)


class EpochBatchSampler(Sampler[list[SampleKey]]):
    """Batches of one epoch for one rank, starting at batch ``start``; ``span`` gives the run's
    current length (GT-Aug on throughout without one)."""

    def __init__(self, num_frames: int, batch_size: int, seed: int, epoch: int, start: int = 0,
                 rank: int = 0, world_size: int = 1, shuffle: bool = True,
                 span: Callable[[], RunSpan] | None = None):
        self.n, self.bs, self.seed, self.epoch = num_frames, batch_size, seed, epoch
        self.start, self.rank, self.world = start, rank, world_size
        self.shuffle = shuffle
        self.span = span

    def order(self) -> np.ndarray:
        if not self.shuffle:
            return np.arange(self.n)
        return np.random.default_rng((self.seed, self.epoch)).permutation(self.n)

    def __len__(self) -> int:
        return max(steps_per_epoch(self.n, self.bs, self.world) - self.start, 0)

    def __iter__(self) -> Iterator[list[SampleKey]]:
        order = self.order()
        global_bs = self.bs * self.world
        for step in range(self.start, steps_per_epoch(self.n, self.bs, self.world)):
            chunk = order[step * global_bs:(step + 1) * global_bs]
            mine = chunk[self.rank * self.bs:(self.rank + 1) * self.bs]
            gt_aug = self.span is None or self.span().gt_aug(self.epoch, step)
            yield [SampleKey(int(i), self.epoch, step, gt_aug) for i in mine]


def epoch_loader(dataset, train: TrainConfig, epoch: int, start: int, batch_size: int, rank: int, ranks: int,
                 span: Callable[[], RunSpan], collate_fn: Callable, device) -> DataLoader:
    """The loader of one epoch from batch ``start``: rank ``rank`` of ``ranks``'s ``batch_size``
    frames of every global batch, GT-Aug marked by the run's current ``span``."""
    from conquer.train.threads import worker_init

    sampler = EpochBatchSampler(len(dataset), batch_size, train.seed, epoch, start, rank, ranks, span=span)
    return DataLoader(dataset, batch_sampler=sampler, num_workers=train.workers, worker_init_fn=worker_init,
                      collate_fn=collate_fn, pin_memory=device.type == "cuda")
