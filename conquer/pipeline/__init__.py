"""Declarative pipelines: ``pipelines/*.toml`` stages, each one `conquer` command.

A stage is a table ``[stage.NAME]`` with ``kind`` (synth / prepare / train / eval /
report) and the command's own options under their CLI names (``max_steps = 600`` is
``--max-steps 600``; positionals by their names: synth ``out_dir``, prepare ``src`` and
``out``, report ``inputs``). A value ``"@other"`` is the output of stage ``other``
(``"@other/checkpoints/last.pt"`` a path inside it) and makes ``other`` a dependency.

Pipeline values write one stage for several values. ``[pipeline.values]`` names them:
a list (``seed = [0, 1, 2]``), a single constant (``max_steps = 300``), or a table whose
keys are the values, each with its own fields (``[pipeline.values.ablation]`` with
``tau_0_2 = {set = ["model.query_contrast.tau=0.2"]}``): ``{ablation}`` is the key,
``{ablation.set}`` its field (a whole-string list field spliced into the list it is in). A stage with
``for_each = "seed"`` (or a list of names: every combination) becomes one stage per
value, named ``NAME[seed=0]`` (``NAME[seed=0,lr=0.1]``). In any string of a stage,
``{seed}`` is replaced by the value; a whole string ``"{seed}"`` becomes the value itself
(an int stays an int). A list value may be used only in a stage expanded over it; a
constant anywhere. ``"@other"`` from an expanded stage means the expansion(s) of
``other`` with the same values on the names both are expanded over: one stage when the
referring stage is expanded over all of other's names, otherwise every matching
expansion (a list; only for options that take several values, e.g. report ``inputs``).
``"@other[seed=1]"`` names one expansion. ``--from NAME`` re-runs every expansion of
NAME; ``--from 'NAME[seed=1]'`` that one (not its siblings), each with every later stage.

A train stage may also take launch options, ``nproc_per_node`` (and ``nnodes``,
``rdzv_endpoint`` for several machines): it then runs under ``python -m torch.distributed.run``,
one process per GPU (gloo on CPU), each a rank of the same `conquer train`.

``[pipeline] jobs = N`` (or ``conquer run --jobs N``) runs up to N stages at once, each in a
process of its own, a stage starting when the stages it depends on have finished
(:mod:`conquer.pipeline.parallel`); one by one in this process otherwise.

Outputs: synth ``out_dir``; prepare ``out/<split>``; train ``<runs>/<name>``; eval and
report ``out``. After a stage succeeds its output gets ``.conquer-stage.json`` with the
stage's key: a hash of its kind, its resolved command, the contents of the files it
reads from outside the pipeline (configs) and the keys of the stages it depends on. A
stage whose stamp holds the current key is skipped; a stale output is removed and
rebuilt; an interrupted train resumes (``--resume``) when its key is unchanged. The
stage's and pipeline's names are not in the key (a dependency counts by its stage table's
name, an expansion as its table unless a stage depends on several of one table): two
pipelines that declare the same command on the same output share it (the second finds it
up to date; the seeds pipeline's seed-0 stages are the demo's).

Written here rather than on a workflow tool (doit, Snakemake): those hash input files,
and our inputs are multi-GB caches whose identity is the upstream stage's key; the
runner is ~500 lines with no dependency beyond the commands it is handed
(:mod:`conquer.pipeline.commands`: the CLI passes its own).

Modules: :mod:`~conquer.pipeline.spec` (parse, expand, check, order),
:mod:`~conquer.pipeline.values` (values and placeholders),
:mod:`~conquer.pipeline.runner` (run, skip, resume), :mod:`~conquer.pipeline.parallel`
(several stages at once), :mod:`~conquer.pipeline.stamp`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from conquer.lazy_exports import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, {
    "commands": ("LAUNCH_OPTIONS", "CommandTree", "Execute", "Launch", "Param", "Running", "Start", "torchrun_args"),
    "errors": ("PipelineError",),
    "runner": ("run_pipeline",),
    "spec": ("Stage", "load_pipeline", "stage_kinds"),
    "stamp": ("STAMP", "read_stamp"),
})

if TYPE_CHECKING:
    from conquer.pipeline.commands import (
        LAUNCH_OPTIONS,
        CommandTree,
        Execute,
        Launch,
        Param,
        Running,
        Start,
        torchrun_args,
    )
    from conquer.pipeline.errors import PipelineError
    from conquer.pipeline.runner import run_pipeline
    from conquer.pipeline.spec import Stage, load_pipeline, stage_kinds
    from conquer.pipeline.stamp import STAMP, read_stamp

__all__ = ["CommandTree", "Execute", "LAUNCH_OPTIONS", "Launch", "Param", "PipelineError", "Running", "Start",
           "STAMP", "Stage", "load_pipeline", "read_stamp", "run_pipeline", "stage_kinds", "torchrun_args"]
