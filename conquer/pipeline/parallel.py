"""Run a pipeline's stages several at a time: each in a process of its own, started as soon as
the stages it depends on have finished, at most ``jobs`` at once, in the pipeline's order.

The two tiny trainings of the demo are independent: on a 2-core machine each runs with one
torch thread beside the other, which is faster in total than one after the other at two
threads each (a CPU step with 2 threads is ~1.25x one with 1 thread, not 2x), and a
single-thread run is bitwise reproducible.

A stage that fails stops new stages from starting; those running are waited for (a training
keeps its checkpoint), then the failure is raised. The stage processes run in sessions of
their own; SIGINT (Ctrl-C) and SIGTERM reaching the runner are passed on to each of them once,
and the runner waits for them to stop (a training finishes its step and saves) before it exits.
"""

from __future__ import annotations

import signal
import threading
import time
from typing import Any

from conquer.pipeline.commands import Running, Start
from conquer.pipeline.errors import PipelineError
from conquer.pipeline.spec import Stage

#: Seconds between two looks at the running stages.
POLL_S = 0.2


class StageInterrupted(KeyboardInterrupt):
    """The runner was stopped by a signal while stages ran (they were stopped and waited for)."""

    def __init__(self, sig: int):
        super().__init__(signal.Signals(sig).name)
        self.signal = sig


def run_parallel(plan: Any, jobs: int, start: Start) -> list[tuple[str, str]]:
    """Run ``plan``'s stages (a :class:`conquer.pipeline.runner._Plan`) ``jobs`` at a time."""
    pending: list[Stage] = list(plan.stages)
    running: dict[str, tuple[Stage, list[str], Running, float]] = {}
    finished: set[str] = set()
    failed: list[str] = []
    stop = _SignalForwarder(running)
    with stop:
        try:
            while pending or running:
                _start_ready(plan, pending, running, finished, jobs if not failed and stop.signal is None else 0,
                             start)
                if not running:
                    break
                time.sleep(POLL_S)
                _collect(plan, running, finished, failed)
        except BaseException:
            # The runner itself failed (a stage that could not start, a bug): its stage processes
            # run in sessions of their own, so stop them rather than leave them running.
            _stop_all(running)
            raise
    if stop.signal is not None:
        raise StageInterrupted(stop.signal)
    if failed:
        raise PipelineError("; ".join(failed) + " (its messages are above); fix it and re-run "
                            "(finished stages are kept)")
    return plan.done


def _start_ready(plan: Any, pending: list[Stage], running: dict, finished: set[str], jobs: int,
                 start: Start) -> None:
    """Start the pending stages whose dependencies have finished, in order, up to ``jobs`` running."""
    while len(running) < jobs:
        st = next((s for s in pending if all(d in finished for d in s.deps)), None)
        if st is None:
            return
        pending.remove(st)
        argv = plan.begin(st)
        if argv is None:
            finished.add(st.name)
            continue
        running[st.name] = (st, argv, start(st.name, argv, st.launch or None), time.perf_counter())


def _collect(plan: Any, running: dict, finished: set[str], failed: list[str]) -> None:
    """Stamp the stages that ended well, note the ones that failed."""
    for name, (st, argv, proc, t0) in list(running.items()):
        rc = proc.poll()
        if rc is None:
            continue
        del running[name]
        if rc == 0:
            plan.finish(st, argv, t0)
            finished.add(name)
        else:
            failed.append(f"stage {name!r} ({st.kind}) exited with {rc}")


def _stop_all(running: dict) -> None:
    """SIGTERM to every running stage, and wait for them (a training saves its checkpoint)."""
    for _, _, proc, _ in running.values():
        proc.send_signal(signal.SIGTERM)
    while any(proc.poll() is None for _, _, proc, _ in running.values()):
        time.sleep(POLL_S)


class _SignalForwarder:
    """While stages run: SIGINT / SIGTERM recorded (no new stage starts) and passed on to them."""

    def __init__(self, running: dict):
        self.running = running
        self.signal: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _SignalForwarder:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, sig: int, frame) -> None:
        self.signal = sig
        # The stages run in sessions of their own (a terminal's Ctrl-C reaches only the
        # runner), so each signal reaches them once, from here: a second Ctrl-C stops at once.
        for _, _, proc, _ in self.running.values():
            proc.send_signal(sig)

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
