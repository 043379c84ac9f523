"""CPU thread policy: how many torch threads train, and how idle OpenMP threads wait.

torch's CPU kernels run on an OpenMP team (libgomp in the CPU wheel) of
``torch.get_num_threads()`` threads that meet at a barrier after every parallel region.
By default libgomp's idle threads spin at that barrier before sleeping. On a machine
where every core is busy (another job, the loader worker, a second training run) a
spinning thread holds a core that the descheduled thread it waits for needs, and each of
the thousands of small regions in a training step can wait a whole scheduler slice.
``benchmarks/train.py --contend 1 --policies ...`` on the 2-core machine, quiet, tiny
config, one loader worker (s/step idle / beside one busy-loop process): 2 threads
0.47 / 1.46 (train with the loader: 0.49 / 3.92), 2 threads PASSIVE 1.27 / 0.90, 1 thread
0.74 / 0.72. No fixed count is best on both an idle and a busy machine, and PASSIVE costs
more idle than it saves busy. Hence:

* intra-op threads: the cores this process may use (``os.sched_getaffinity``, which
  ``taskset`` and cgroup cpusets narrow), shared among the local ranks under torchrun,
  as torch's own default; loader workers are light (numpy, one thread each) and do not
  take a core away (2 threads with one worker: 0.49 s/step against 0.47 without);
* ``--threads auto`` (the CLI's default) adds :class:`ThreadTuner`: the first steps run
  with each candidate count (all cores, half, one) and the fastest is kept; every
  :data:`RECHECK_EVERY` steps the others are tried again for a few steps, so a job that
  starts beside ours makes the trainer drop to fewer threads, and back when it ends;
* inter-op threads: 1 (eager training runs one op at a time; the pool only serves
  ``torch.jit.fork``);
* ``OMP_WAIT_POLICY``: :data:`DEFAULT_WAIT_POLICY` (libgomp's default unless set);
  libgomp reads it once, when torch loads it, so :func:`set_wait_policy_env` runs before
  ``import torch`` at the CLI's entry point; a value already in the environment wins.

A thread count changes float summation order (1 vs 2 threads: weights differ by ~5e-4
after two steps), so a tuned run is reproducible only where its switches are the same;
``--threads N`` fixes the count (bitwise-reproducible runs and resumes).

This module imports torch only inside the functions that need it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TypeVar

T = TypeVar("T")

#: OMP_WAIT_POLICY set for conquer's commands unless the environment has one: "PASSIVE"
#: (idle threads sleep at once), "ACTIVE" (they spin), or "" (libgomp's default: spin a
#: while, then sleep; the fastest on an idle machine, see the module docstring).
DEFAULT_WAIT_POLICY = ""
#: Steps each candidate thread count runs when the tuner tries it (the minimum counts).
PROBE_STEPS = 2
#: Steps between two tries of the other candidates.
RECHECK_EVERY = 40
#: Recent steps of the current count whose median stands for it at a recheck.
RECENT_STEPS = 10
#: Another count replaces the current one when it is faster than this fraction of it.
SWITCH_MARGIN = 0.9
#: torch inter-op threads.
DEFAULT_INTEROP_THREADS = 1
#: Intra-op threads of a loader worker process (voxelising and GT-Aug are numpy).
WORKER_THREADS = 1


@dataclass(frozen=True)
class ThreadPolicy:
    """Thread settings of one training process (what :func:`choose_thread_policy` picked)."""

    intra_op: int
    inter_op: int
    #: OMP_WAIT_POLICY as this process runs with it ("" = libgomp's default).
    wait_policy: str
    cores: int
    loader_workers: int
    #: Why ``intra_op`` is what it is ("cores - workers", "--threads", "OMP_NUM_THREADS").
    source: str

    def to_dict(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        wait = self.wait_policy or "default"
        return (f"{self.intra_op} torch thread(s) ({self.source}; {self.cores} core(s), "
                f"{self.loader_workers} loader worker(s)), {self.inter_op} inter-op, OMP_WAIT_POLICY {wait}")


def available_cores() -> int:
    """Cores this process may run on (honours ``taskset`` / cpusets, unlike ``os.cpu_count``)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):  # not on Linux
        return max(os.cpu_count() or 1, 1)


def explicit_threads(environ: dict[str, str] | None = None) -> int | None:
    """The thread count a user (or torchrun) put in ``OMP_NUM_THREADS``, if it is a positive integer."""
    value = (os.environ if environ is None else environ).get("OMP_NUM_THREADS", "").strip()
    return int(value) if value.isdigit() and int(value) > 0 else None


def choose_thread_policy(loader_workers: int, cores: int | None = None, threads: int | None = None,
                         processes: int = 1, source: str | None = None) -> ThreadPolicy:
    """The policy for a training process with ``loader_workers`` loader processes.

    ``cores`` defaults to :func:`available_cores`; ``processes`` training processes (local
    DDP ranks) share them. ``threads`` (``--threads``, ``OMP_NUM_THREADS``) replaces the
    computed intra-op count; ``source`` names where it came from.
    """
    cores = available_cores() if cores is None else max(int(cores), 1)
    if threads is not None:
        intra, why = max(int(threads), 1), source or "--threads"
    else:
        intra, why = max(cores // max(processes, 1), 1), "cores"
    return ThreadPolicy(intra_op=intra, inter_op=DEFAULT_INTEROP_THREADS,
                        wait_policy=os.environ.get("OMP_WAIT_POLICY", ""), cores=cores,
                        loader_workers=loader_workers, source=why)


def set_wait_policy_env(environ: dict[str, str] | None = None, policy: str = DEFAULT_WAIT_POLICY) -> str:
    """Put ``OMP_WAIT_POLICY`` into the environment unless it is already there; returns the
    value in effect. Only has an effect on libgomp if torch is not imported yet."""
    env = os.environ if environ is None else environ
    if policy:
        env.setdefault("OMP_WAIT_POLICY", policy)
    return env.get("OMP_WAIT_POLICY", "")


def apply_thread_policy(policy: ThreadPolicy) -> ThreadPolicy:
    """Set torch's intra-op (and, if still possible, inter-op) thread counts; returns the
    policy as it took effect (the inter-op count is fixed once any parallel work ran)."""
    import torch

    torch.set_num_threads(policy.intra_op)
    if torch.get_num_interop_threads() != policy.inter_op:
        try:
            torch.set_num_interop_threads(policy.inter_op)
        except RuntimeError:  # the pool already started (an earlier run in this process)
            pass
    return ThreadPolicy(intra_op=torch.get_num_threads(), inter_op=torch.get_num_interop_threads(),
                        wait_policy=policy.wait_policy, cores=policy.cores, loader_workers=policy.loader_workers,
                        source=policy.source)


def worker_init(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: loader processes run numpy, so one torch thread each
    (more would only compete with the training threads for the same cores); SIGINT / SIGTERM
    are the main process's to act on (:mod:`conquer.train.stop_signals`)."""
    import torch

    from conquer.train.stop_signals import ignore_stop_signals

    torch.set_num_threads(WORKER_THREADS)
    ignore_stop_signals()


def tuner_candidates(threads: int) -> tuple[int, ...]:
    """The counts a tuner starting from ``threads`` tries: all, half, one (descending)."""
    return tuple(sorted({max(threads, 1), max(threads // 2, 1), 1}, reverse=True))


class ThreadTuner:
    """Keeps the fastest of a few torch thread counts, from the step times it observes.

    Call :meth:`next_threads` before a step (the count to run it with) and :meth:`observe`
    after it. The schedule of tries depends only on the number of steps observed; which
    count wins depends on the times.
    """

    def __init__(self, candidates: tuple[int, ...], probe_steps: int = PROBE_STEPS,
                 recheck_every: int = RECHECK_EVERY, margin: float = SWITCH_MARGIN):
        if not candidates or probe_steps < 1 or recheck_every < 1:
            raise ValueError("a thread tuner needs candidates, probe_steps >= 1 and recheck_every >= 1")
        self.candidates, self.probe_steps, self.recheck_every, self.margin = (
            candidates, probe_steps, recheck_every, margin)
        self.current = candidates[0]
        self._queue = [c for c in candidates for _ in range(probe_steps)] if len(candidates) > 1 else []
        self._probe: dict[int, list[float]] = {}
        self._recent: list[float] = []
        self._since = 0

    def next_threads(self) -> int:
        """The thread count the next step runs with."""
        return self._queue[0] if self._queue else self.current

    def observe(self, seconds: float) -> int | None:
        """Record the step just run (its seconds); returns the current count when this step
        ended a round of tries (changed or not), else None."""
        if self._queue:
            used = self._queue.pop(0)
            self._probe.setdefault(used, []).append(seconds)
            return self._decide() if not self._queue else None
        self._recent = (self._recent + [seconds])[-RECENT_STEPS:]
        self._since += 1
        if self._since >= self.recheck_every and len(self.candidates) > 1:
            self._queue = [c for c in self.candidates if c != self.current for _ in range(self.probe_steps)]
        return None

    def _decide(self) -> int | None:
        score = {c: min(v) for c, v in self._probe.items()}
        if self.current not in score and self._recent:
            score[self.current] = float(sorted(self._recent)[len(self._recent) // 2])
        best = min(score, key=score.get)
        old = self.current
        if best != old and (old not in score or score[best] < self.margin * score[old]):
            self.current, self._recent = best, []
        self._probe, self._since = {}, 0
        return self.current

    @property
    def settle_steps(self) -> int:
        """Steps until the first choice (the first round of tries)."""
        return self.probe_steps * len(self.candidates) if len(self.candidates) > 1 else 0

    def state(self) -> dict:
        """What a checkpoint keeps, so a resumed run goes on with the same count and schedule."""
        return {"current": self.current, "queue": list(self._queue), "since": self._since,
                "probe": {str(k): v for k, v in self._probe.items()}, "recent": list(self._recent)}

    def load_state(self, state: dict) -> None:
        if int(state["current"]) not in self.candidates:
            return  # another machine: start over from its own candidates
        self.current, self._queue, self._since = (int(state["current"]), [int(c) for c in state["queue"]],
                                                  int(state["since"]))
        self._probe = {int(k): list(v) for k, v in state["probe"].items()}
        self._recent = list(state["recent"])


def tuned_call(tuner: ThreadTuner, now: Callable[[], float], call: Callable[[], T]) -> tuple[T, int | None]:
    """``call()`` with the tuner's thread count, timed for it: (its result, the tuner's new choice or None)."""
    import torch

    if tuner.next_threads() != torch.get_num_threads():
        torch.set_num_threads(tuner.next_threads())
    t0 = now()
    out = call()
    return out, tuner.observe(now() - t0)


def run_threads(threads: int | None, tune: bool, loader_workers: int, device,
                processes: int) -> tuple[ThreadPolicy, ThreadTuner | None]:
    """A training run's thread policy, applied, and its tuner (``tune``, on the CPU, with no count
    fixed by ``threads`` or OMP_NUM_THREADS; else None)."""
    fixed = threads if threads is not None else explicit_threads()
    source = "--threads" if threads is not None else "OMP_NUM_THREADS"
    policy = apply_thread_policy(choose_thread_policy(loader_workers, threads=fixed, processes=processes,
                                                      source=source))
    tuner = ThreadTuner(tuner_candidates(policy.intra_op)) if tune and fixed is None and device.type == "cpu" else None
    return policy, tuner
