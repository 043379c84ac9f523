"""Whether a run learns the fronts: the last decoder layer's direction BCE and accuracy per
class, averaged over a logging window.

The criterion puts per-step sums into its parts (``dirstat/<class>/n``, ``/bce``,
``/correct``: matched queries, their summed BCE, how many it turns right); a few objects of
a class per batch make one step's rate noisy, so :class:`DirectionWindow` adds them up until
the next logged step and turns them into ``direction/<class>/bce`` and ``/acc`` there.
"""

from __future__ import annotations

PREFIX = "dirstat/"


class DirectionWindow:
    """Sums of the ``dirstat/`` parts since the last logged step."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = {}

    def add(self, parts: dict[str, float]) -> dict[str, float]:
        """Add a step's ``dirstat/`` parts; returns the other parts."""
        rest = {}
        for key, value in parts.items():
            if key.startswith(PREFIX):
                self.sums[key] = self.sums.get(key, 0.0) + float(value)
            else:
                rest[key] = value
        return rest

    def take(self) -> dict[str, float]:
        """``direction/<class>/bce`` (mean BCE), ``/acc`` and ``/n`` over the window; starts a new one."""
        out = {}
        for key, n in self.sums.items():
            if key.endswith("/n") and n > 0:
                name = key[len(PREFIX):-len("/n")]
                out[f"direction/{name}/bce"] = self.sums[f"{PREFIX}{name}/bce"] / n
                out[f"direction/{name}/acc"] = self.sums[f"{PREFIX}{name}/correct"] / n
                out[f"direction/{name}/n"] = n
        self.sums = {}
        return out

    @staticmethod
    def describe(values: dict[str, float]) -> str:
        """``"direction acc Vehicle 0.93 Pedestrian 0.71"`` from :meth:`take`'s values ("" without any)."""
        accs = [f"{k.split('/')[1]} {v:.2f}" for k, v in values.items() if k.endswith("/acc")]
        return f"direction acc {' '.join(accs)}" if accs else ""
