"""Run a pipeline: each stage's command in order, skipping stages that are up to date."""

from __future__ import annotations

import shlex
import shutil
import time
from collections.abc import Callable
from pathlib import Path

from conquer.errors import ConquerError
from conquer.pipeline.commands import LAUNCH_OPTIONS, CommandTree, Execute, Launch, torchrun_args
from conquer.pipeline.errors import PipelineError
from conquer.pipeline.spec import Stage, load_pipeline
from conquer.pipeline.stamp import read_stamp, write_stamp


def run_pipeline(path: str | Path, commands: CommandTree, execute: Execute, force: bool = False,
                 from_stage: str | None = None, dry_run: bool = False,
                 log: Callable[[str], None] = print, launch: Launch | None = None) -> list[tuple[str, str]]:
    """Run the stages in order; returns ``(stage, "ran" | "skipped" | "would run")`` per stage.

    ``commands`` are the options of the commands the stages run, ``execute`` runs one command line,
    ``launch`` one under torch.distributed.run (stages with launch options).
    """
    _, stages = load_pipeline(path, commands)
    if launch is None and any(st.launch for st in stages):
        raise PipelineError(f"{path}: a stage has launch options ({', '.join(LAUNCH_OPTIONS)}) but this runner "
                            "was given no way to launch torch.distributed.run")
    rerun = _rerun_from(stages, from_stage)
    done = []
    ran: set[str] = set()
    for st in stages:
        stamp = read_stamp(st.output)
        fresh = stamp is not None and stamp.get("key") == st.key and stamp.get("status") == "done"
        # A stage whose upstream ran in this call is stale even with the same key (e.g. a
        # deleted run folder retrained: its results are new).
        upstream_ran = bool(ran & set(st.deps))
        if fresh and not force and st.name not in rerun and not upstream_ran:
            log(f"[skip] {st.name} ({st.kind}): up to date -> {st.output}")
            done.append((st.name, "skipped"))
            continue
        argv = list(st.argv)
        resumable = (st.kind == "train" and stamp is not None and stamp.get("key") == st.key
                     and stamp.get("status") == "running" and (st.output / "checkpoints" / "last.pt").exists()
                     and not force and st.name not in rerun and not upstream_ran)
        if dry_run:
            log(f"[plan] {st.name} ({st.kind}): {_shown(st, argv)}{' --resume' if resumable else ''}")
            done.append((st.name, "would run"))
            ran.add(st.name)  # its downstream would re-run too
            continue
        if resumable:
            argv.append("--resume")
        elif stamp is not None and st.output.exists():
            # Our own stale or partial output (it has a stamp: _check_outputs refused any other).
            # prepare resumes by itself when its command is unchanged.
            if not (st.kind == "prepare" and stamp.get("key") == st.key):
                shutil.rmtree(st.output)
        log(f"[run ] {st.name} ({st.kind}): {_shown(st, argv)}")
        write_stamp(st.output, {"stage": st.name, "key": st.key, "status": "running", "argv": argv})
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
        write_stamp(st.output, {"stage": st.name, "key": st.key, "status": "done", "argv": argv,
                                 "seconds": round(time.perf_counter() - t0, 1)})
        done.append((st.name, "ran"))
        ran.add(st.name)
    return done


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
