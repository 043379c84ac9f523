"""`conquer run` on a miniature pipeline, `conquer report` checked against the metrics files,
`conquer show`, and pipeline files that must fail before anything runs."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import pytest

from conquer.pipeline import PipelineError
from tests.support.pipelines import EXECUTE, fails_before_running, load_pipeline, run_pipeline

REPO = Path(__file__).resolve().parents[2]


#: The miniature pipeline's data stages (synth and prepare, train and val).
_MINI_DATA = '''
[pipeline]
name = "mini"

[stage.synth_train]
kind = "synth"
out_dir = "{root}/raw/train"
segments = 2
frames = 2
preset = "tiny"
seed = 3

[stage.synth_val]
kind = "synth"
out_dir = "{root}/raw/val"
segments = 1
frames = 2
preset = "tiny"
seed = 4

[stage.prepare_train]
kind = "prepare"
src = "@synth_train"
out = "{root}/cache"
split = "train"
config = "{tiny}"

[stage.prepare_val]
kind = "prepare"
src = "@synth_val"
out = "{root}/cache"
split = "val"
config = "{tiny}"
'''


def _mini(root: Path) -> str:
    """synth -> prepare -> 4 trainings (Voxel-DETR, ConQueR, two ablation variants) of one
    step -> eval (top-300 and score >= 0.1, with and without NMS) -> report."""
    tiny, qc = REPO / "configs" / "voxel_detr_tiny.toml", REPO / "configs" / "conquer_tiny.toml"
    text = _MINI_DATA.format(root=root, tiny=tiny)
    trains = {"vd": (tiny, []), "qc": (qc, []), "qc_kd": (qc, ['model.query_contrast.similarity="kd_mse"']),
              "qc_tau": (qc, ["model.query_contrast.tau=0.2"])}
    for name, (cfg, sets) in trains.items():
        text += f'''
[stage.train_{name}]
kind = "train"
config = "{cfg}"
cache = "@prepare_train"
name = "{name}"
runs = "{root}/runs"
max_steps = 1
batch_size = 2
workers = 0
set = {json.dumps(sets)}
'''
        for sel, opts in (("top300", "score_threshold = 0.0\ntop_n = 300"), ("score", "score_threshold = 0.1")):
            text += f'''
[stage.eval_{name}_{sel}]
kind = "eval"
checkpoint = "@train_{name}/checkpoints/last.pt"
cache = "@prepare_val"
out = "{root}/runs/{name}/eval_{sel}"
nms = "ped,cyc"
{opts}
'''
    text += f'''
[stage.report]
kind = "report"
inputs = [{", ".join(f'"@eval_{n}_{s}"' for n in trains for s in ("top300", "score"))}]
out = "{root}/report"
'''
    return text


def _check_mini_report(tmp_path: Path) -> None:
    """The report's files, titles and every main-table row against its metrics.json."""
    report = tmp_path / "report"
    for name in ("tables.md", "tables.csv", "pr_curves.png", "predictions_per_scene.png", "nms_effects.png",
                 "crowded_frame.png"):
        assert (report / name).stat().st_size > 0, name
    md = (report / "tables.md").read_text()
    for title in ("Main comparison", "NMS effects", "Sparsity", "Ablation: Similarity", "Ablation: Temperature"):
        assert title in md
    assert "paper, WOD val" in md and "70.3/67.7" in md and "68.8/66.1" in md
    # Every main-table row against its metrics.json.
    rows = [r for r in csv.reader(io.StringIO((report / "tables.csv").read_text())) if r and r[0].startswith("Main")]
    assert len(rows) == 4 * 4  # 4 runs x (top-300, score >= 0.1) x (with, without NMS)
    header = next(r for r in csv.reader(io.StringIO((report / "tables.csv").read_text()))
                  if r and r[0] == "table" and "mAP/mAPH L2" in r)  # the main table's header row
    col = header.index("mAP/mAPH L2")
    labels = {r[2] for r in rows}
    assert any("tau=0.2" in label for label in labels) and any("kd_mse" in label for label in labels)
    for run in ("vd", "qc"):
        for variant, selection in (("top300", "top-300"),
                                   ("nms-ped-cyc-score0.1+top300", "top-300 + NMS ped,cyc at score >= 0.1"),
                                   ("score0.1", "score >= 0.1"),
                                   ("score0.1+nms-ped-cyc-score0.1", "score >= 0.1 + NMS ped,cyc at score >= 0.1")):
            sel = "eval_top300" if "top300" in variant else "eval_score"
            m = json.loads((tmp_path / "runs" / run / sel / variant / "metrics.json").read_text())
            want = f"{100 * m['LEVEL_2']['mAP']:.1f}/{100 * m['LEVEL_2']['mAPH']:.1f}"
            name = "voxel_detr_tiny" if run == "vd" else "conquer_tiny"
            row = next(r for r in rows if r[2] == name and r[3] == selection)
            assert row[col] == want, (run, variant)


def test_miniature_pipeline_runs_skips_and_reports(tmp_path):
    path = tmp_path / "mini.toml"
    path.write_text(_mini(tmp_path))
    first = run_pipeline(path, log=lambda m: None)
    assert all(s == "ran" for _, s in first) and len(first) == 17
    again = run_pipeline(path, log=lambda m: None)
    assert all(s == "skipped" for _, s in again)

    _check_mini_report(tmp_path)

    # conquer show: the crowded frame with two prediction files side by side; a bad frame id is one error line.
    from conquer_cli.app import main

    preds = [tmp_path / "runs" / r / "eval_score" / "score0.1" / "predictions.parquet" for r in ("vd", "qc")]
    with pytest.raises(SystemExit) as exit_ok:
        main(["show", "--cache", str(tmp_path / "cache" / "val"), "--frame", "crowded",
              "--out", str(tmp_path / "f.png"), "--predictions", str(preds[0]), "--predictions", str(preds[1])])
    assert exit_ok.value.code == 0 and (tmp_path / "f.png").stat().st_size > 10_000
    with pytest.raises(SystemExit) as exit_bad:
        main(["show", "--cache", str(tmp_path / "cache" / "val"), "--frame", "nope", "--out", str(tmp_path / "g.png")])
    assert exit_bad.value.code == 1 and not (tmp_path / "g.png").exists()

    # A changed option re-runs that stage and what depends on it, nothing else.
    path.write_text(_mini(tmp_path).replace("top_n = 300", "top_n = 200", 1))
    changed = dict(run_pipeline(path, log=lambda m: None))
    assert changed["eval_vd_top300"] == "ran" and changed["report"] == "ran"
    assert changed["train_vd"] == "skipped" and changed["eval_qc_top300"] == "skipped"
    # A deleted run folder is retrained, and everything downstream of it re-runs (same keys, new results).
    import shutil

    shutil.rmtree(tmp_path / "runs" / "vd")
    redone = dict(run_pipeline(path, log=lambda m: None))
    assert redone["train_vd"] == redone["eval_vd_score"] == redone["report"] == "ran"
    assert redone["train_qc"] == redone["eval_qc_score"] == "skipped"
    # --from re-runs that stage and every later one.
    again = dict(run_pipeline(path, from_stage="eval_qc_tau_score", log=lambda m: None))
    assert again["eval_qc_tau_score"] == "ran" and again["report"] == "ran" and again["train_qc_tau"] == "skipped"


def test_interrupted_training_stage_resumes(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(_mini(tmp_path))
    calls = []

    def execute(argv):
        calls.append(argv)
        if argv[0] == "train" and "vd" in argv and "--resume" not in argv:
            EXECUTE(argv)
            raise KeyboardInterrupt  # killed after its checkpoint was written, before the stamp

        EXECUTE(argv)

    with pytest.raises(KeyboardInterrupt):
        run_pipeline(path, execute=execute, log=lambda m: None)
    assert not (tmp_path / "runs" / "vd" / "metrics.jsonl").read_text() == ""
    result = dict(run_pipeline(path, execute=execute, log=lambda m: None))
    assert result["train_vd"] == "ran" and result["synth_train"] == "skipped"
    assert any(a[0] == "train" and "--resume" in a for a in calls)


@pytest.mark.parametrize("text, message", [
    ('[stage.a]\nkind = "train"\nname = "x"\ncache = "@nope"\n', "uses the output of 'nope', which is not a stage"),
    ('[stage.a]\nkind = "eval"\nout = "o"\ncache = "@b"\n[stage.b]\nkind = "eval"\nout = "p"\ncache = "@a"\n',
     "cycle"),
    ('[stage.a]\nkind = "bake"\n', "unknown kind 'bake'"),
    ('[stage.a]\nkind = "synth"\nout_dir = "o"\nsegmentz = 2\n', "has no option 'segmentz'; did you mean segments"),
    ('[pipeline]\nnmae = "x"\n[stage.a]\nkind = "synth"\nout_dir = "o"\n', "has no key 'nmae'; did you mean name"),
    ('[stage.a]\nkind = "prepare"\nsrc = "/no/such/raw"\nout = "o"\nsplit = "train"\n',
     "src /no/such/raw does not exist"),
    ('[stage.a]\nkind = "report"\ninputs = ["x"]\n', "needs 'out'"),
    ('[stages.a]\nkind = "synth"\n', "unknown table 'stages'"),
    ('[stage.a]\nkind = "synth"\nout_dir = "."\n', "the working folder or above it"),
    ('[stage.a]\nkind = "synth"\nout_dir = "o"\n[stage.b]\nkind = "synth"\nout_dir = "o/inner"\n',
     "writes inside the output of 'a'"),
])
def test_bad_pipelines_fail_before_anything_runs(tmp_path, text, message, monkeypatch):
    fails_before_running(tmp_path, text, message, monkeypatch)


def test_a_failing_stage_stops_with_its_message(tmp_path):
    path = tmp_path / "f.toml"
    path.write_text(f'[stage.a]\nkind = "synth"\nout_dir = "{tmp_path}/raw"\nsegments = 1\nframes = 1\n'
                    'preset = "tiny"\n'
                    f'[stage.b]\nkind = "prepare"\nsrc = "@a"\nout = "{tmp_path}/cache"\nsplit = "train"\n'
                    f'config = "{REPO}/configs/voxel_detr_tiny.toml"\nshard = "5/2"\n'
                    f'[stage.c]\nkind = "report"\ninputs = ["@b"]\nout = "{tmp_path}/rep"\n')
    with pytest.raises(PipelineError, match="stage 'b' \\(prepare\\) failed"):
        run_pipeline(path, log=lambda m: None)
    assert not (tmp_path / "rep").exists()


def test_shipped_pipelines_parse(monkeypatch):
    monkeypatch.chdir(REPO)
    loaded = {}
    for name in ("demo", "ablations", "seeds"):
        _, stages = load_pipeline(REPO / "pipelines" / f"{name}.toml")
        assert stages[-1].kind == "report"
        loaded[name] = {s.name: s for s in stages}
    demo, seeds = loaded["demo"], loaded["seeds"]
    # Every eval on the holdout (its own cache folder), the trainers' val on the val split.
    assert demo["prepare_holdout"].output == Path("data/demo/holdout/val")
    for stages in (demo, seeds):
        assert all(s.args["cache"] == "@prepare_holdout" for s in stages.values() if s.kind == "eval")
        assert all(s.args["val"] == "@prepare_val" for s in stages.values() if s.kind == "train")
    # Equal training: both models the same epochs, seed, threads and loader, no time budget;
    # fixed threads for every prediction too.
    vd, cq = demo["train_voxel_detr"], demo["train_conquer"]
    for st in (vd, cq):
        assert "time_budget" not in st.args and "max_steps" not in st.args
        assert st.args["epochs"] == 15 and st.args["seed"] == 0 and st.args["threads"] == 1
        assert st.args["workers"] == 0
    assert {k: v for k, v in vd.args.items() if k not in ("config", "name")} == \
        {k: v for k, v in cq.args.items() if k not in ("config", "name")}
    assert all(s.args["threads"] == 1 for s in demo.values() if s.kind == "eval")
    # seeds reuses the demo's data stages: same commands on the same folders, so the same keys.
    for name, st in demo.items():
        if st.kind in ("synth", "prepare"):
            assert seeds[name].output == st.output and seeds[name].key == st.key, name
    trains = [s for s in seeds.values() if s.kind == "train"]
    assert sorted(s.name for s in trains) == sorted(f"train_{m}[run=s{i}]" for m in ("conquer", "voxel_detr")
                                                    for i in range(3))
    # The seeds train as the demo: the same options but the seed and the run folder; seed 0 is
    # the demo's own stage (the same key: after the demo it is up to date), its evals too.
    for s in trains:
        demo_twin = demo["train_voxel_detr" if "voxel_detr" in s.name else "train_conquer"]
        differ = {k for k in set(s.args) | set(demo_twin.args) if s.args.get(k) != demo_twin.args.get(k)}
        assert differ <= {"name", "runs", "seed"}, (s.name, differ)
        assert s.args["seed"] == {"s0": 0, "s1": 1, "s2": 2}[s.values["run"]]
    for name, st in demo.items():
        if st.kind in ("train", "eval"):
            twin = seeds[f"{name}[run=s0]"]
            assert twin.output == st.output and twin.key == st.key, name
    assert len({s.output for s in trains}) == 6
    assert len(seeds["report"].deps) == 12
    text = (REPO / "pipelines" / "paper.toml").read_text()
    assert "conquer_wod.toml" in text and "voxel_detr_wod.toml" in text


def test_outputs_not_made_by_a_pipeline_are_never_deleted(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "raw").mkdir()
    (tmp_path / "raw" / "mine.txt").write_text("keep me")
    path = tmp_path / "p.toml"
    path.write_text('[stage.a]\nkind = "synth"\nout_dir = "raw"\nsegments = 1\nframes = 1\npreset = "tiny"\n')
    with pytest.raises(PipelineError, match="was not written by a conquer pipeline"):
        run_pipeline(path, execute=lambda argv: None, log=lambda m: None)
    assert (tmp_path / "raw" / "mine.txt").read_text() == "keep me"


def test_references_resolve_in_outputs_too(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "p.toml"
    path.write_text('[stage.t]\nkind = "train"\nname = "x"\nruns = "r"\nconfig = "c.toml"\ncache = "@s"\n'
                    '[stage.s]\nkind = "synth"\nout_dir = "raw"\n'
                    '[stage.e]\nkind = "eval"\nout = "@t/eval_a"\ncheckpoint = "@t/checkpoints/last.pt"\n'
                    'cache = "@s"\n')
    (tmp_path / "c.toml").write_text("")
    _, stages = load_pipeline(path)
    by_name = {s.name: s for s in stages}
    assert [s.name for s in stages] == ["s", "t", "e"]
    assert by_name["e"].output == Path("r/x/eval_a") and "r/x/eval_a" in by_name["e"].argv


def test_conquer_run_hands_the_runner_its_own_commands(tmp_path, capsys):
    """`conquer run` as a user calls it: the CLI builds the command tree from its own app."""
    from conquer_cli.app import main

    path = tmp_path / "p.toml"
    path.write_text(f'[stage.raw]\nkind = "synth"\nout_dir = "{tmp_path}/raw"\nsegments = 1\nframes = 1\n'
                    'preset = "tiny"\nworkers = 1\n')
    for argv, expect in ((["run", str(path), "--dry-run"], "[plan] raw (synth): conquer synth"),
                         (["run", str(path)], "1 stage(s) ran"), (["run", str(path)], "0 stage(s) ran, 1 up to date")):
        with pytest.raises(SystemExit) as done:
            main(argv)
        assert done.value.code == 0 and expect in capsys.readouterr().out
    assert len(list((tmp_path / "raw").glob("*.tfrecord"))) == 1


def test_a_new_cache_schema_reruns_prepare_and_what_follows(tmp_path, monkeypatch):
    """A cache of an older schema is rebuilt by the pipeline, not skipped (its reader would refuse it)."""
    import conquer.pipeline.spec as spec

    monkeypatch.chdir(REPO)
    _, stages = load_pipeline(REPO / "pipelines" / "demo.toml")
    monkeypatch.setattr(spec, "SCHEMA_VERSION", spec.SCHEMA_VERSION + 1)
    _, newer = load_pipeline(REPO / "pipelines" / "demo.toml")
    for old, new in zip(stages, newer):
        changed = old.key != new.key
        assert changed == (old.kind not in ("synth",)), old.name  # prepare, and all that reads a cache


def test_stage_kinds_inputs_and_outputs_come_from_the_commands_help_panels(tmp_path, monkeypatch):
    """A command's "Inputs" / "Output" help panels are what pipelines read: no table of options to keep in step."""
    from conquer.pipeline import stage_kinds
    from tests.support.pipelines import COMMANDS

    assert stage_kinds(COMMANDS) == ["synth", "prepare", "train", "eval", "report"]
    roles = {k: {n for n, p in params.items() if p.role == "input"} for k, params in COMMANDS.items()}
    assert roles["train"] == {"config", "cache", "val", "init"} and roles["prepare"] == {"src", "config"}
    assert roles["eval"] == {"predictions", "checkpoint", "cache", "ground_truth"} and roles["report"] == {"inputs"}
    assert [n for n, p in COMMANDS["train"].items() if p.role == "output"] == ["runs", "name"]
    # An input from outside the pipeline must exist (here --init, marked in its command only).
    monkeypatch.chdir(tmp_path)
    (tmp_path / "c.toml").write_text("")
    path = tmp_path / "p.toml"
    path.write_text('[stage.s]\nkind = "synth"\nout_dir = "raw"\n'
                    '[stage.t]\nkind = "train"\nname = "x"\nconfig = "c.toml"\ncache = "@s"\ninit = "nope.pt"\n')
    with pytest.raises(PipelineError, match="stage 't': init nope.pt does not exist"):
        load_pipeline(path)
    path.write_text('[stage.t]\nkind = "predict"\n')
    with pytest.raises(PipelineError, match="unknown kind 'predict' \\(known: synth, prepare, train, eval, report\\)"):
        load_pipeline(path)
