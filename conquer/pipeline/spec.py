"""Pipeline files: parse, expand ``for_each`` stages, bind ``@stage`` references, check, order.

The format is described in :mod:`conquer.pipeline`. Every error of a pipeline file is
raised by :func:`load_pipeline`, before anything runs.
"""

from __future__ import annotations

import itertools
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from graphlib import CycleError, TopologicalSorter
from pathlib import Path
from typing import Any

from conquer.config.loading import config_files, find_config
from conquer.data.layout import MANIFEST_GLOB, SCHEMA_VERSION
from conquer.errors import ConquerError
from conquer.files import sha256_file, sha256_json
from conquer.nearest import did_you_mean
from conquer.pipeline.commands import LAUNCH_OPTIONS, CommandTree, Param
from conquer.pipeline.errors import PipelineError
from conquer.pipeline.stamp import read_stamp
from conquer.pipeline.values import PLACEHOLDER, Values, as_list, for_each, pipeline_values, show, substitute
from conquer.resources import resolve_shipped

# tomllib is in the standard library from Python 3.11; tomli is the same parser for 3.10.
if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib



@dataclass
class Stage:
    name: str
    kind: str
    args: dict[str, Any]
    deps: list[str] = field(default_factory=list)
    output: Path | None = None
    argv: list[str] = field(default_factory=list)
    key: str = ""
    #: The ``[stage.NAME]`` it comes from, and its pipeline values (empty unless ``for_each``).
    base: str = ""
    values: dict[str, Any] = field(default_factory=dict)
    #: Launch options (train only): run under torch.distributed.run (:data:`LAUNCH_OPTIONS`).
    launch: dict[str, Any] = field(default_factory=dict)
    #: The command's options naming files it reads (:attr:`Param.role` "input").
    input_keys: tuple[str, ...] = ()




def _refs(value: Any) -> list[str]:
    return [v[1:].split("/", 1)[0] for v in as_list(value) if isinstance(v, str) and v.startswith("@")]


def _external_inputs(st: Stage) -> list[tuple[str, str]]:
    """``(option, path)`` of the files a stage reads from outside the pipeline."""
    return [(key, v) for key in st.input_keys for v in as_list(st.args.get(key))
            if isinstance(v, str) and not v.startswith("@")]


def stage_kinds(commands: CommandTree) -> list[str]:
    """The commands a stage may run: those with an output (a parameter of role "output")."""
    return [k for k, params in commands.items() if any(p.role == "output" for p in params.values())]


#: The keys of ``[pipeline]``: its name, its values, and how many stages may run at once.
PIPELINE_KEYS = ("name", "values", "jobs")


def load_pipeline(path: str | Path, commands: CommandTree) -> tuple[dict, list[Stage]]:
    """Parse and check a pipeline file; stages in run order (``for_each`` stages expanded).
    Every error is raised here, before anything runs: unknown kind or option, a reference to
    a missing stage, a cycle, an input file that does not exist, a bad pipeline value.
    ``commands``: the options of each command a stage may run (its ``kind``). ``path`` may
    name a shipped pipeline (``demo``, ``pipelines/demo.toml`` from any folder)."""
    path = resolve_shipped(path, "pipeline", PipelineError)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise PipelineError(f"pipeline file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise PipelineError(f"{path}: not valid TOML ({exc})") from None
    unknown = set(data) - {"pipeline", "stage"}
    if unknown:
        raise PipelineError(f"{path}: unknown table {sorted(unknown)[0]!r} (expected [pipeline] and [stage.NAME])")
    meta = data.get("pipeline", {})
    extra = sorted(set(meta) - set(PIPELINE_KEYS))
    if extra:
        raise PipelineError(f"{path}: [pipeline] has no key {extra[0]!r}{did_you_mean(extra[0], PIPELINE_KEYS)} "
                            f"(known: {', '.join(PIPELINE_KEYS)})")
    jobs = meta.get("jobs", 1)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise PipelineError(f"{path}: [pipeline] jobs must be a whole number >= 1 (stages run at once), got {jobs!r}")
    values = pipeline_values(path, meta)
    raw = data.get("stage") or {}
    if not raw:
        raise PipelineError(f"{path}: no stages ([stage.NAME] tables)")
    bases = {name: _stage_table(path, name, table, commands, values) for name, table in raw.items()}
    expansions = {name: _expand(path, name, kind, args, over, values, commands)
                  for name, (kind, args, over) in bases.items()}
    stages: dict[str, Stage] = {}
    for group in expansions.values():
        for st in group:
            params = commands[st.kind]
            st.args = {k: _bind_refs(path, st, k, v, params[k], expansions) for k, v in st.args.items()}
            st.deps = list(dict.fromkeys(d for v in st.args.values() for d in _refs(v)))
            stages[st.name] = st
    order = _order(path, stages)
    for st in order:
        st.output = _output(path, st, stages, commands[st.kind])
        st.argv = _argv(st, stages, commands[st.kind])
        for key, v in _external_inputs(st):
            _check_input(path, st, key, v)
    _check_outputs(path, order, stages)
    for st in order:
        st.key = _key(st, stages)
    return meta, order


def _stage_table(path: Path, name: str, table: Any, commands: CommandTree,
                 values: Values) -> tuple[str, dict, list[str]]:
    """One ``[stage.NAME]`` checked: (its kind, its options, the pipeline values it is expanded over)."""
    if not isinstance(table, dict):
        raise PipelineError(f"{path}: stage.{name} must be a table")
    if re.search(r"[\[\]/@\s]", name):
        raise PipelineError(f"{path}: stage name {name!r}: no spaces or any of [ ] / @ in a stage name")
    args = dict(table)
    kind = args.pop("kind", None)
    kinds = stage_kinds(commands)
    if kind not in kinds:
        raise PipelineError(f"{path}: stage {name!r}: unknown kind {kind!r} (known: {', '.join(kinds)})")
    over = for_each(path, name, args.pop("for_each", None), values)
    params = commands[kind]
    for key in args:
        if key in LAUNCH_OPTIONS and kind == "train":
            _check_launch_option(path, name, key, args[key])
        elif key not in params:
            raise PipelineError(f"{path}: stage {name!r}: `conquer {kind}` has no option {key!r}"
                                f"{did_you_mean(key, [*params, *LAUNCH_OPTIONS] if kind == 'train' else params)} "
                                f"(known: {', '.join(sorted(params))}"
                                + (f"; launch options: {', '.join(LAUNCH_OPTIONS)}" if kind == "train" else "")
                                + ")")
    return kind, args, over


def _expand(path: Path, name: str, kind: str, args: dict, over: list[str], values: Values,
            commands: CommandTree) -> list[Stage]:
    """A stage table's stages: one per combination of the values it is expanded over (one without)."""
    inputs = tuple(k for k, p in commands[kind].items() if p.role == "input")
    out = []
    for combo in itertools.product(*(values.values[v] for v in over)):
        bound = dict(zip(over, combo))
        label = name + ("[" + ",".join(f"{k}={show(v)}" for k, v in bound.items()) + "]" if over else "")
        sub = {k: substitute(path, label, k, v, values, bound) for k, v in args.items()}
        launch = {k: sub.pop(k) for k in LAUNCH_OPTIONS if k in sub}
        out.append(Stage(label, kind, sub, base=name, values=bound, launch=launch, input_keys=inputs))
    return out


def _check_launch_option(path: Path, stage: str, key: str, value: Any) -> None:
    """nproc_per_node: a positive integer; nnodes: one, or ``"MIN:MAX"``; rdzv_endpoint: ``"host:port"``."""
    if isinstance(value, str) and PLACEHOLDER.search(value):
        return  # a pipeline value: checked by torchrun once substituted
    ok = {"nproc_per_node": isinstance(value, int) and not isinstance(value, bool) and value >= 1,
          "nnodes": (isinstance(value, int) and not isinstance(value, bool) and value >= 1)
          or (isinstance(value, str) and re.fullmatch(r"\d+:\d+", value) is not None),
          "rdzv_endpoint": isinstance(value, str) and re.fullmatch(r"[^\s:]+:\d+", value) is not None}[key]
    if not ok:
        want = {"nproc_per_node": "a positive integer", "nnodes": 'a positive integer or "MIN:MAX"',
                "rdzv_endpoint": '"host:port"'}[key]
        raise PipelineError(f"{path}: stage {stage!r}: {key} must be {want}, got {value!r}")


def _bind_refs(path: Path, st: Stage, option: str, value: Any, param: Param,
               expansions: dict[str, list[Stage]]) -> Any:
    """Rewrite ``"@base/sub"`` into the concrete ``"@base[v=..]/sub"`` it means for stage ``st``."""
    items = as_list(value)
    if not any(isinstance(v, str) and v.startswith("@") for v in items):
        return value
    out: list = []
    for v in items:
        if not (isinstance(v, str) and v.startswith("@")):
            out.append(v)
            continue
        target, slash, sub = v[1:].partition("/")
        base = target.split("[", 1)[0]
        group = expansions.get(base)
        if group is None:
            raise PipelineError(f"{path}: stage {st.name!r} uses the output of {target!r}, which is not a stage "
                                f"(stages: {', '.join(expansions)})")
        if target != base:  # one expansion by name
            match = [e for e in group if e.name == target]
            if not match:
                raise PipelineError(f"{path}: stage {st.name!r} uses the output of {target!r}, which is not a stage "
                                    f"({base!r} expands to {', '.join(e.name for e in group)})")
        else:
            match = [e for e in group if all(st.values.get(k, x) == x for k, x in e.values.items())]
        if len(match) > 1 and not param.several:
            over = sorted(set(group[0].values) - set(st.values))
            raise PipelineError(f"{path}: stage {st.name!r}: {option} = {v!r} means {len(match)} stages "
                                f"({', '.join(e.name for e in match)}) but --{option.replace('_', '-')} takes one: "
                                f"expand {st.base!r} over {', '.join(over)} too (for_each), or name one expansion")
        out += [f"@{e.name}{slash}{sub}" for e in match]
    return out if isinstance(value, list) or len(out) != 1 else out[0]


def _upstream(name: str, stages: dict[str, Stage]) -> set[str]:
    seen: set[str] = set()
    todo = list(stages[name].deps)
    while todo:
        d = todo.pop()
        if d not in seen:
            seen.add(d)
            todo += stages[d].deps
    return seen


def _check_outputs(path: Path, order: list[Stage], stages: dict[str, Stage]) -> None:
    """Outputs are distinct, never the working folder or above it, and a stage's output
    holds another's only when that one depends on it (it is rebuilt whenever its parent is);
    an existing output must carry a pipeline stamp (we never delete what we did not make)."""
    cwd = Path.cwd().resolve()
    upstream = {st.name: _upstream(st.name, stages) for st in order}
    resolved = {st.name: st.output.resolve() for st in order}
    owners: dict[Path, str] = {}
    for st in order:
        out = resolved[st.name]
        if out == cwd or out in cwd.parents or out == Path(out.anchor):
            raise PipelineError(f"{path}: stage {st.name!r} would write into {st.output} (the working folder or "
                                "above it): give it a folder of its own")
        other = owners.setdefault(out, st.name)
        if other != st.name:
            hint = ""
            if stages[other].base == st.base and st.values:
                hint = (f": its output must differ for each value, e.g. with "
                        f"{' '.join('{' + k + '}' for k in st.values)} in it")
            raise PipelineError(f"{path}: stages {other!r} and {st.name!r} write the same output {st.output}{hint}")
    for st in order:
        for other in order:
            if (other is not st and resolved[st.name] in resolved[other.name].parents
                    and st.name not in upstream[other.name]):
                raise PipelineError(f"{path}: stage {other.name!r} writes inside the output of {st.name!r} "
                                    f"({other.output}) without depending on it")
        if st.output.exists() and any(st.output.iterdir()) and read_stamp(st.output) is None:
            raise PipelineError(f"{path}: stage {st.name!r}: {st.output} exists but was not written by a conquer "
                                "pipeline (no .conquer-stage.json): move it away, or delete it to let the stage "
                                "rebuild it")


def _order(path: Path, stages: dict[str, Stage]) -> list[Stage]:
    """Dependencies first, otherwise the file's order."""
    sorter = TopologicalSorter({n: s.deps for n, s in stages.items()})
    try:
        sorter.prepare()
    except CycleError as exc:
        cycle = " -> ".join(exc.args[1])
        raise PipelineError(f"{path}: the stages form a cycle: {cycle}") from None
    position = {n: i for i, n in enumerate(stages)}  # the file's order; a stage's expansions in value order
    order = []
    while sorter.is_active():
        ready = sorted(sorter.get_ready(), key=position.get)
        for n in ready:
            order.append(stages[n])
            sorter.done(n)
    return order


def _output(path: Path, st: Stage, stages: dict[str, Stage], params: Mapping[str, Param]) -> Path:
    """The stage's output folder: its command's output options joined in the command's order
    (prepare ``out/split``, train ``runs/name``), a default standing in for one left out."""
    a = {k: _resolve(v, stages) for k, v in st.args.items()}
    parts = []
    for key, p in params.items():
        if p.role != "output":
            continue
        value = a.get(key, p.default)
        if value is None:
            raise PipelineError(f"{path}: stage {st.name!r} ({st.kind}) needs {key!r}: it names the stage's output")
        parts.append(str(value))
    return Path(*parts)


def _resolve(value: Any, stages: dict[str, Stage]) -> Any:
    if isinstance(value, list):
        return [_resolve(v, stages) for v in value]
    if isinstance(value, str) and value.startswith("@"):
        name, _, sub = value[1:].partition("/")
        out = stages[name].output
        return str(out / sub) if sub else str(out)
    return value


def _argv(st: Stage, stages: dict[str, Stage], params: Mapping[str, Param]) -> list[str]:
    """``[kind, positionals in the command's order..., --option value...]``."""
    positional = [str(v) for k, p in params.items() if p.positional and k in st.args
                  for v in as_list(_resolve(st.args[k], stages))]
    options: list[str] = []
    for key, value in st.args.items():
        p = params[key]
        if p.positional:
            continue
        value = _resolve(value, stages)
        if p.flag:
            if value:
                options.append(p.opt)
            elif p.off_opt:
                options.append(p.off_opt)
            continue
        for v in as_list(value):
            options += [p.opt, str(v)]
    return [st.kind, *positional, *options]


def _check_input(path: Path, st: Stage, key: str, value: str) -> None:
    """An input from outside the pipeline exists; a config may also name a shipped one."""
    if key == "config":
        try:
            find_config(value)
        except ConquerError as exc:
            raise PipelineError(f"{path}: stage {st.name!r}: {exc}") from None
    elif not Path(value).exists():
        raise PipelineError(f"{path}: stage {st.name!r}: {key} {value} does not exist")


def _file_digest(path: Path) -> str:
    if path.is_file():
        return sha256_file(path)
    # A prepared split (an input from outside the pipeline) is known by its manifests.
    manifests = sorted(path.glob(MANIFEST_GLOB)) if path.is_dir() else []
    return sha256_json([sha256_file(m) for m in manifests]) if manifests else str(path.resolve())


def _dep_keys(st: Stage, stages: dict[str, Stage]) -> dict[str, str]:
    """The keys of the stages ``st`` depends on, each by its stage table's name: an expansion
    (``train[run=s0]``) counts as its table (``train``) unless ``st`` depends on several
    expansions of one table. So a command on an output is one key whichever pipeline declares
    it, expanded or not (the seeds pipeline's seed 0 is the demo's stage)."""
    bases = [stages[d].base for d in st.deps]
    return {(stages[d].base if bases.count(stages[d].base) == 1 else d): stages[d].key for d in st.deps}


def _key(st: Stage, stages: dict[str, Stage]) -> str:
    external = {}
    for key, v in _external_inputs(st):
        if key == "config":  # a config (a file or a shipped name) counts with its base files
            files = config_files(v)
            external[v] = _file_digest(files[0])
            external.update({str(f): _file_digest(f) for f in files[1:]})
        else:
            external[v] = _file_digest(Path(v))
    blob = {"kind": st.kind, "argv": st.argv, "external": external, "deps": _dep_keys(st, stages)}
    if st.launch:  # the world size changes the result (the global batch); keys without it stay as they were
        blob["launch"] = st.launch
    if st.kind == "prepare":  # a cache of another schema is rebuilt, not skipped into a refusal downstream
        blob["cache_schema"] = SCHEMA_VERSION
    return sha256_json(blob)[:16]

