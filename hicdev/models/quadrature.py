"""An incremental encoder's A/B quadrature signal, sampled, and its x4 decoding.

The shaft angle becomes a count c = floor(angle * counts_per_rev / 2 pi); the
A/B lines are the Gray code of c mod 4, 00-01-11-10 forward (docs/devices.md,
"Wrist rig": Hengstler RI 58-O, 5000 pulses/rev x4 = 20 000 counts/rev). A
counter samples the lines at ``sample_rate``: between two samples one step is
a count (+1 forward, -1 back), no change is none, and a jump of two steps
(00 <-> 11, 01 <-> 10) is an illegal transition, a count the counter missed
(too fast for the sample rate, or a glitch on a line).
"""

from __future__ import annotations

import math

import numpy as np

GRAY = np.array([0b00, 0b01, 0b11, 0b10], dtype=np.uint8)  # A = bit 1, B = bit 0; index = count mod 4
_STEP_OF_STATE = np.array([0, 1, 3, 2], dtype=np.int8)      # state -> its place in the Gray sequence
_GRAY = tuple(int(g) for g in GRAY)  # the same, for scalar lookups on the per-cycle path


class QuadratureEncoder:
    """The sampled A/B states of an encoder with ``counts_per_rev`` x4 counts on a shaft.

    Faults: :meth:`inject_glitch` flips both lines for one sample (an illegal
    transition in, and another out).
    """

    def __init__(self, counts_per_rev: int = 20000, sample_rate: float = 200e3):
        if not counts_per_rev > 0 or counts_per_rev % 4:
            raise ValueError(f"counts per revolution must be a positive multiple of 4 (x4 decoding), "
                             f"got {counts_per_rev!r}")
        if not sample_rate > 0:
            raise ValueError(f"sample rate must be > 0 Hz, got {sample_rate!r}")
        self.counts_per_rev = int(counts_per_rev)
        self.sample_rate = float(sample_rate)
        self._scale = self.counts_per_rev / (2.0 * math.pi)
        self._glitch = False

    def count(self, angle: float) -> int:
        """The true count at shaft angle ``angle`` (rad)."""
        return math.floor(angle * self._scale)

    def state(self, angle: float) -> int:
        return _GRAY[self.count(angle) & 3]

    def inject_glitch(self) -> None:
        """The next sample shows both lines inverted (noise on the cable)."""
        self._glitch = True

    def sample(self, angle0: float, angle1: float, dt: float) -> np.ndarray:
        """States sampled in (t, t + dt] while the shaft goes linearly from ``angle0`` to ``angle1`` (rad)."""
        n = max(1, round(dt * self.sample_rate))
        c0, c1 = self.count(angle0), self.count(angle1)
        if c0 == c1 and not self._glitch:
            return GRAY[np.full(1, c1 & 3)]  # no edge: one sample says as much as n
        a = angle0 + (angle1 - angle0) * (np.arange(1, n + 1) / n)
        counts = np.floor(a * self._scale).astype(np.int64)
        if self._glitch:
            self._glitch = False
            counts[0] += 2
        return GRAY[counts & 3]


    def decode_move(self, previous: int, angle0: float, angle1: float, dt: float) -> tuple[int, int, int]:
        """x4-decode the lines sampled while the shaft went from ``angle0`` to ``angle1`` in ``dt``, after
        the state ``previous``: (counts, illegal transitions, last state), as :func:`decode_x4` of
        :meth:`sample`.

        Without a glitch, from the state of ``angle0``, and at most one count between two samples (a
        linear move of at most as many counts as samples), every sample is a count or none: the count is
        the difference of the end counts, with no sample drawn.
        """
        c0, c1 = self.count(angle0), self.count(angle1)
        if (not self._glitch and previous == _GRAY[c0 & 3]
                and abs(angle1 - angle0) * self._scale <= max(1, round(dt * self.sample_rate))):
            return c1 - c0, 0, _GRAY[c1 & 3]
        return decode_x4(previous, self.sample(angle0, angle1, dt))


def decode_x4(previous: int, states: np.ndarray) -> tuple[int, int, int]:
    """x4 decoding of sampled states after the state ``previous``: (counts, illegal transitions, last state)."""
    steps = _STEP_OF_STATE[np.concatenate(([previous], states))]
    d = np.diff(steps) & 3  # 0 none, 1 forward, 3 back, 2 illegal
    return int(np.count_nonzero(d == 1) - np.count_nonzero(d == 3)), int(np.count_nonzero(d == 2)), int(states[-1])
