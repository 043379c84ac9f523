"""conquer train --time-budget: the plan, its re-checks, resume, time limit, the fade's reach."""

from __future__ import annotations

import pytest
import torch

from conquer.checkpoint import load_checkpoint
from conquer.config import replace_train
from conquer.models.detector import ConQueR
from conquer.train.optim import build_optimizer, build_scheduler, rebuild_scheduler, stretch_scheduler
from conquer.train.resume import ResumeRefused
from conquer.train.run_span import RunSpan
from conquer.train.sampler import EpochBatchSampler
from conquer.train.trainer import Trainer, TrainingError, TrainOptions
from tests.support.train_runs import read_records

# A fake clock that advances STEP_S seconds per optimiser step (it reads the step counter),
# one warm-up and two timed steps: the plan is fixed after step 3 at 1 s/step, with 3 s of
# the budget spent, and the cap is 8 steps (two epochs of 4).
STEP_S = 1.0
CAP = 8


def _budget_opts(caches, run_dir, budget_s, **kw) -> TrainOptions:
    return TrainOptions(cache=caches[0], run_dir=run_dir, **{"max_steps": CAP, "time_budget_s": budget_s,
                                                            "plan_warmup_steps": 1, "plan_timed_steps": 2, **kw})


def _fake_clock(trainer: Trainer) -> Trainer:
    trainer.clock.now = lambda: trainer.step * STEP_S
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
    opt = build_optimizer(ConQueR(tiny_cfg), o)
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
    lrs = {r["step"]: r["lr"] for r in read_records(trainer.run_dir) if "loss" in r}
    assert sorted(lrs) == [1, 2, 3, 4, 5, 6]
    assert lrs[6] == pytest.approx(o.lr / (o.div_factor * o.final_div_factor), rel=1e-9)
    # Steps 1-3 on the cap's schedule, 4-6 on the planned one, which peaks at the config's lr.
    assert [lrs[s] for s in (1, 2, 3)] == pytest.approx(_one_cycle_lrs(o, CAP)[:3], rel=1e-12)
    assert [lrs[s] for s in (4, 5, 6)] == pytest.approx(_one_cycle_lrs(o, 6)[3:], rel=1e-12)
    # GT-Aug fades over the last epoch of the 6 steps, not of the cap's 8.
    assert trainer.span.total_epochs == 6 / trainer.spe and trainer.span.fade_epochs == 1.0


def test_budget_plan_is_recorded(budget_run):
    trainer, result, _ = budget_run
    state = load_checkpoint(result.last_checkpoint)
    assert state["step"] == 6 and state["total_steps"] == 6 and state["plan"] == result.plan
    assert state["train_time_s"] == 6.0 and state["time_budget_s"] == 6.0
    records = read_records(trainer.run_dir)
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
    trainer.clock.now = lambda: clock(trainer)
    result = trainer.run()
    assert result.plan["checks"] == [6, 8, 10]
    assert result.plan["replans"] == [{"step": 6, "step_time_s": pytest.approx(5 / 3), "elapsed_s": 8.0,
                                       "total_steps": 8}]
    assert result.steps == 8 and result.train_time_s == 12.0 and result.plan_met
    assert "plan checked at step 6: 1.67 s/step, 8 steps fit the budget" in events
    o = tiny_cfg.train.optim
    lrs = {r["step"]: r["lr"] for r in read_records(tmp_path / "slow") if "loss" in r}
    planned = _one_cycle_lrs(o, 12)
    assert [lrs[s] for s in range(4, 7)] == pytest.approx(planned[3:6], rel=1e-12)  # the first plan up to the check
    assert lrs[8] == pytest.approx(o.lr / (o.div_factor * o.final_div_factor), rel=1e-6)  # the cycle's end
    assert [r["replan"]["total_steps"] for r in read_records(tmp_path / "slow") if "replan" in r] == [8]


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
    lrs = [r["lr"] for r in read_records(tmp_path / "big") if "loss" in r]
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
    # Another budget is refused (as conquer train --resume refuses it); the run's own keeps its plan (no re-timing).
    with pytest.raises(ResumeRefused, match="was started with --time-budget 0.1"):
        Trainer(tiny_cfg, _budget_opts(caches, run_dir, 60.0, resume=True))
    events: list[str] = []
    resumed = _fake_clock(Trainer(tiny_cfg, _budget_opts(caches, run_dir, 6.0, resume=True), on_event=events.append))
    result = resumed.run()
    assert "resumed at step 4 of 6" in events and not any(e.startswith("planned") for e in events)
    assert result.steps == resumed.total_steps == 6 and result.plan == budget_run[1].plan and result.plan_met
    assert _weights_diff(straight, resumed) == 0.0
    records = read_records(run_dir)
    assert [r["step"] for r in records if "loss" in r] == [1, 2, 3, 4, 5, 6]
    assert len([r for r in records if "plan" in r]) == 1
    with pytest.raises(ResumeRefused, match="was started with --max-steps 8"):
        Trainer(tiny_cfg, TrainOptions(cache=caches[0], run_dir=run_dir, max_steps=7, resume=True))
    (run_dir / "run.json").unlink()  # a run of an older version: the checkpoint's plan still refuses it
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
    assert [r["plan"] for r in read_records(run_dir) if "plan" in r] == [result.plan]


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
    assert result.plan["total_steps"] == 5 and trainer.span.total_epochs == 5 / 4

    def expected(step: int, total_steps: int) -> tuple:
        epoch, index = divmod(step - 1, trainer.spe)
        span = RunSpan(total_steps, trainer.spe, cfg.train.augment.gt_aug_fade_epochs)
        keys = list(EpochBatchSampler(len(trainer.dataset), cfg.train.batch_size, cfg.train.seed, epoch,
                                      span=lambda: span))[index]
        samples = [trainer.dataset[k] for k in keys]
        return sum(len(s.voxel_coords) for s in samples), [len(s.labels) for s in samples]

    assert expected(4, CAP) != expected(4, 5)  # GT-Aug changes this batch
    assert trainer.span.gt_aug(0, 2) is False and seen[4] == expected(4, 5)
    assert seen[5] == expected(5, 5)


def test_budget_does_not_count_validation(tiny_cfg, caches, tmp_path):
    # Validation at the end of epoch 0 (step 4) falls inside the timed steps 2-5 and takes
    # 100 fake seconds: neither the step time nor the spent budget may include them.
    trainer = Trainer(replace_train(tiny_cfg, eval_every_epochs=1),
                      _budget_opts(caches, tmp_path / "v", 7.0, plan_timed_steps=4))
    offset = [0.0]
    trainer.clock.now = lambda: trainer.step * STEP_S + offset[0]
    trainer._validate_and_keep_best = lambda metrics_file: offset.__setitem__(0, offset[0] + 100.0)
    result = trainer.run()
    assert result.plan["step_time_s"] == 1.0 and result.plan["elapsed_s"] == 5.0
    assert result.steps == result.plan["total_steps"] == 7
