"""Thread policy: counts from cores and loader workers, OMP_WAIT_POLICY before torch loads, loader workers."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from conquer.config import replace_train
from conquer.train import threads
from conquer.train.threads import (
    DEFAULT_WAIT_POLICY,
    ThreadPolicy,
    ThreadTuner,
    apply_thread_policy,
    choose_thread_policy,
    explicit_threads,
    set_wait_policy_env,
    tuner_candidates,
    worker_init,
)
from conquer.train.trainer import Trainer, TrainOptions

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def keep_torch_threads():
    saved = torch.get_num_threads()
    yield
    torch.set_num_threads(saved)


def _python(code: str, env: dict[str, str] | None = None) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO,
                         env={**os.environ, **(env or {})} if env is not None else None)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_intra_op_threads_are_the_cores_shared_by_the_local_ranks():
    assert choose_thread_policy(0, cores=2).intra_op == 2
    assert choose_thread_policy(1, cores=2).intra_op == 2  # loader workers are light (one numpy thread)
    assert choose_thread_policy(2, cores=8).intra_op == 8
    assert choose_thread_policy(1, cores=8, processes=2).intra_op == 4  # two local DDP ranks share the cores
    assert choose_thread_policy(0, cores=3, processes=4).intra_op == 1  # never below one
    assert choose_thread_policy(0, cores=1).intra_op == 1
    p = choose_thread_policy(1, cores=8, threads=5)
    assert (p.intra_op, p.source) == (5, "--threads")
    assert choose_thread_policy(0, cores=8).inter_op == threads.DEFAULT_INTEROP_THREADS


def test_cores_follow_the_affinity_mask_as_taskset_sets_it():
    # One allowed core (as `taskset -c 0`), whatever os.cpu_count() says: one thread.
    code = ("import os; os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]}); "
            "from conquer.train.threads import available_cores, choose_thread_policy; "
            "print(available_cores(), choose_thread_policy(0).intra_op, os.cpu_count())")
    cores, intra, _ = _python(code).split()
    assert (cores, intra) == ("1", "1")


def test_wait_policy_setdefault_keeps_a_users_value():
    env: dict[str, str] = {}
    assert set_wait_policy_env(env, "PASSIVE") == "PASSIVE" and env == {"OMP_WAIT_POLICY": "PASSIVE"}
    env = {}
    assert set_wait_policy_env(env, "") == "" and env == {}  # libgomp's default: nothing set
    env = {"OMP_WAIT_POLICY": "ACTIVE"}
    assert set_wait_policy_env(env) == "ACTIVE" and env == {"OMP_WAIT_POLICY": "ACTIVE"}
    assert explicit_threads({"OMP_NUM_THREADS": "3"}) == 3
    assert explicit_threads({"OMP_NUM_THREADS": ""}) is None and explicit_threads({"OMP_NUM_THREADS": "x"}) is None


def test_the_cli_sets_the_wait_policy_before_torch_loads():
    code = "import sys, os; import conquer_cli.__main__; print('torch' in sys.modules, os.environ['OMP_WAIT_POLICY'])"
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    code_default = ("import sys, os; import conquer_cli.__main__; "
                    "print('torch' in sys.modules, os.environ.get('OMP_WAIT_POLICY', '-'))")
    out = subprocess.run([sys.executable, "-c", code_default], capture_output=True, text=True, cwd=REPO, env=env)
    assert out.stdout.split() == ["False", DEFAULT_WAIT_POLICY or "-"], out.stderr
    assert _python(code, {"OMP_WAIT_POLICY": "ACTIVE"}).split() == ["False", "ACTIVE"]


def test_worker_init_caps_loader_threads(keep_torch_threads):
    torch.set_num_threads(2)
    worker_init(0)
    assert torch.get_num_threads() == threads.WORKER_THREADS == 1


def test_apply_sets_torch_threads(keep_torch_threads):
    torch.set_num_threads(2)
    applied = apply_thread_policy(ThreadPolicy(intra_op=1, inter_op=1, wait_policy="PASSIVE", cores=2,
                                               loader_workers=1, source="cores"))
    assert torch.get_num_threads() == applied.intra_op == 1


def test_trainer_applies_the_policy(tiny_cache, tmp_path, monkeypatch, keep_torch_threads):
    cfg, split = tiny_cache("train")
    cfg = replace_train(cfg, batch_size=2, workers=1)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(threads, "available_cores", lambda: 4)
    trainer = Trainer(cfg, TrainOptions(cache=split, run_dir=tmp_path / "t", max_steps=1))
    assert trainer.thread_policy.intra_op == torch.get_num_threads() == 4
    assert trainer.thread_policy.source == "cores" and trainer.tuner is None
    assert trainer._loader(0, 0).worker_init_fn is worker_init
    monkeypatch.setenv("OMP_NUM_THREADS", "1")  # torchrun's, or a user's
    assert (Trainer(cfg, TrainOptions(cache=split, run_dir=tmp_path / "u", max_steps=1)).thread_policy.source
            == "OMP_NUM_THREADS")
    assert torch.get_num_threads() == 1
    trainer = Trainer(cfg, TrainOptions(cache=split, run_dir=tmp_path / "v", max_steps=1, threads=2))
    assert (trainer.thread_policy.intra_op, trainer.thread_policy.source) == (2, "--threads")


def _drive(tuner: ThreadTuner, step_time, steps: int) -> list[tuple[int, int | None]]:
    """Run ``steps`` fake steps; ``step_time(step, threads)`` gives each one's seconds."""
    out = []
    for i in range(steps):
        n = tuner.next_threads()
        out.append((n, tuner.observe(step_time(i, n))))
    return out


def test_tuner_keeps_the_faster_count_and_follows_a_busy_machine():
    assert tuner_candidates(2) == (2, 1) and tuner_candidates(8) == (8, 4, 1) and tuner_candidates(1) == (1,)
    tuner = ThreadTuner((2, 1), probe_steps=2, recheck_every=10)
    assert tuner.settle_steps == 4

    def idle_then_busy(step: int, n: int) -> float:
        busy = 30 <= step < 70  # another job runs beside ours
        return {2: 3.9 if busy else 0.49, 1: 0.8}[n]

    trace = _drive(tuner, idle_then_busy, 100)
    used = [n for n, _ in trace]
    assert used[:4] == [2, 2, 1, 1] and trace[3][1] == 2  # first round: 2 threads win when idle
    assert used[10:14] == [2] * 4  # between tries it stays
    # The busy period: the next try of 1 thread wins and it stays at 1 until 2 wins again.
    switches = [(i, c) for i, (_, c) in enumerate(trace) if c is not None]
    at_one = [i for i, c in switches if c == 1]
    back = [i for i, c in switches if c == 2 and i > 30]
    assert at_one and 30 <= at_one[0] < 50, switches
    assert back and back[-1] >= 70, switches
    busy_steps = [n for i, (n, _) in enumerate(trace) if at_one[0] < i < 70]
    assert busy_steps.count(1) > 0.8 * len(busy_steps)  # the rest are the tries of 2 threads


def test_tuner_state_resumes_the_same_schedule():
    def times(step: int, n: int) -> float:
        return 0.5 if n == 1 else 0.7

    a = ThreadTuner((2, 1), probe_steps=2, recheck_every=5)
    full = _drive(a, times, 30)
    b = ThreadTuner((2, 1), probe_steps=2, recheck_every=5)
    first = _drive(b, times, 12)
    c = ThreadTuner((2, 1), probe_steps=2, recheck_every=5)
    c.load_state(b.state())
    assert first + _drive(c, lambda s, n: times(s + 12, n), 18) == full
    with pytest.raises(ValueError):
        ThreadTuner(())


def test_trainer_tunes_threads_when_asked(tiny_cache, tmp_path, monkeypatch, keep_torch_threads):
    import json

    cfg, split = tiny_cache("train")
    cfg = replace_train(cfg, batch_size=2, workers=0)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(threads, "available_cores", lambda: 2)
    trainer = Trainer(cfg, TrainOptions(cache=split, run_dir=tmp_path / "t", max_steps=5, tune_threads=True))
    assert trainer.tuner is not None and trainer.tuner.candidates == (2, 1)
    seen = []
    trainer.on_step = lambda info: seen.append(torch.get_num_threads())
    trainer.run()
    assert seen[:4] == [2, 2, 1, 1]
    records = [json.loads(x) for x in (tmp_path / "t" / "metrics.jsonl").read_text().splitlines()]
    assert [r["threads_tuned"] for r in records if "threads_tuned" in r] == [trainer.tuner.current]
    fixed = Trainer(cfg, TrainOptions(cache=split, run_dir=tmp_path / "u", max_steps=1, tune_threads=True, threads=1))
    assert fixed.tuner is None  # a fixed count is not tuned
