"""Stopping a training run at a step boundary on SIGTERM (a cluster's preemption) or Ctrl-C.

While a run trains, the first SIGTERM or SIGINT only sets a flag: the step in progress
finishes, the trainer saves a resumable ``last.pt`` and stops, and the command exits with
128 + the signal's number (130 for SIGINT, 143 for SIGTERM), as a shell reports a process
the signal killed. A second Ctrl-C interrupts at once (a user who means it). Under
torchrun the flag is agreed across ranks each step (any rank's signal stops them all), so
every rank stops after the same step and rank 0's checkpoint is the whole run's.

The loader's worker processes ignore both signals: the main process decides when they stop
(a worker killed mid-batch would fail the step the main process is finishing).
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

import torch

from conquer.train.distributed import any_rank_max

#: The signals a run stops on, with the exit code a shell reports for each.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def exit_code(signum: int) -> int:
    """128 + the signal's number: 130 for SIGINT, 143 for SIGTERM."""
    return 128 + int(signum)


def signal_name(signum: int) -> str:
    return signal.Signals(signum).name


class StopSignals:
    """Context manager: inside it, SIGINT / SIGTERM are requests to stop (:meth:`requested`).

    Outside the main thread (where Python cannot install handlers) it does nothing: the
    signals keep their usual effect.
    """

    def __init__(self) -> None:
        self.received: int | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for s in STOP_SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.received is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # the second Ctrl-C: stop now
        self.received = signum

    def requested(self, device: torch.device) -> int | None:
        """The signal that asked this run to stop, on any rank (every rank gets the same answer)."""
        got = any_rank_max(float(self.received or 0), device)
        return int(got) if got else None


def ignore_stop_signals() -> None:
    """In a loader worker: leave SIGINT / SIGTERM to the main process."""
    for s in STOP_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
