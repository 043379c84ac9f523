"""Deterministic batch order: a fixed permutation per (seed, epoch), sharded over ranks.

A batch is a list of ``(frame index, epoch, step in the epoch)`` keys; epoch and step
travel with every key so that augmentation (seeded per frame and epoch) and the GT-Aug
fade (which may start within an epoch) follow the trainer's counters in loader workers
too, and a resumed run sees exactly the batches the interrupted one would have seen.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from torch.utils.data import Sampler


def steps_per_epoch(num_frames: int, batch_size: int, world_size: int = 1) -> int:
    """Optimiser steps per epoch: full global batches only (every rank steps together)."""
    return num_frames // (batch_size * world_size)


class EpochBatchSampler(Sampler[list[tuple[int, int, int]]]):
    """Batches of one epoch for one rank, starting at batch ``start``."""

    def __init__(self, num_frames: int, batch_size: int, seed: int, epoch: int, start: int = 0,
                 rank: int = 0, world_size: int = 1, shuffle: bool = True):
        self.n, self.bs, self.seed, self.epoch = num_frames, batch_size, seed, epoch
        self.start, self.rank, self.world = start, rank, world_size
        self.shuffle = shuffle

    def order(self) -> np.ndarray:
        if not self.shuffle:
            return np.arange(self.n)
        return np.random.default_rng((self.seed, self.epoch)).permutation(self.n)

    def __len__(self) -> int:
        return max(steps_per_epoch(self.n, self.bs, self.world) - self.start, 0)

    def __iter__(self) -> Iterator[list[tuple[int, int, int]]]:
        order = self.order()
        global_bs = self.bs * self.world
        for step in range(self.start, steps_per_epoch(self.n, self.bs, self.world)):
            chunk = order[step * global_bs:(step + 1) * global_bs]
            mine = chunk[self.rank * self.bs:(self.rank + 1) * self.bs]
            yield [(int(i), self.epoch, step) for i in mine]
