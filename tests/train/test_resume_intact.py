"""A damaged last.pt does not end a run: --resume continues from the newest intact checkpoint
and says so; a checkpoint that cannot be written is one line, the previous one kept."""

from __future__ import annotations

import pytest

from conquer.checkpoint import CheckpointWriteError, load_checkpoint, save_checkpoint
from conquer.config import replace_train
from conquer.errors import ConquerError
from conquer.train.trainer import Trainer, TrainOptions
from tests.support.train_runs import read_records


def _run(cfg, caches, run_dir, steps, resume=False, events=None):
    trainer = Trainer(cfg, TrainOptions(cache=caches[0], run_dir=run_dir, max_steps=steps, resume=resume),
                      on_event=(events.append if events is not None else None))
    return trainer.run()


def test_resume_passes_over_a_damaged_last_checkpoint(tiny_cfg, caches, tmp_path):
    cfg = replace_train(tiny_cfg, keep_every=2, checkpoint_every=2)
    run = tmp_path / "run"
    _run(cfg, caches, run, 6)
    last = run / "checkpoints" / "last.pt"
    straight = load_checkpoint(last)["model"]
    # An interrupted run (after step 5, whose checkpoint was not written): its last.pt of
    # step 4 damaged, the step_4.pt beside it intact.
    run2 = tmp_path / "run2"

    class Interrupt(Exception):
        pass

    def stop_after_5(info):
        if info.step == 5:
            raise Interrupt

    with pytest.raises(Interrupt):
        Trainer(cfg, TrainOptions(cache=caches[0], run_dir=run2, max_steps=6), on_step=stop_after_5).run()
    damaged = run2 / "checkpoints" / "last.pt"
    damaged.write_bytes(damaged.read_bytes()[:1000])
    events: list[str] = []
    _run(cfg, caches, run2, 6, resume=True, events=events)
    said = [e for e in events if "newest intact" in e]
    assert len(said) == 1 and "step_4.pt (step 4)" in said[0] and "unreadable" in said[0], events
    resumed = load_checkpoint(run2 / "checkpoints" / "last.pt")
    assert resumed["step"] == 6
    # The same weights as the uninterrupted run, and each step logged once.
    assert all((straight[k] == resumed["model"][k]).all() for k in straight)
    steps = [r["step"] for r in read_records(run2) if "loss" in r]
    assert steps == list(range(1, 7))


def test_without_an_intact_checkpoint_resume_names_the_damage(tiny_cfg, caches, tmp_path):
    run = tmp_path / "run"
    _run(tiny_cfg, caches, run, 2)
    for p in (run / "checkpoints").glob("*.pt"):
        p.write_bytes(b"\\0" * 10)
    with pytest.raises(ConquerError, match="last.pt is unreadable"):
        _run(tiny_cfg, caches, run, 2, resume=True)


def test_a_checkpoint_that_cannot_be_written_keeps_the_previous_one(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    save_checkpoint(path, {"step": 1})
    before = path.read_bytes()

    def full_disk(obj, f, *a, **k):
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 5793408 vs 5793296")

    monkeypatch.setattr("conquer.checkpoint.torch.save", full_disk)
    with pytest.raises(CheckpointWriteError, match=r"could not write checkpoint .*last.pt .*is the disk full\?\): "
                                                   "the previous last.pt is intact"):
        save_checkpoint(path, {"step": 2})
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]
