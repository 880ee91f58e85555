"""Bus budget: do the frames of one control cycle fit in the period at the bus's bitrate?

A CAN 2.0A data frame with n data bytes is 47 + 8 n bits on the wire before
bit stuffing: SOF 1, identifier 11, RTR, IDE and r0 3, DLC 4, data 8 n, CRC 15,
CRC delimiter 1, ACK slot and delimiter 2, end of frame 7, and the 3 bits of
interframe space before the next frame (Bosch, CAN Specification 2.0, part A,
sections 3.1.1 and 3.1.3). Stuffing inserts a bit after five equal bits, and
only in the 34 + 8 n bits from SOF to the end of the CRC; the worst case adds
floor((34 + 8 n - 1) / 4) of them (Davis, Burns, Bril and Lukkien, "Controller
Area Network (CAN) schedulability analysis: refuted, revisited and revised",
Real-Time Systems 35(3), 2007, eq. 2 with g = 34). Worst case: 55 + 10 n bits.

The check is on the worst case: a cycle's frames must fit in the period
even if every frame is stuffed as much as its bits allow. Heartbeats are not
part of a cycle; they are counted at their average rate. Frames that go out
only on an event (a changed controlword, an SDO, an EMCY) are not counted:
they take the slack a cycle leaves.
"""

from __future__ import annotations

from dataclasses import dataclass, field


def frame_bits(n_bytes: int) -> int:
    """Bits of a standard data frame with ``n_bytes`` of data before stuffing, interframe space included."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"a CAN 2.0A data frame has 0..8 data bytes, not {n_bytes}")
    return 47 + 8 * n_bytes


def stuff_bits_worst(n_bytes: int) -> int:
    """The most stuff bits a standard data frame with ``n_bytes`` of data can carry."""
    return (34 + 8 * n_bytes - 1) // 4


def frame_bits_worst(n_bytes: int) -> int:
    """Bits of a standard data frame with worst-case stuffing (55 + 10 n)."""
    return frame_bits(n_bytes) + stuff_bits_worst(n_bytes)


@dataclass(frozen=True)
class Frames:
    """``count`` frames of ``n_bytes`` each per cycle (a fraction for periodic traffic slower than the cycle)."""

    what: str
    count: float
    n_bytes: int

    @property
    def bits(self) -> float:
        return self.count * frame_bits_worst(self.n_bytes)


@dataclass
class ChannelBudget:
    """The frames one bus carries per control cycle, against what the period holds."""

    bus: str
    bitrate: int
    period_s: float
    frames: list[Frames] = field(default_factory=list)

    @property
    def bits(self) -> float:
        return sum(f.bits for f in self.frames)

    @property
    def capacity(self) -> float:
        """Bits the bus carries in one period."""
        return self.bitrate * self.period_s

    @property
    def load(self) -> float:
        return self.bits / self.capacity

    @property
    def fits(self) -> bool:
        return self.bits <= self.capacity

    def describe(self) -> str:
        parts = ", ".join(f"{_count(f.count)} x {f.what} {f.n_bytes} B = {f.bits:.0f}" for f in self.frames)
        return (f"{self.bus}: {self.bits:.0f} bits per cycle with worst-case stuffing ({parts}) in a "
                f"{self.period_s * 1e6:.0f} us period that carries {self.capacity:.0f} bits at "
                f"{self.bitrate / 1e6:g} Mbit/s: {self.load:.0%}")


def _count(c: float) -> str:
    return f"{c:g}" if c == int(c) else f"{c:.3f}"
