"""Re-estimate BatchNorm running statistics on a few batches ("precise BN", as detectron2).

The sparse backbone's BatchNorm uses momentum 0.01 (OpenPCDet), so its running
statistics trail the weights by ~100 steps; after a short run, or before evaluating a
checkpoint taken mid-schedule, evaluation-mode features then differ from the ones the
heads were trained on. Recomputing the statistics as a plain average over ``batches``
fixes that without touching any weight.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn


@torch.no_grad()
def update_bn_stats(model: nn.Module, batches: Iterable, forward=None) -> int:
    """Recompute every BatchNorm's running mean / var as the average over ``batches``.

    ``forward(model, batch)`` runs one batch (default ``model(batch)``). Returns the number
    of batches used; with none, the statistics are left as they were.
    """
    norms = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.track_running_stats]
    if not norms:
        return 0
    saved = {m: (m.momentum, m.running_mean.clone(), m.running_var.clone(), m.num_batches_tracked.clone())
             for m in norms}
    was_training = model.training
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative moving average over the batches seen
    model.train()
    n = 0
    for batch in batches:
        (forward or (lambda mod, b: mod(b)))(model, batch)
        n += 1
    for m in norms:
        m.momentum = saved[m][0]
        if n == 0:
            m.running_mean.copy_(saved[m][1])
            m.running_var.copy_(saved[m][2])
            m.num_batches_tracked.copy_(saved[m][3])
    model.train(was_training)
    return n
