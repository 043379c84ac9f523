"""Whether a run learns the fronts: the last decoder layer's direction per class, averaged
over a logging window.

The criterion returns per-step sums beside its terms (``dirstat/<class>/n``, ``/correct``,
``/aph`` and, for turn logits, ``/bce``: matched queries, how many face within 90 degrees
of their GT, their APH weights, their BCE; :func:`conquer.losses.direction.direction_stats`);
a few objects of a class per batch make one step's rate noisy, so :class:`DirectionWindow`
adds them up until the next logged step and turns them into ``direction/<class>/acc``,
``/aph`` (the mean APH weight: what the heading costs that class's APH) and ``/bce`` there.
"""

from __future__ import annotations

PREFIX = "dirstat/"


class DirectionWindow:
    """Sums of the ``dirstat/`` parts since the last logged step."""

    def __init__(self) -> None:
        self.sums: dict = {}

    def add(self, stats: dict) -> None:
        """Add a step's ``dirstat/`` sums (tensors or floats: summed as they are, so a step
        costs no device sync)."""
        for key, value in stats.items():
            value = value.double() if hasattr(value, "double") else float(value)  # float64, on its device
            self.sums[key] = self.sums.get(key, 0.0) + value

    def take(self) -> dict[str, float]:
        """``direction/<class>/acc``, ``/aph``, ``/bce`` (means; the last for turn logits only) and
        ``/n`` over the window; starts a new one."""
        out = {}
        sums = {k: float(v) for k, v in self.sums.items()}
        for key, n in sums.items():
            if key.endswith("/n") and n > 0:
                name = key[len(PREFIX):-len("/n")]
                for stat, label in (("correct", "acc"), ("aph", "aph"), ("bce", "bce")):
                    if f"{PREFIX}{name}/{stat}" in sums:
                        out[f"direction/{name}/{label}"] = sums[f"{PREFIX}{name}/{stat}"] / n
                out[f"direction/{name}/n"] = n
        self.sums = {}
        return out

    @staticmethod
    def describe(values: dict[str, float]) -> str:
        """``"heading APH/AP Vehicle 0.93 Pedestrian 0.71"`` (the mean APH weight per class) from
        :meth:`take`'s values ("" without any)."""
        aphs = [f"{k.split('/')[1]} {v:.2f}" for k, v in values.items() if k.endswith("/aph")]
        return f"heading APH/AP {' '.join(aphs)}" if aphs else ""
