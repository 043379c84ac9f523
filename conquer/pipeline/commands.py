"""What the pipeline needs to know of the commands it chains: their options, and how to run one.

The runner does not import the CLI (the CLI imports the runner): whoever runs a pipeline
hands it a :data:`CommandTree` (the CLI builds one from its click commands) and an
:data:`Execute` callable that runs one command line.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol


@dataclass(frozen=True)
class Param:
    """One option or positional argument of a command, as a pipeline stage writes it."""

    key: str  #: the stage's key for it: the parameter's name (``set`` for a ``set_`` parameter)
    positional: bool = False
    flag: bool = False  #: a boolean switch: ``opt`` when true, ``off_opt`` (if any) when false
    opt: str = ""  #: the option's first spelling, e.g. ``--max-steps`` (empty for a positional)
    off_opt: str | None = None  #: a flag's negative spelling, e.g. ``--no-tensorboard``
    several: bool = False  #: takes several values (a repeatable option, or a variadic positional)
    #: "input": names files the stage reads (they must exist, their contents key the stage);
    #: "output": a part of the stage's output folder (the output parts joined in the command's order)
    role: str | None = None
    default: Any = None  #: the value when a stage leaves it out


#: command name (a stage's ``kind``) -> stage key -> parameter
CommandTree = Mapping[str, Mapping[str, Param]]
#: runs one command line (``[kind, args...]``); raises :class:`conquer.errors.ConquerError` on failure
Execute = Callable[[list[str]], None]
#: runs one command line in several processes under torch.distributed.run, with a stage's launch options
Launch = Callable[[list[str], Mapping[str, Any]], None]


class Running(Protocol):
    """A stage's command running in a process of its own (see :data:`Start`)."""

    def poll(self) -> int | None:
        """Its exit code once it has ended (and its output is all passed on), else None."""

    def send_signal(self, sig: int) -> None:
        """Pass a signal on to it (SIGINT / SIGTERM: a training saves a checkpoint and stops)."""


#: starts one stage's command line (``name``, ``[kind, args...]``, its launch options or None) in
#: a process of its own, its output passed on with the stage's name; for pipelines run with jobs > 1
Start = Callable[[str, list[str], "Mapping[str, Any] | None"], Running]

#: A train stage's launch options (not options of `conquer train`): with any of them the stage runs
#: under ``python -m torch.distributed.run`` (torchrun), one process per GPU / CPU share.
LAUNCH_OPTIONS = ("nproc_per_node", "nnodes", "rdzv_endpoint")


def torchrun_args(launch: Mapping[str, Any]) -> list[str]:
    """torchrun's own arguments for a stage's launch options (several machines: c10d rendezvous)."""
    args = ["--nproc-per-node", str(launch.get("nproc_per_node", 1))]
    if "nnodes" in launch:
        args += ["--nnodes", str(launch["nnodes"])]
    if "rdzv_endpoint" in launch:
        args += ["--rdzv-backend", "c10d", "--rdzv-endpoint", str(launch["rdzv_endpoint"])]
    return args
