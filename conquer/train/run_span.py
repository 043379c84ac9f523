"""How long a training run is, as a value its readers share: the schedule's step count and
where the GT-Aug step's fade starts (:class:`conquer.data.augmentor.GTAug`'s ``fade_epochs``:
no pasting in the run's last that many epochs, the released code's "fade strategy"; a fraction
starts the fade at that step of an epoch; 0 without a GT-Aug step).

The time budget replaces the value when it plans or re-plans the run; nothing changes one
in place. The batch sampler reads the current one at every batch and marks each key with
whether GT-Aug pastes there, so the dataset never needs to know the run's length.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RunSpan:
    """A run of ``total_steps`` steps, ``steps_per_epoch`` a epoch, GT-Aug fading for its last ``fade_epochs``."""

    total_steps: int
    steps_per_epoch: int
    fade_epochs: float

    @property
    def total_epochs(self) -> float:
        """The run's length in epochs (a fraction when the step count is not a whole number of epochs)."""
        return self.total_steps / self.steps_per_epoch

    def gt_aug(self, epoch: int, step: int) -> bool:
        """Whether GT-Aug pastes at ``step`` of ``epoch``: the fade ends where the run ends, not at
        the end of an epoch it never reaches."""
        return epoch + step / self.steps_per_epoch < self.total_epochs - self.fade_epochs

    def gt_aug_steps(self, epoch: int, start: int) -> list[bool]:
        """:meth:`gt_aug` for steps ``start..`` of ``epoch``."""
        return [self.gt_aug(epoch, s) for s in range(start, self.steps_per_epoch)]
