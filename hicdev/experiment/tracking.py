"""Progress of the cart along the reference trajectory of Fig. 3.4: when a repetition is complete.

The path is the one the emulated arm is told to follow (``hicdev.models.tasks.reference_path``,
one definition for both), resampled every ``SPACING`` m of arc length, in rig coordinates. Each
cycle the cart's nearest path point is searched only ahead of the last one, within
``WINDOW`` m of arc length, so the places where the circle and the arcs touch cannot make the
progress jump. A repetition is complete when the progress reaches the path's end (the start
point again), within ``END`` m of arc length.
"""

from __future__ import annotations

import numpy as np

from hicdev.models.tasks import reference_path

SPACING = 0.001  # m of arc length between path points
WINDOW = 0.04    # m of arc length searched ahead of the last progress
END = 0.003      # m of arc length before the end that complete a repetition


class PathProgress:
    """Where along one period of the reference path the cart is (index into ``points``)."""

    def __init__(self, center_rig: tuple[float, float], radius: float):
        raw = reference_path(center_rig, radius)
        step = np.hypot(*np.diff(raw, axis=0).T)
        s = np.concatenate([[0.0], np.cumsum(step)])
        n = int(np.ceil(s[-1] / SPACING)) + 1
        at = np.linspace(0.0, s[-1], n)
        closed = np.vstack([raw, raw[:1]])  # the period ends where it started
        s_closed = np.concatenate([s, [s[-1] + np.hypot(*(raw[0] - raw[-1]))]])
        self.points = np.stack([np.interp(at, s_closed, closed[:, 0]), np.interp(at, s_closed, closed[:, 1])], 1)
        self._x = self.points[:, 0].tolist()
        self._y = self.points[:, 1].tolist()
        self.length = float(s_closed[-1])
        self._window = max(2, int(round(WINDOW / SPACING)))
        self._end = len(self._x) - 1 - int(round(END / SPACING))
        self.index = 0

    def restart(self) -> None:
        self.index = 0

    def update(self, x1: float, x2: float) -> bool:
        """Move the progress to the nearest point ahead; True when the repetition is complete."""
        xs, ys = self._x, self._y
        i0 = self.index
        best, best_d = i0, (xs[i0] - x1) ** 2 + (ys[i0] - x2) ** 2
        for i in range(i0 + 1, min(i0 + self._window, len(xs))):
            d = (xs[i] - x1) ** 2 + (ys[i] - x2) ** 2
            if d < best_d:
                best, best_d = i, d
        self.index = best
        return best >= self._end

    @property
    def fraction(self) -> float:
        return self.index / (len(self._x) - 1)
