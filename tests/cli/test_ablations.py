"""pipelines/ablations.toml: one training and one eval expanded over its ablations, each
resolving to the same config as the pipeline that wrote every stage out (a golden list,
compared key by key)."""

from __future__ import annotations

import json
from pathlib import Path

from conquer.config.changes import flatten
from conquer.config.loading import load_config, parse_override
from tests.support.pipelines import load_pipeline

REPO = Path(__file__).resolve().parents[2]
GOLDEN = json.loads((REPO / "tests" / "golden" / "ablation_configs.json").read_text())


def _resolved(stage) -> dict:
    sets = stage.args.get("set", [])
    sets = sets if isinstance(sets, list) else [sets]
    cfg = load_config(stage.args["config"], dict(parse_override(s) for s in sets))
    flat = flatten(cfg.to_dict())
    flat.pop("name")
    return flat


def test_every_ablation_resolves_to_its_golden_config(monkeypatch):
    monkeypatch.chdir(REPO)
    _, stages = load_pipeline(REPO / "pipelines" / "ablations.toml")
    trains = {s.args["name"]: s for s in stages if s.kind == "train"}
    assert next(iter(trains)) == "default"  # the report's first row
    assert sorted(trains) == sorted(["default", *GOLDEN["ablations"]])
    base = GOLDEN["default"]
    for name, stage in trains.items():
        want = {**base, **GOLDEN["ablations"].get(name, {})}
        got = json.loads(json.dumps(_resolved(stage)))  # tuples as lists, as the golden file holds them
        assert set(got) == set(want), (name, set(got) ^ set(want))
        for key in want:
            assert got[key] == want[key], f"{name}: {key} is {got[key]!r}, golden {want[key]!r}"
    # Each ablation its own run, eval and a report over all of them.
    evals = [s for s in stages if s.kind == "eval"]
    assert [s.deps for s in evals] == [[f"train[ablation={n}]", "prepare_holdout"] for n in trains]
    assert len({s.output for s in evals}) == len(trains)
    report = stages[-1]
    assert report.kind == "report" and report.deps == [s.name for s in evals]
