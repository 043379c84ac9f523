"""Training throughput of a config (default: the tiny CPU config on the demo cache), and
how it holds up on a busy machine.

Usage: .venv/bin/python benchmarks/train.py [--cache data/demo/cache/train] [--config configs/voxel_detr_tiny.toml]
       [--baseline REF [--configs A,B] [--rounds 2]]
       [--device cpu|cuda] [--steps 20] [--batch-size 2] [--workers 2] [--threads K]
       [--wait-policy passive|active|default] [--contend N] [--policies "2:default,2:passive,1:default,1:passive"]

Measured in one run, on the same frames:
  data      frames/s of the loader alone (read + GT-Aug + flip/rotate/scale + voxelize + collate)
  step      frames/s of forward + losses + backward + optimiser step on pre-loaded batches
  train     frames/s of the two together, as `conquer train` runs them
and the ratios train / step (1.0 = the loader keeps up) and data / step.

--contend N: step and train are measured twice, idle and beside N pure-Python busy-loop
processes (started and killed by the benchmark), and reported as s/step (median of the
timed steps) with the ratio contended / idle.

--baseline REF: both tiny configs (or --configs) measured with git REF's code (a temporary
worktree) and with this tree's, in turns, each in a fresh process on the same cache, threads
and workers; prints the median s/step of each (best of --rounds turns) and the speed-ups.

--threads K sets torch's intra-op threads (default: conquer.train.threads' choice, the
cores); --threads auto runs conquer.train.threads.ThreadTuner as `conquer train` does: a
fresh tuner makes its first round of tries (untimed) at the start of each measurement,
idle and contended, as a running one does within RECHECK_EVERY steps of a change; \
--wait-policy sets OMP_WAIT_POLICY (default: as `conquer train`,
i.e. the environment's value or conquer.train.threads.DEFAULT_WAIT_POLICY; "default" is
libgomp's own). libgomp reads it when torch loads, so --policies "K:POLICY,..." measures
each policy in a fresh subprocess of this script (idle and contended, --contend N or 1)
and prints one table.

CUDA: timings are synchronised and AMP follows the config; the CUDA path is written but
unverified (no GPU is lent to this project).
"""

from __future__ import annotations

import argparse
import itertools
import json
import multiprocessing
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# --baseline measures another version's code with this script: its tree comes first on the path.
sys.path.insert(0, os.environ.get("CONQUER_BENCH_TREE", str(ROOT)))

# Nothing here imports torch at module level: OMP_WAIT_POLICY must be in the environment
# before libgomp loads (and spawned busy-loop processes stay light).
from conquer.train.threads import DEFAULT_WAIT_POLICY, set_wait_policy_env  # noqa: E402

RESULT_TAG = "RESULT "
WAIT_POLICIES = {"passive": "PASSIVE", "active": "ACTIVE", "default": None}


def _spin() -> None:
    while True:
        pass


class BusyLoops:
    """``n`` pure-Python busy-loop processes for the duration of a ``with`` block."""

    def __init__(self, n: int):
        self.n = n
        self.procs: list[multiprocessing.Process] = []

    def __enter__(self) -> BusyLoops:
        ctx = multiprocessing.get_context("spawn")  # a bare interpreter: no torch, no OpenMP threads
        for _ in range(self.n):
            p = ctx.Process(target=_spin, daemon=True)
            p.start()
            self.procs.append(p)
        time.sleep(0.5)  # let them start spinning before anything is timed
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            p.terminate()
        for p in self.procs:
            p.join(timeout=5)
            if p.is_alive():
                p.kill()
        self.procs.clear()


def _wait_policy_env(choice: str | None, env: dict[str, str]) -> str:
    """Put --wait-policy's OMP_WAIT_POLICY into ``env``; returns the value in effect ("" = libgomp's default)."""
    if choice is None:
        return set_wait_policy_env(env)
    value = WAIT_POLICIES[choice]
    if value is None:
        env.pop("OMP_WAIT_POLICY", None)
        return ""
    env["OMP_WAIT_POLICY"] = value
    return value


def _parse_policies(text: str) -> list[tuple[str, str]]:
    out = []
    for item in text.split(","):
        threads, _, policy = item.strip().partition(":")
        if not (threads == "auto" or threads.isdigit() and int(threads) >= 1) or policy not in WAIT_POLICIES:
            sys.exit(f"--policies: {item!r} is not THREADS:POLICY with POLICY one of {', '.join(WAIT_POLICIES)}")
        out.append((threads, policy))
    return out


def _args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "voxel_detr_tiny.toml"))
    ap.add_argument("--cache", default=str(ROOT / "data" / "demo" / "cache" / "train"))
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--threads", default=None, help="torch intra-op threads, or auto (default: the thread policy's)")
    ap.add_argument("--wait-policy", choices=list(WAIT_POLICIES), default=None,
                    help=f"OMP_WAIT_POLICY (default: as conquer train, {DEFAULT_WAIT_POLICY} "
                    "unless the environment sets it)")
    ap.add_argument("--contend", type=int, default=0, metavar="N", help="also measure beside N busy-loop processes")
    ap.add_argument("--policies", default=None,
                    help='compare "THREADS:POLICY,..." in subprocesses, e.g. "2:default,1:passive"')
    ap.add_argument("--baseline", default=None, metavar="REF",
                    help="also measure git REF (a worktree of it, e.g. 5fbe5aa) in turns with this tree, "
                         "same cache, threads and workers; prints both and the speed-ups")
    ap.add_argument("--configs", default="configs/voxel_detr_tiny.toml,configs/conquer_tiny.toml",
                    help="with --baseline: the configs measured (comma list)")
    ap.add_argument("--rounds", type=int, default=2, help="with --baseline: turns per version (best kept)")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # a --policies subprocess
    return ap.parse_args()


def _tuned_step(trainer, batch, tuner) -> float:
    """One train_step with the tuner's thread count (if any); its seconds."""
    import torch

    if tuner is not None:
        torch.set_num_threads(tuner.next_threads())
    t0 = time.perf_counter()
    trainer.train_step(batch)
    dt = time.perf_counter() - t0
    if tuner is not None:
        tuner.observe(dt)
    return dt


def _settled_tuner(trainer, batches, auto: bool, candidates: tuple[int, ...]):
    """A fresh tuner after its first round of tries on ``batches`` (None without --threads auto)."""
    if not auto:
        return None
    from conquer.train.threads import ThreadTuner

    tuner = ThreadTuner(candidates)
    for b in itertools.islice(itertools.cycle(batches), tuner.settle_steps):
        _tuned_step(trainer, b, tuner)
    return tuner


def _timed_steps(trainer, batches, sync, tuner=None) -> list[float]:
    """Seconds of each train_step on pre-loaded batches."""
    out = []
    for b in batches:
        out.append(_tuned_step(trainer, b, tuner))
        sync()
    return out


def _timed_train(trainer, steps: int, sync, tuner=None) -> list[float]:
    """Seconds between consecutive steps with the loader feeding them (data wait included)."""
    out = []
    t0 = time.perf_counter()
    for b in itertools.islice(iter(trainer._loader(epoch=0, start=0)), steps):
        _tuned_step(trainer, b, tuner)
        sync()
        now = time.perf_counter()
        out.append(now - t0)
        t0 = now
    return out


def measure(args: argparse.Namespace, wait_policy: str) -> dict:
    """One process's measurements (torch is imported here, after OMP_WAIT_POLICY is set)."""
    import torch

    from conquer.config import load_config, replace_train
    from conquer.train.trainer import Trainer, TrainOptions

    cfg = load_config(args.config)
    cfg = replace_train(cfg, workers=args.workers, **({"batch_size": args.batch_size} if args.batch_size else {}))
    device = torch.device(args.device)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    with tempfile.TemporaryDirectory() as tmp:
        auto = args.threads == "auto"
        trainer = Trainer(cfg, TrainOptions(cache=Path(args.cache), run_dir=Path(tmp) / "bench", device=args.device,
                                            max_steps=10 * args.steps,
                                            threads=None if args.threads in (None, "auto") else int(args.threads)))
        from conquer.train.threads import tuner_candidates

        candidates = tuner_candidates(trainer.thread_policy.intra_op)
        warm = 2
        for b in itertools.islice(iter(trainer._loader(epoch=5, start=0)), warm):  # warm-up, other frames
            trainer.train_step(b)
        # The same frames (epoch 0's first batches, same augmentation) for every timing.
        t0 = time.perf_counter()
        batches = list(itertools.islice(iter(trainer._loader(epoch=0, start=0)), args.steps))
        data_s = time.perf_counter() - t0
        sync()
        tuner = _settled_tuner(trainer, batches, auto, candidates)
        step = _timed_steps(trainer, batches, sync, tuner)
        train = _timed_train(trainer, args.steps, sync, tuner)
        chosen = {"idle": None if tuner is None else tuner.current}
        result = {"config": cfg.name, "batch_size": cfg.train.batch_size, "steps": args.steps,
                  "device": str(trainer.device),
                  "threads": torch.get_num_threads(), "interop_threads": torch.get_num_interop_threads(),
                  "wait_policy": wait_policy, "workers": args.workers, "policy": trainer.thread_policy.to_dict(),
                  "auto": auto,
                  "data_s": data_s, "step_s": step, "train_s": train}
        if args.contend:
            with BusyLoops(args.contend):
                tuner = _settled_tuner(trainer, batches, auto, candidates)
                result["contended_step_s"] = _timed_steps(trainer, batches, sync, tuner)
                result["contended_train_s"] = _timed_train(trainer, args.steps, sync, tuner)
            result["contend"] = args.contend
            chosen["contended"] = None if tuner is None else tuner.current
        result["tuner_choice"] = chosen
    return result


def _median(xs: list[float]) -> float:
    return statistics.median(xs)


def report(r: dict) -> None:
    n = r["steps"] * r["batch_size"]
    data_fps, step_fps, train_fps = n / r["data_s"], n / sum(r["step_s"]), n / sum(r["train_s"])
    print(f"{r['config']}: batch {r['batch_size']}, {r['steps']} steps, device {r['device']} "
          f"({r['threads']} threads, {r['interop_threads']} inter-op, "
          f"OMP_WAIT_POLICY {r['wait_policy'] or 'default'}), "
          f"loader workers {r['workers']}")
    print(f"data    {data_fps:8.2f} frames/s")
    print(f"step    {step_fps:8.2f} frames/s   ({1000 * sum(r['step_s']) / r['steps']:.0f} ms/step)")
    print(f"train   {train_fps:8.2f} frames/s")
    print(f"ratios  train/step {train_fps / step_fps:.2f}   data/step {data_fps / step_fps:.2f}")
    if "contend" in r:
        for kind in ("step", "train"):
            idle, busy = _median(r[f"{kind}_s"]), _median(r[f"contended_{kind}_s"])
            print(f"{kind:5s}   idle {idle:6.2f} s/step   beside {r['contend']} busy loop(s) {busy:6.2f} s/step   "
                  f"ratio {busy / idle:5.2f}")


def compare(args: argparse.Namespace) -> None:
    """Each --policies entry in a fresh subprocess (OMP_WAIT_POLICY only counts before torch loads)."""
    contend = args.contend or 1
    rows = []
    for threads, policy in _parse_policies(args.policies):
        env = dict(os.environ)
        _wait_policy_env(policy, env)
        cmd = [sys.executable, str(Path(__file__).resolve()), "--json", "--config", args.config, "--cache", args.cache,
               "--device", args.device, "--steps", str(args.steps), "--workers", str(args.workers),
               "--threads", str(threads), "--wait-policy", policy, "--contend", str(contend)]
        if args.batch_size:
            cmd += ["--batch-size", str(args.batch_size)]
        out = subprocess.run(cmd, env=env, capture_output=True, text=True)
        lines = [x for x in out.stdout.splitlines() if x.startswith(RESULT_TAG)]
        if out.returncode != 0 or not lines:
            sys.exit(f"{threads}:{policy} failed (exit {out.returncode}):\n{out.stderr[-2000:]}")
        rows.append((f"{threads}:{policy}", json.loads(lines[-1][len(RESULT_TAG):])))
        print(f"  measured {rows[-1][0]}", file=sys.stderr, flush=True)
    first = rows[0][1]
    print(f"{first['config']}: batch {first['batch_size']}, {args.steps} timed steps per cell (median s/step), "
          f"loader workers {args.workers}, {contend} busy loop(s) when contended, {os.cpu_count()} CPUs")
    head = (f"{'policy':14s} | {'idle step':>9s} | {'busy step':>9s} | {'ratio':>5s} | "
            f"{'idle train':>10s} | {'busy train':>10s} | {'ratio':>5s}")
    print(head)
    print("-" * len(head))
    for name, r in rows:
        cells = []
        for kind in ("step", "train"):
            idle, busy = _median(r[f"{kind}_s"]), _median(r[f"contended_{kind}_s"])
            cells.append((idle, busy, busy / idle))
        (a, b, c), (d, e, f) = cells
        ch = r.get("tuner_choice") or {}
        chose = f"   (tuner kept {ch.get('idle')} idle, {ch.get('contended')} busy)" if r.get("auto") else ""
        print(f"{name:14s} | {a:9.2f} | {b:9.2f} | {c:5.2f} | {d:10.2f} | {e:10.2f} | {f:5.2f}{chose}")


def _measure_in(tree: Path, args: argparse.Namespace, config: str) -> dict:
    """One measurement of ``config`` with the code of ``tree``, in a fresh process."""
    env = {**os.environ, "CONQUER_BENCH_TREE": str(tree)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--json", "--config", str(ROOT / config), "--cache",
           args.cache, "--device", args.device, "--steps", str(args.steps), "--workers", str(args.workers)]
    cmd += ["--threads", str(args.threads)] if args.threads else []
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=tree)
    lines = [x for x in out.stdout.splitlines() if x.startswith(RESULT_TAG)]
    if out.returncode != 0 or not lines:
        sys.exit(f"{tree} {config} failed (exit {out.returncode}):\n{out.stderr[-2000:]}")
    return json.loads(lines[-1][len(RESULT_TAG):])


def against_baseline(args: argparse.Namespace) -> None:
    """Each config with the baseline's code and this tree's, in turns (ABAB...), best median kept."""
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "baseline"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(base), args.baseline],
                       check=True)
        try:
            rows = []
            for config in args.configs.split(","):
                best: dict[str, dict[str, float]] = {"baseline": {}, "this tree": {}}
                for _ in range(args.rounds):
                    for name, tree in (("baseline", base), ("this tree", ROOT)):
                        r = _measure_in(tree, args, config)
                        for kind in ("step", "train"):
                            med = _median(r[f"{kind}_s"])
                            best[name][kind] = min(best[name].get(kind, med), med)
                        print(f"  measured {config} with {name}", file=sys.stderr, flush=True)
                rows.append((Path(config).stem, r["threads"], best))
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], check=False)
    print(f"--baseline {args.baseline}: median s/step over {args.steps} steps, best of {args.rounds} turns each, "
          f"loader workers {args.workers}, {os.cpu_count()} CPUs")
    head = f"{'config':16s} | threads | kind  | {'baseline':>8s} | {'this tree':>9s} | speed-up"
    print(head)
    print("-" * len(head))
    for name, threads, best in rows:
        for kind in ("step", "train"):
            a, b = best["baseline"][kind], best["this tree"][kind]
            print(f"{name:16s} | {threads:7d} | {kind:5s} | {a:8.3f} | {b:9.3f} | {a / b:7.2f}x")
    if len(rows) == 2:
        for who in ("baseline", "this tree"):
            ratio = rows[1][2][who]["step"] / rows[0][2][who]["step"]
            print(f"{rows[1][0]} / {rows[0][0]} step, {who}: {ratio:.2f}")


def main() -> None:
    args = _args()
    if not Path(args.cache).exists():
        sys.exit(f"{args.cache} not found: run `make demo` first (or pass --cache)")
    if args.baseline:
        against_baseline(args)
        return
    if args.policies:
        compare(args)
        return
    if "torch" in sys.modules:
        sys.exit("torch was imported before OMP_WAIT_POLICY could be set")
    wait_policy = _wait_policy_env(args.wait_policy, os.environ)
    result = measure(args, wait_policy)
    if args.json:
        print(RESULT_TAG + json.dumps(result), flush=True)
    else:
        report(result)


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:  # the busy loops are already gone (BusyLoops.__exit__)
        sys.exit(130)
