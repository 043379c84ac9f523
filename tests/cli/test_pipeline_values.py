"""Pipeline values: ``for_each`` expansions, references between expansions, ``--from`` one
expansion or all, shared outputs, and bad values that fail before anything runs."""

from __future__ import annotations

from pathlib import Path

import pytest

from conquer.pipeline import PipelineError
from tests.support.pipelines import fails_before_running, load_pipeline, run_pipeline

REPO = Path(__file__).resolve().parents[2]


def _seeds(tmp_path: Path, extra: str = "") -> Path:
    """Data -> train x seeds -> eval per seed -> one report over every seed (no real files needed)."""
    tiny = REPO / "configs" / "voxel_detr_tiny.toml"
    path = tmp_path / "seeds.toml"
    path.write_text(f'''
[pipeline]
name = "seeds"
[pipeline.values]
seed = [0, 1, 2]
steps = 7

[stage.synth]
kind = "synth"
out_dir = "raw"

[stage.train]
kind = "train"
for_each = "seed"
config = "{tiny}"
cache = "@synth"
name = "vd_s{{seed}}"
runs = "runs"
seed = "{{seed}}"
max_steps = "{{steps}}"

[stage.eval]
kind = "eval"
for_each = "seed"
checkpoint = "@train/checkpoints/last.pt"
cache = "@synth"
out = "runs/vd_s{{seed}}/eval"

[stage.report]
kind = "report"
inputs = ["@eval", "@synth"]
out = "report"
title = "seeds {{steps}}"
{extra}''')
    return path


def test_for_each_expands_one_stage_per_value(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    _, stages = load_pipeline(_seeds(tmp_path))
    by = {s.name: s for s in stages}
    assert [s.name for s in stages] == ["synth", "train[seed=0]", "train[seed=1]", "train[seed=2]",
                                        "eval[seed=0]", "eval[seed=1]", "eval[seed=2]", "report"]
    t1 = by["train[seed=1]"]
    assert t1.base == "train" and t1.values == {"seed": 1}
    # A whole-string placeholder is the value itself (an int), one inside a string is its text;
    # a constant (steps) works in any stage, expanded or not.
    assert t1.args["seed"] == 1 and t1.args["max_steps"] == 7 and t1.args["name"] == "vd_s1"
    assert t1.output == Path("runs/vd_s1")
    assert t1.argv[t1.argv.index("--seed") + 1] == "1" and t1.argv[t1.argv.index("--max-steps") + 1] == "7"
    assert by["report"].args["title"] == "seeds 7"
    # Same value: eval[seed=1] reads train[seed=1] only.
    e1 = by["eval[seed=1]"]
    assert e1.deps == ["train[seed=1]", "synth"]
    assert e1.argv[e1.argv.index("--checkpoint") + 1] == "runs/vd_s1/checkpoints/last.pt"
    # Not expanded: every expansion, as a list, in value order.
    assert by["report"].deps == ["eval[seed=0]", "eval[seed=1]", "eval[seed=2]", "synth"]
    assert by["report"].argv[1:5] == ["runs/vd_s0/eval", "runs/vd_s1/eval", "runs/vd_s2/eval", "raw"]
    # Each expansion its own key (the value is in its command), and so are its dependants'.
    assert len({by[f"train[seed={i}]"].key for i in range(3)}) == 3
    assert len({by[f"eval[seed={i}]"].key for i in range(3)}) == 3


def test_for_each_over_two_values_and_a_named_expansion(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "p.toml"
    path.write_text('[pipeline.values]\nseed = [0, 1]\nsegs = [1, 2]\n'
                    '[stage.s]\nkind = "synth"\nfor_each = ["segs", "seed"]\nout_dir = "raw/{segs}_{seed}"\n'
                    'segments = "{segs}"\nseed = "{seed}"\n'
                    # expanded over seed only: the synth expansions of its seed, every segs (a list)
                    '[stage.r]\nkind = "report"\nfor_each = "seed"\ninputs = ["@s"]\nout = "rep/{seed}"\n'
                    # one expansion by name
                    '[stage.one]\nkind = "report"\ninputs = ["@s[segs=2,seed=1]/x"]\nout = "one"\n')
    _, stages = load_pipeline(path)
    by = {s.name: s for s in stages}
    assert [s.name for s in stages if s.base == "s"] == ["s[segs=1,seed=0]", "s[segs=1,seed=1]",
                                                        "s[segs=2,seed=0]", "s[segs=2,seed=1]"]
    assert by["s[segs=2,seed=1]"].argv == ["synth", "raw/2_1", "--segments", "2", "--seed", "1"]
    assert by["r[seed=1]"].deps == ["s[segs=1,seed=1]", "s[segs=2,seed=1]"]
    assert by["one"].deps == ["s[segs=2,seed=1]"] and by["one"].argv[1] == "raw/2_1/x"


def test_from_a_stage_reruns_all_its_expansions_or_one(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = _seeds(tmp_path)
    calls: list[list[str]] = []
    lines: list[str] = []
    first = dict(run_pipeline(path, execute=calls.append, log=lines.append))
    assert all(s == "ran" for s in first.values()) and len(calls) == 8
    assert any(m.startswith("[run ] train[seed=2] (train): conquer train ") for m in lines)
    assert all(s == "skipped" for _, s in run_pipeline(path, execute=calls.append, log=lambda m: None))

    every = dict(run_pipeline(path, from_stage="train", execute=calls.append, log=lambda m: None))
    assert every["synth"] == "skipped"
    assert all(every[f"{b}[seed={i}]"] == "ran" for b in ("train", "eval") for i in range(3))
    assert every["report"] == "ran"

    one = dict(run_pipeline(path, from_stage="train[seed=1]", execute=calls.append, log=lambda m: None))
    assert one["train[seed=1]"] == one["eval[seed=1]"] == one["report"] == "ran"
    assert one["train[seed=0]"] == one["train[seed=2]"] == one["synth"] == "skipped"

    plan = []
    dry = dict(run_pipeline(path, from_stage="eval[seed=2]", dry_run=True, execute=calls.append, log=plan.append))
    assert dry["eval[seed=2]"] == dry["report"] == "would run" and dry["eval[seed=1]"] == "skipped"
    assert "[plan] eval[seed=2] (eval): conquer eval --checkpoint runs/vd_s2/checkpoints/last.pt" in "\n".join(plan)
    with pytest.raises(PipelineError, match=r"--from train\[seed=5\]: no such stage .*train\[seed=0\]"):
        run_pipeline(path, from_stage="train[seed=5]", execute=calls.append, log=lambda m: None)


def test_two_pipelines_share_an_output_with_the_same_command(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    stage = 'kind = "synth"\nout_dir = "raw"\nsegments = 2\n'
    (tmp_path / "a.toml").write_text(f'[pipeline]\nname = "a"\n[stage.synth_train]\n{stage}')
    (tmp_path / "b.toml").write_text(f'[pipeline]\nname = "b"\n[stage.data]\n{stage}'
                                     '[stage.r]\nkind = "report"\ninputs = ["@data"]\nout = "rep"\n')
    calls: list[list[str]] = []
    assert run_pipeline(tmp_path / "a.toml", execute=calls.append, log=lambda m: None) == [("synth_train", "ran")]
    assert dict(run_pipeline(tmp_path / "b.toml", execute=calls.append, log=lambda m: None)) == {
        "data": "skipped", "r": "ran"}
    assert [c[0] for c in calls] == ["synth", "report"]


@pytest.mark.parametrize("text, message", [
    ('[pipeline.values]\nseed = [0]\n[stage.a]\nkind = "synth"\nfor_each = "sed"\nout_dir = "o{seed}"\n',
     "for_each 'sed' is not a pipeline value \\(values: seed\\)"),
    ('[stage.a]\nkind = "synth"\nfor_each = "seed"\nout_dir = "o"\n', "for_each 'seed' is not a pipeline value"),
    ('[pipeline.values]\nseed = [0]\n[stage.a]\nkind = "synth"\nfor_each = "seed"\nout_dir = "o{sed}"\n',
     "out_dir = 'o\\{sed\\}' uses \\{sed\\}, which is not a pipeline value"),
    ('[pipeline.values]\nseed = [0, 1]\n[stage.a]\nkind = "synth"\nout_dir = "o{seed}"\n',
     "stage 'a': out_dir = 'o\\{seed\\}' uses \\{seed\\}, but the stage is not expanded over seed"),
    ('[pipeline.values]\nseed = []\n[stage.a]\nkind = "synth"\nfor_each = "seed"\nout_dir = "o"\n',
     "seed is an empty list"),
    ('[pipeline.values]\nseed = 3\n[stage.a]\nkind = "synth"\nfor_each = "seed"\nout_dir = "o"\n',
     "is a single value \\(a constant\\); for_each needs a list"),
    ('[pipeline.values]\nseed = [0, 0]\n[stage.a]\nkind = "synth"\nfor_each = "seed"\nout_dir = "o{seed}"\n',
     "lists a value twice"),
    ('[pipeline.values]\nrun = ["a/b"]\n[stage.a]\nkind = "synth"\nfor_each = "run"\nout_dir = "o{run}"\n',
     "cannot be part of a stage name"),
    ('[stage."a[1]"]\nkind = "synth"\nout_dir = "o"\n', "no spaces or any of"),
    ('[pipeline.values]\nseed = [0, 1]\n[stage.a]\nkind = "synth"\nfor_each = "seed"\nout_dir = "o"\n'
     'seed = "{seed}"\n', "stages 'a\\[seed=0\\]' and 'a\\[seed=1\\]' write the same output o: its output must "
     "differ for each value"),
    ('[pipeline.values]\nseed = [0, 1]\n[stage.a]\nkind = "synth"\nfor_each = "seed"\nout_dir = "o{seed}"\n'
     '[stage.e]\nkind = "eval"\nout = "e"\ncache = "@a"\n',
     "cache = '@a' means 2 stages \\(a\\[seed=0\\], a\\[seed=1\\]\\) but --cache takes one"),
    ('[pipeline.values]\nseed = [0, 1]\n[stage.a]\nkind = "synth"\nfor_each = "seed"\nout_dir = "o{seed}"\n'
     '[stage.r]\nkind = "report"\nout = "r"\ninputs = ["@a[seed=2]"]\n',
     "uses the output of 'a\\[seed=2\\]', which is not a stage \\('a' expands to a\\[seed=0\\], a\\[seed=1\\]\\)"),
])
def test_bad_pipeline_values_fail_before_anything_runs(tmp_path, text, message, monkeypatch):
    fails_before_running(tmp_path, text, message, monkeypatch)


def test_the_demo_runs_from_wod_v2_by_one_value(tmp_path, monkeypatch):
    # The demo's data stages with format = "v2": synth writes the v2 layout, prepare reads it, and
    # the cache is the one format = "v1" gives.
    demo = (REPO / "pipelines" / "demo.toml").read_text()
    assert 'format = "v1"' in demo
    _, stages = load_pipeline(_written(tmp_path / "v2.toml", demo.replace('format = "v1"', 'format = "v2"')))
    data = [s for s in stages if s.kind in ("synth", "prepare")]
    assert len(data) == 6 and all(s.argv[s.argv.index("--format") + 1] == "v2" for s in data)
    monkeypatch.chdir(tmp_path)
    tiny = REPO / "configs" / "voxel_detr_tiny.toml"
    for fmt in ("v1", "v2"):
        text = (f'[pipeline.values]\nformat = "{fmt}"\n'
                f'[stage.synth]\nkind = "synth"\nout_dir = "raw_{fmt}"\nsegments = 1\nframes = 2\npreset = "tiny"\n'
                'format = "{format}"\n'
                f'[stage.prepare]\nkind = "prepare"\nsrc = "@synth"\nout = "cache_{fmt}"\nsplit = "train"\n'
                f'config = "{tiny}"\nworkers = 1\nformat = "{{format}}"\n')
        assert all(s == "ran" for _, s in run_pipeline(_written(tmp_path / f"{fmt}.toml", text), log=lambda m: None))
    assert (tmp_path / "raw_v2" / "lidar").is_dir() and not list((tmp_path / "raw_v2").glob("*.tfrecord"))
    from tests.data.test_prepare_v2 import assert_same_cache

    assert_same_cache(tmp_path / "cache_v1" / "train", tmp_path / "cache_v2" / "train")


@pytest.mark.parametrize("name", ["demo", "ablations", "seeds"])
def test_every_shipped_training_has_a_fixed_length(name):
    """The shipped comparisons train for a fixed number of epochs with fixed threads, never a
    time budget: the steps a minute buys depend on the model and on the machine's hour."""
    _, stages = load_pipeline(REPO / "pipelines" / f"{name}.toml")
    trains = [s for s in stages if s.kind == "train"]
    assert trains
    lengths = set()
    for s in trains:
        assert "--time-budget" not in s.argv, s.name
        lengths.add((s.argv[s.argv.index("--epochs") + 1], s.argv[s.argv.index("--threads") + 1]))
    assert lengths == {("15", "1")}


def _written(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_a_table_value_gives_each_expansion_its_own_fields(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tiny = REPO / "configs" / "voxel_detr_tiny.toml"
    path = tmp_path / "abl.toml"
    body = f'''
[pipeline.values.variant]
base = {{set = []}}
tau = {{set = ["model.query_contrast.tau=0.2", "model.ema.momentum=0.9"], steps = 3}}

[stage.synth]
kind = "synth"
out_dir = "raw"

[stage.train]
kind = "train"
for_each = "variant"
config = "{tiny}"
cache = "@synth"
name = "{{variant}}"
set = ["train.seed=1", "{{variant.set}}"]
'''
    path.write_text(body)
    _, stages = load_pipeline(path)
    by = {s.name: s for s in stages}
    assert by["train[variant=base]"].args["set"] == ["train.seed=1"]
    assert by["train[variant=tau]"].args["set"] == ["train.seed=1", "model.query_contrast.tau=0.2",
                                                    "model.ema.momentum=0.9"]
    assert by["train[variant=tau]"].args["name"] == "tau"
    # A field one of the values lacks is named, with the fields it has.
    path.write_text(body + 'max_steps = "{variant.steps}"\n')
    with pytest.raises(PipelineError, match=r"\[pipeline.values.variant\] base has no field 'steps' \(fields: set\)"):
        load_pipeline(path)
    path.write_text(body.replace("base = {set = []}", "base = 3"))
    with pytest.raises(PipelineError, match=r"\[pipeline.values.variant\] base: expected a table of fields"):
        load_pipeline(path)
