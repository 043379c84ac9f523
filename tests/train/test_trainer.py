"""conquer train: run folder, exact resume, time budget, non-finite losses, bad inputs, predict / eval --checkpoint."""

from __future__ import annotations

import dataclasses
import json
import sys

if sys.version_info >= (3, 11):  # tomli is the same parser for Python 3.10
    import tomllib
else:
    import tomli as tomllib
from pathlib import Path

import pytest
import torch

from conquer.config import config_from_dict, load_config
from conquer.data.prepare import prepare
from conquer.errors import ConquerError
from conquer.models.voxel_detr import VoxelDETR
from conquer.train.checkpoint import load_checkpoint
from conquer.train.optim import build_optimizer, build_scheduler, rebuild_scheduler, stretch_scheduler
from conquer.train.sampler import EpochBatchSampler
from conquer.train.trainer import Trainer, TrainingError, TrainOptions, replace_train
from conquer_cli.app import main

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def tiny_cfg():
    cfg = load_config(REPO / "configs" / "voxel_detr_tiny.toml")
    return replace_train(cfg, batch_size=2, workers=0, log_every=1, checkpoint_every=2, eval_every_epochs=0)


@pytest.fixture(scope="module")
def caches(tiny_segments, tiny_cfg, tmp_path_factory):
    root = tmp_path_factory.mktemp("train_cache")
    prepare(tiny_segments[0].parent, root, split="train", cfg=tiny_cfg)
    prepare(tiny_segments[0].parent, root, split="val", cfg=tiny_cfg)
    return root / "train", root / "val"


def _records(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def _run(cfg, caches, run_dir, **kw):
    opts = TrainOptions(cache=caches[0], run_dir=run_dir, **kw)
    return Trainer(cfg, opts).run()


def test_run_folder_contents(tiny_cfg, caches, tmp_path):
    result = _run(tiny_cfg, caches, tmp_path / "r", max_steps=3, val=caches[1])
    run = tmp_path / "r"
    cfg_back = config_from_dict(tomllib.loads((run / "config.toml").read_text()))
    assert cfg_back == tiny_cfg
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in records if "loss" in r]
    assert [r["step"] for r in steps] == [1, 2, 3]
    assert all(r["frames_per_s"] > 0 and r["lr"] > 0 and "dec2/giou" in r for r in steps)
    assert any("val" in r for r in records)
    # Validation writes val/ (eval --checkpoint writes eval/, so neither overwrites the other).
    assert (run / "val" / "score0.1" / "metrics.json").exists() and (run / "val" / "predictions.parquet").exists()
    assert not (run / "eval").exists() and not (run / "val" / "parts").exists()
    state = load_checkpoint(result.last_checkpoint)
    assert state["step"] == 3 and result.best_checkpoint is not None
    assert not list(run.rglob(".*.tmp"))
    with pytest.raises(ConquerError, match="already holds a run"):
        _run(tiny_cfg, caches, run, max_steps=3)


@pytest.mark.parametrize("config", ["voxel_detr_tiny", "conquer_tiny"])
def test_resume_reaches_the_same_weights(config, tiny_cfg, caches, tmp_path):
    # ConQueR adds the EMA decoder (in the model's state) and the noise of its GT groups
    # (torch's RNG, in the checkpoint) to what a resume must restore.
    tiny_cfg = replace_train(load_config(REPO / "configs" / f"{config}.toml"), **{
        f.name: getattr(tiny_cfg.train, f.name) for f in dataclasses.fields(tiny_cfg.train)})
    k = 4  # checkpoint_every = 2 and 9 frames / batch 2 = 4 steps per epoch: crosses an epoch
    straight = Trainer(tiny_cfg, TrainOptions(cache=caches[0], run_dir=tmp_path / "a", max_steps=2 * k))
    straight.run()

    class Interrupt(Exception):
        pass

    def stop_after_k(info):
        if info.step == k + 1:  # after step k+1 was logged, but its checkpoint was not written
            raise Interrupt

    first = Trainer(tiny_cfg, TrainOptions(cache=caches[0], run_dir=tmp_path / "b", max_steps=2 * k),
                    on_step=stop_after_k)
    with pytest.raises(Interrupt):
        first.run()
    assert load_checkpoint(tmp_path / "b" / "checkpoints" / "last.pt")["step"] == k
    resumed = Trainer(tiny_cfg, TrainOptions(cache=caches[0], run_dir=tmp_path / "b", max_steps=2 * k, resume=True))
    resumed.run()
    logged = [r["step"] for r in _records(tmp_path / "b") if "loss" in r]
    assert logged == list(range(1, 2 * k + 1))  # no step logged twice across the interruption
    a, b = straight.model.state_dict(), resumed.model.state_dict()
    diff = max((a[n].double() - b[n].double()).abs().max().item() for n in a)
    assert diff == 0.0
    if config == "conquer_tiny":  # the EMA decoder is in the compared state, and it moved
        ema = [n for n in a if n.startswith("contrast.ema.")]
        assert ema and any((a[n] != a[n.replace("contrast.ema.", "")]).any() for n in ema)
    # ... and the optimiser state and schedule too.
    assert straight.scheduler.state_dict()["last_epoch"] == resumed.scheduler.state_dict()["last_epoch"] == 2 * k
    with pytest.raises(TrainingError, match="planned 8 steps"):
        Trainer(tiny_cfg, TrainOptions(cache=caches[0], run_dir=tmp_path / "b", max_steps=5, resume=True)).run()


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tiny_cfg, caches, tmp_path, monkeypatch):
    trainer = Trainer(replace_train(tiny_cfg, checkpoint_every=1),
                      TrainOptions(cache=caches[0], run_dir=tmp_path / "n", max_steps=6))
    real = trainer.criterion.__call__
    calls = {"n": 0}

    def poisoned(outputs, targets, num_boxes):
        calls["n"] += 1
        loss, parts, idx = real(outputs, targets, num_boxes)
        if calls["n"] == 3:
            parts = {**parts, "dec1/giou": torch.tensor(float("nan"))}
            loss = loss + parts["dec1/giou"]
        return loss, parts, idx

    monkeypatch.setattr(trainer, "criterion", poisoned)
    with pytest.raises(TrainingError, match=r"at step 3 in dec1/giou.*last good checkpoint"):
        trainer.run()
    assert load_checkpoint(tmp_path / "n" / "checkpoints" / "last.pt")["step"] == 2


def test_bad_inputs_fail_before_any_work(tiny_cfg, caches, tmp_path, capsys):
    # A valid voxel config (the range a whole number of voxels), but not the cache's.
    other = dataclasses.replace(tiny_cfg, voxel=dataclasses.replace(tiny_cfg.voxel, voxel_size=(0.32, 0.32, 0.2)))
    with pytest.raises(ConquerError, match="voxel config"):
        Trainer(other, TrainOptions(cache=caches[0], run_dir=tmp_path / "x", max_steps=1))
    assert not (tmp_path / "x").exists()
    bad = tmp_path / "bad.toml"
    bad.write_text((REPO / "configs" / "voxel_detr_tiny.toml").read_text()
                   .replace("[train.optim]\n", "[train.optim]\nlearning_rate = 1\n"))
    for argv, message in [
        (["train", "--config", str(bad), "--cache", str(caches[0]), "--name", "x", "--runs", str(tmp_path)],
         "unknown config key"),
        (["train", "--name", "nope", "--runs", str(tmp_path), "--resume", "--cache", str(caches[0])],
         "not a run folder"),
        (["predict", "--checkpoint", str(tmp_path / "missing.pt"), "--cache", str(caches[1]),
          "--out", str(tmp_path / "p.parquet")],
         "checkpoint not found"),
    ]:
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 1
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    wrong_type = tmp_path / "wrong.toml"
    wrong_type.write_text((REPO / "configs" / "voxel_detr_tiny.toml").read_text()
                          .replace("batch_size = 2", 'batch_size = "two"'))
    with pytest.raises(SystemExit):
        main(["train", "--config", str(wrong_type), "--cache", str(caches[0]), "--name", "y", "--runs", str(tmp_path)])
    assert "train.batch_size" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()


def _cli(argv: list[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0


def test_cli_train_predict_and_eval_checkpoint(caches, tmp_path, capsys):
    runs = tmp_path / "runs"
    _cli(["--quiet", "train", "--config", str(REPO / "configs" / "voxel_detr_tiny.toml"), "--cache", str(caches[0]),
          "--name", "smoke", "--runs", str(runs), "--max-steps", "2", "--workers", "0", "--time-budget", "5",
          "--threads", "2"])
    ckpt = runs / "smoke" / "checkpoints" / "last.pt"
    assert ckpt.exists()
    # Two steps are too few to time: the plan keeps them (and says so).
    records = _records(runs / "smoke")
    assert [r["plan"]["total_steps"] for r in records if "plan" in r] == [2]
    assert [(r["threads"]["intra_op"], r["threads"]["source"]) for r in records if "threads" in r] == [(2, "--threads")]
    assert load_checkpoint(ckpt)["plan"]["budget_s"] == 300.0
    _cli(["--quiet", "predict", "--checkpoint", str(ckpt), "--cache", str(caches[1]),
          "--out", str(tmp_path / "p.parquet")])
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "p.parquet")
    assert table.column_names == ["frame_id", "x", "y", "z", "length", "width", "height", "heading", "score", "label"]
    assert table.num_rows == 9 * 300
    _cli(["--quiet", "eval", "--checkpoint", str(ckpt), "--cache", str(caches[1]), "--nms", "ped,cyc"])
    out = runs / "smoke" / "eval" / "last"  # eval --checkpoint X.pt writes runs/NAME/eval/X/
    meta = json.loads((out / "score0.1+nms-ped-cyc-score0.1" / "metrics.json").read_text())["meta"]
    assert meta["checkpoint"] == str(ckpt) and meta["checkpoint_step"] == 2 and meta["config_sha256"]
    assert (out / "score0.1" / "metrics.json").exists()


def test_tensorboard_option(tiny_cfg, caches, tmp_path):
    try:
        import torch.utils.tensorboard  # noqa: F401
    except ImportError:
        with pytest.raises(ConquerError, match="pip install tensorboard"):
            Trainer(tiny_cfg, TrainOptions(cache=caches[0], run_dir=tmp_path / "tb", max_steps=1, tensorboard=True))
        assert not (tmp_path / "tb").exists()
        return
    _run(tiny_cfg, caches, tmp_path / "tb", max_steps=2, tensorboard=True)
    assert list((tmp_path / "tb" / "tensorboard").glob("events.out.tfevents.*"))


# -- time budget ----------------------------------------------------------------------------
# A fake clock that advances STEP_S seconds per optimiser step (it reads the step counter),
# one warm-up and two timed steps: the plan is fixed after step 3 at 1 s/step, with 3 s of
# the budget spent, and the cap is 8 steps (two epochs of 4).
STEP_S = 1.0
CAP = 8


def _budget_opts(caches, run_dir, budget_s, **kw) -> TrainOptions:
    return TrainOptions(cache=caches[0], run_dir=run_dir, **{"max_steps": CAP, "time_budget_s": budget_s,
                                                            "plan_warmup_steps": 1, "plan_timed_steps": 2, **kw})


def _fake_clock(trainer: Trainer) -> Trainer:
    trainer.clock = lambda: trainer.step * STEP_S
    return trainer


def _one_cycle_lrs(optim_cfg, total: int) -> list[float]:
    """The lr of each of ``total`` steps of a fresh OneCycle peaking at the config's lr."""
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=optim_cfg.lr)
    sched = build_scheduler(opt, optim_cfg, total)
    out = []
    for _ in range(total):
        out.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return out


def _weights_diff(a: Trainer, b: Trainer) -> float:
    sa, sb = a.model.state_dict(), b.model.state_dict()
    return max((sa[n].double() - sb[n].double()).abs().max().item() for n in sa)


@pytest.fixture(scope="module")
def budget_run(tiny_cfg, caches, tmp_path_factory):
    """An uninterrupted run whose 6 s budget fits 6 of the cap's 8 steps."""
    events: list[str] = []
    run_dir = tmp_path_factory.mktemp("budget") / "r"
    trainer = _fake_clock(Trainer(tiny_cfg, _budget_opts(caches, run_dir, 6.0), on_event=events.append))
    return trainer, trainer.run(), events


def test_rebuilt_schedule_peaks_at_the_configs_lr(tiny_cfg):
    o = tiny_cfg.train.optim
    assert o.offset_lr_mult != 1.0  # the groups' peaks differ, so each must keep its own
    opt = build_optimizer(VoxelDETR(tiny_cfg), o)
    sched = build_scheduler(opt, o, 100)
    for _ in range(5):
        opt.step()
        sched.step()
    assert opt.param_groups[0]["lr"] < 0.5 * o.lr  # OneCycle has overwritten "lr" with a warm-up value
    sched = rebuild_scheduler(opt, o, 20, done_steps=5)
    assert sched.last_epoch == 5
    for _ in range(2):  # the warm-up of 20 steps ends at step 0.4 * 20 - 1 = 7
        opt.step()
        sched.step()
    peaks = {g["name"]: g["lr"] for g in opt.param_groups}
    assert peaks["default"] == pytest.approx(o.lr, rel=1e-12)
    assert peaks["box_attention_offsets"] == pytest.approx(o.lr * o.offset_lr_mult, rel=1e-12)


def test_budget_plans_fewer_steps_and_ends_the_cycle(budget_run, tiny_cfg):
    trainer, result, events = budget_run
    o = tiny_cfg.train.optim
    # Checked at a quarter and half of the planned steps: the pace held, the plan too.
    checks = [{"step": s, "step_time_s": 1.0, "elapsed_s": float(s), "total_steps": 6} for s in (4, 5)]
    assert result.plan == {"budget_s": 6.0, "step_time_s": 1.0, "timed_steps": 2, "total_steps": 6,
                           "planned_at_step": 3, "step_cap": CAP, "elapsed_s": 3.0, "checks": [4, 5],
                           "replans": checks}
    assert result.steps == trainer.total_steps == 6 and trainer.scheduler.last_epoch == 6
    assert result.plan_met is True and result.stopped_early is None and result.train_time_s == 6.0
    assert "planned 6 of 8 steps: 1.00 s/step fits a 0.1-minute budget" in events
    lrs = {r["step"]: r["lr"] for r in _records(trainer.run_dir) if "loss" in r}
    assert sorted(lrs) == [1, 2, 3, 4, 5, 6]
    assert lrs[6] == pytest.approx(o.lr / (o.div_factor * o.final_div_factor), rel=1e-9)
    # Steps 1-3 on the cap's schedule, 4-6 on the planned one, which peaks at the config's lr.
    assert [lrs[s] for s in (1, 2, 3)] == pytest.approx(_one_cycle_lrs(o, CAP)[:3], rel=1e-12)
    assert [lrs[s] for s in (4, 5, 6)] == pytest.approx(_one_cycle_lrs(o, 6)[3:], rel=1e-12)
    # GT-Aug fades over the last epoch of the 6 steps, not of the cap's 8.
    assert trainer.dataset.total_epochs == 6 / trainer.spe


def test_budget_plan_is_recorded(budget_run):
    trainer, result, _ = budget_run
    state = load_checkpoint(result.last_checkpoint)
    assert state["step"] == 6 and state["total_steps"] == 6 and state["plan"] == result.plan
    assert state["train_time_s"] == 6.0 and state["time_budget_s"] == 6.0
    records = _records(trainer.run_dir)
    # The plan as fixed at step 3, then each check as it was made.
    assert [r for r in records if "plan" in r] == [{"step": 3, "plan": {**result.plan, "replans": []}}]
    assert [r["replan"] for r in records if "replan" in r] == result.plan["replans"]
    threads = [r["threads"] for r in records if "threads" in r]
    assert threads == [result.threads] and threads[0]["intra_op"] == torch.get_num_threads()


def test_a_slower_pace_is_replanned_to_land_within_the_budget(tiny_cfg, caches, tmp_path):
    """The machine slows to 2 s/step after step 4 (another process, say): the plan made at
    1 s/step (12 steps of a 12 s budget) would take 20 s; the check at a quarter of it sees
    the new pace and re-plans to 8 steps, which end on the budget. The learning rate goes on
    from where it was, over the fewer steps, down to the cycle's end."""
    def clock(trainer: Trainer) -> float:
        return min(trainer.step, 4) * 1.0 + max(trainer.step - 4, 0) * 2.0

    events: list[str] = []
    trainer = Trainer(tiny_cfg, _budget_opts(caches, tmp_path / "slow", 12.0, max_steps=20), on_event=events.append)
    trainer.clock = lambda: clock(trainer)
    result = trainer.run()
    assert result.plan["checks"] == [6, 8, 10]
    assert result.plan["replans"] == [{"step": 6, "step_time_s": pytest.approx(5 / 3), "elapsed_s": 8.0,
                                       "total_steps": 8}]
    assert result.steps == 8 and result.train_time_s == 12.0 and result.plan_met
    assert "plan checked at step 6: 1.67 s/step, 8 steps fit the budget" in events
    o = tiny_cfg.train.optim
    lrs = {r["step"]: r["lr"] for r in _records(tmp_path / "slow") if "loss" in r}
    planned = _one_cycle_lrs(o, 12)
    assert [lrs[s] for s in range(4, 7)] == pytest.approx(planned[3:6], rel=1e-12)  # the first plan up to the check
    assert lrs[8] == pytest.approx(o.lr / (o.div_factor * o.final_div_factor), rel=1e-6)  # the cycle's end
    assert [r["replan"]["total_steps"] for r in _records(tmp_path / "slow") if "replan" in r] == [8]


def test_a_stretched_schedule_goes_on_from_where_it_was(tiny_cfg):
    """Re-planning 600 steps to 450 at step 150 (or to 800 at 400): the next learning rate and
    beta1 are the old cycle's at the same step, within a percent, and the cycle ends on the
    new last step."""
    o = tiny_cfg.train.optim
    for old, new, at in ((600, 450, 150), (600, 800, 400)):
        opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=o.lr)
        sched = build_scheduler(opt, o, old)
        for _ in range(at):
            opt.step()
            sched.step()
        before = opt.param_groups[0]["lr"], opt.param_groups[0]["betas"][0]
        sched = stretch_scheduler(opt, o, sched, at, old, new)
        after = opt.param_groups[0]["lr"], opt.param_groups[0]["betas"][0]
        assert after[0] == pytest.approx(before[0], rel=0.01) and after[1] == pytest.approx(before[1], rel=0.01)
        lrs = []
        for _ in range(new - at):
            lrs.append(opt.param_groups[0]["lr"])
            opt.step()
            sched.step()
        assert lrs[-1] == pytest.approx(o.lr / (o.div_factor * o.final_div_factor), rel=1e-3)
        assert max(lrs) <= o.lr * (1 + 1e-9)


def test_budget_larger_than_needed_keeps_the_cap(tiny_cfg, caches, tmp_path):
    events: list[str] = []
    trainer = _fake_clock(Trainer(tiny_cfg, _budget_opts(caches, tmp_path / "big", 100.0), on_event=events.append))
    result = trainer.run()
    assert result.plan["total_steps"] == result.steps == CAP and result.plan_met
    assert "planned 8 of 8 steps: 1.00 s/step, the step cap needs ~0.1 minutes of the 1.7-minute budget" in events
    lrs = [r["lr"] for r in _records(tmp_path / "big") if "loss" in r]
    assert lrs == pytest.approx(_one_cycle_lrs(tiny_cfg.train.optim, CAP), rel=1e-12)


class Interrupt(Exception):
    pass


def _stop_at(step: int):
    def on_step(info):
        if info.step == step:  # after the step was logged, before its checkpoint (every 2) could be written
            raise Interrupt
    return on_step


def test_resume_after_planning_follows_the_recorded_plan(budget_run, tiny_cfg, caches, tmp_path):
    straight = budget_run[0]
    run_dir = tmp_path / "b"
    first = _fake_clock(Trainer(tiny_cfg, _budget_opts(caches, run_dir, 6.0), on_step=_stop_at(5)))
    with pytest.raises(Interrupt):
        first.run()
    assert load_checkpoint(run_dir / "checkpoints" / "last.pt")["plan"]["total_steps"] == 6
    # Another budget on the command line: the run keeps its own plan (no re-timing).
    events: list[str] = []
    resumed = _fake_clock(Trainer(tiny_cfg, _budget_opts(caches, run_dir, 60.0, resume=True), on_event=events.append))
    result = resumed.run()
    assert "resumed at step 4 of 6" in events and not any(e.startswith("planned") for e in events)
    assert result.steps == resumed.total_steps == 6 and result.plan == budget_run[1].plan and result.plan_met
    assert _weights_diff(straight, resumed) == 0.0
    records = _records(run_dir)
    assert [r["step"] for r in records if "loss" in r] == [1, 2, 3, 4, 5, 6]
    assert len([r for r in records if "plan" in r]) == 1
    with pytest.raises(TrainingError, match="of a 8-step cap"):
        Trainer(tiny_cfg, TrainOptions(cache=caches[0], run_dir=run_dir, max_steps=7, resume=True)).run()


def test_resume_before_planning_times_again(tiny_cfg, caches, tmp_path):
    run_dir = tmp_path / "early"
    first = _fake_clock(Trainer(tiny_cfg, _budget_opts(caches, run_dir, 6.0), on_step=_stop_at(3)))
    with pytest.raises(Interrupt):
        first.run()
    assert first.plan is not None and load_checkpoint(run_dir / "checkpoints" / "last.pt")["plan"] is None
    resumed = _fake_clock(Trainer(tiny_cfg, _budget_opts(caches, run_dir, 6.0, resume=True)))
    result = resumed.run()
    # Timed again from step 2 (warm-up step 3, timed 4-5); the 2 s trained before count.
    assert result.plan["planned_at_step"] == 5 and result.plan["elapsed_s"] == 5.0
    assert result.steps == result.plan["total_steps"] == 6
    assert [r["plan"] for r in _records(run_dir) if "plan" in r] == [result.plan]


def test_time_limit_stops_before_the_plan_is_met(tiny_cfg, caches, tmp_path):
    events: list[str] = []
    trainer = _fake_clock(Trainer(tiny_cfg, _budget_opts(caches, tmp_path / "lim", 6.0, time_limit_s=4.0),
                                  on_event=events.append))
    result = trainer.run()
    assert result.steps == 4 and result.plan["total_steps"] == 6 and result.plan_met is False
    assert result.stopped_early == "time limit reached at step 4 of 6: the budget's plan was not met"
    assert load_checkpoint(result.last_checkpoint)["step"] == 4


def test_planned_fade_reaches_the_loader_workers(tiny_cfg, caches, tmp_path):
    # A 5 s budget plans 5 steps: GT-Aug fades after 1.25 - 1 = 0.25 epochs, so the last
    # batch of epoch 0 (step 4), which the worker may have prefetched with GT-Aug on, must
    # come without it.
    cfg = replace_train(tiny_cfg, workers=1)
    trainer = _fake_clock(Trainer(cfg, _budget_opts(caches, tmp_path / "fade", 5.0)))
    seen: dict[int, tuple] = {}
    real = trainer.train_step

    def recording(batch):
        seen[trainer.step + 1] = (len(batch["voxel_coords"]), [len(t["labels"]) for t in batch["targets"]])
        return real(batch)

    trainer.train_step = recording
    result = trainer.run()
    assert result.plan["total_steps"] == 5 and trainer.dataset.total_epochs == 5 / 4

    def expected(step: int, total_epochs: float) -> tuple:
        epoch, index = divmod(step - 1, trainer.spe)
        keys = list(EpochBatchSampler(len(trainer.dataset), cfg.train.batch_size, cfg.train.seed, epoch))[index]
        saved, trainer.dataset.total_epochs = trainer.dataset.total_epochs, total_epochs
        try:
            samples = [trainer.dataset[k] for k in keys]
        finally:
            trainer.dataset.total_epochs = saved
        return sum(len(s.voxel_coords) for s in samples), [len(s.labels) for s in samples]

    assert expected(4, CAP / 4) != expected(4, 5 / 4)  # GT-Aug changes this batch
    assert trainer.dataset.gt_aug_active(0, 2) is False and seen[4] == expected(4, 5 / 4)
    assert seen[5] == expected(5, 5 / 4)


def test_budget_does_not_count_validation(tiny_cfg, caches, tmp_path):
    # Validation at the end of epoch 0 (step 4) falls inside the timed steps 2-5 and takes
    # 100 fake seconds: neither the step time nor the spent budget may include them.
    trainer = Trainer(replace_train(tiny_cfg, eval_every_epochs=1),
                      _budget_opts(caches, tmp_path / "v", 7.0, plan_timed_steps=4))
    offset = [0.0]
    trainer.clock = lambda: trainer.step * STEP_S + offset[0]
    trainer._validate_and_keep_best = lambda metrics_file: offset.__setitem__(0, offset[0] + 100.0)
    result = trainer.run()
    assert result.plan["step_time_s"] == 1.0 and result.plan["elapsed_s"] == 5.0
    assert result.steps == result.plan["total_steps"] == 7
