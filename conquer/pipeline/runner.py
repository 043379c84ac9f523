"""Run a pipeline: each stage's command in order, skipping stages that are up to date."""

from __future__ import annotations

import shlex
import shutil
import time
from collections.abc import Callable
from pathlib import Path

from conquer.errors import ConquerError
from conquer.pipeline.commands import LAUNCH_OPTIONS, CommandTree, Execute, Launch, Start, torchrun_args
from conquer.pipeline.errors import PipelineError
from conquer.pipeline.parallel import run_parallel
from conquer.pipeline.spec import Stage, load_pipeline
from conquer.pipeline.stamp import read_stamp, write_stamp


def run_pipeline(path: str | Path, commands: CommandTree, execute: Execute, force: bool = False,
                 from_stage: str | None = None, dry_run: bool = False,
                 log: Callable[[str], None] = print, launch: Launch | None = None,
                 jobs: int | None = None, start: Start | None = None) -> list[tuple[str, str]]:
    """Run the stages in order; returns ``(stage, "ran" | "skipped" | "would run")`` per stage.

    ``commands`` are the options of the commands the stages run, ``execute`` runs one command line,
    ``launch`` one under torch.distributed.run (stages with launch options). ``jobs`` (default: the
    pipeline's ``[pipeline] jobs``, else 1) stages may run at once, each started by ``start`` in
    a process of its own, as soon as the stages it depends on have finished.
    """
    meta, stages = load_pipeline(path, commands)
    if launch is None and any(st.launch for st in stages):
        raise PipelineError(f"{path}: a stage has launch options ({', '.join(LAUNCH_OPTIONS)}) but this runner "
                            "was given no way to launch torch.distributed.run")
    jobs = meta.get("jobs", 1) if jobs is None else jobs  # the pipeline's: checked by load_pipeline
    if jobs < 1:
        raise PipelineError(f"jobs must be at least 1, got {jobs}")
    plan = _Plan(stages, _rerun_from(stages, from_stage), force, dry_run, log)
    if jobs > 1 and not dry_run:
        if start is None:
            raise PipelineError(f"{path}: {jobs} jobs at once need a way to start a stage in its own process")
        return run_parallel(plan, jobs, start)
    for st in stages:
        argv = plan.begin(st)
        if argv is None:
            continue
        t0 = time.perf_counter()
        try:
            if st.launch:
                launch(argv, st.launch)
            else:
                execute(argv)
        except PipelineError:
            raise
        except ConquerError as exc:
            raise PipelineError(f"stage {st.name!r} ({st.kind}) failed: {exc}; fix it and re-run "
                                f"(finished stages are kept)") from None
        plan.finish(st, argv, t0)
    return plan.done


class _Plan:
    """Which stages run and which are skipped, and their stamps (shared by the serial and
    parallel runners)."""

    def __init__(self, stages: list[Stage], rerun: set[str], force: bool, dry_run: bool,
                 log: Callable[[str], None]):
        self.stages, self.rerun, self.force, self.dry_run, self.log = stages, rerun, force, dry_run, log
        self.done: list[tuple[str, str]] = []
        self.ran: set[str] = set()

    def begin(self, st: Stage) -> list[str] | None:
        """The stage's command line, its output made ready and stamped "running"; None when it is
        up to date (or in a dry run)."""
        stamp = read_stamp(st.output)
        fresh = stamp is not None and stamp.get("key") == st.key and stamp.get("status") == "done"
        # A stage whose upstream ran in this call is stale even with the same key (e.g. a
        # deleted run folder retrained: its results are new).
        upstream_ran = bool(self.ran & set(st.deps))
        if fresh and not self.force and st.name not in self.rerun and not upstream_ran:
            self.log(f"[skip] {st.name} ({st.kind}): up to date -> {st.output}")
            self.done.append((st.name, "skipped"))
            return None
        argv = list(st.argv)
        resumable = (st.kind == "train" and stamp is not None and stamp.get("key") == st.key
                     and stamp.get("status") == "running" and (st.output / "checkpoints" / "last.pt").exists()
                     and not self.force and st.name not in self.rerun and not upstream_ran)
        if self.dry_run:
            self.log(f"[plan] {st.name} ({st.kind}): {_shown(st, argv)}{' --resume' if resumable else ''}")
            self.done.append((st.name, "would run"))
            self.ran.add(st.name)  # its downstream would re-run too
            return None
        if resumable:
            argv.append("--resume")
        elif stamp is not None and st.output.exists():
            # Our own stale or partial output (it has a stamp: _check_outputs refused any other).
            # prepare resumes by itself when its command is unchanged.
            if not (st.kind == "prepare" and stamp.get("key") == st.key):
                shutil.rmtree(st.output)
        self.log(f"[run ] {st.name} ({st.kind}): {_shown(st, argv)}")
        write_stamp(st.output, {"stage": st.name, "key": st.key, "status": "running", "argv": argv})
        return argv

    def finish(self, st: Stage, argv: list[str], t0: float) -> None:
        """Stamp a stage that succeeded as done."""
        write_stamp(st.output, {"stage": st.name, "key": st.key, "status": "done", "argv": argv,
                                 "seconds": round(time.perf_counter() - t0, 1)})
        self.done.append((st.name, "ran"))
        self.ran.add(st.name)


def _rerun_from(stages: list[Stage], from_stage: str | None) -> set[str]:
    """The stages ``--from`` re-runs: the named stage (every expansion of a base name) and all after it."""
    if from_stage is None:
        return set()
    names = [s.name for s in stages]
    # A base name means all its expansions; one expansion leaves its siblings alone
    # (unless they depend on it: then they re-run as its downstream).
    picked = [s for s in stages if from_stage in (s.name, s.base)]
    if not picked:
        bases = list(dict.fromkeys(s.base for s in stages))
        expanded = [s.name for s in stages if s.values]
        raise PipelineError(f"--from {from_stage}: no such stage (stages: {', '.join(bases)}"
                            + (f"; expansions: {', '.join(expanded)})" if expanded else ")"))
    start = names.index(picked[0].name)
    siblings = {s.name for s in stages if s.base == picked[0].base} - {s.name for s in picked}
    return set(names[start:]) - siblings


def _shown(st: Stage, argv: list[str]) -> str:
    """The command line as a user would type it (under torchrun for a stage with launch options)."""
    command = f"conquer {shlex.join(argv)}"
    if not st.launch:
        return command
    return f"torchrun {shlex.join(torchrun_args(st.launch))} -m conquer_cli {shlex.join(argv)}"
