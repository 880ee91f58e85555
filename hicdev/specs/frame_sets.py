"""The frame sets of the linear-axes rig: which PDOs carry what, chosen in the rig file.

One record per frame set, used by the CiA 402 driver (the PDO maps it writes)
and by the rig-file bus budget (hicdev/wire/budget.py), so the two cannot
disagree. Mapping entries are CiA 301 (index << 16 | sub << 8 | bits).

- ``full`` (today's): RPDO1 = controlword + target position (6 bytes) every
  cycle; TPDO1 = statusword + position actual (6 bytes) on every SYNC.
- ``lean``: RPDO1 = target position only (4 bytes) every cycle; RPDO2 =
  controlword (2 bytes), sent only when the controlword changes. A CiA 402
  drive keeps its state and its controlword until a new one arrives: the state
  machine moves on controlword commands and internal events only (CiA 402 /
  IEC 61800-7-201, drive state machine), and a received RPDO writes only the
  objects it maps (CiA 301, PDO mapping), so a cycle without a controlword
  changes nothing. Both RPDOs are event-driven (type 255, applied on receipt);
  in cyclic synchronous position the drive takes 0x607A at the next SYNC.

The JR3's frames (forces and moments, 8 bytes each, on every SYNC) do not
depend on the frame set; a second CAN channel for the JR3 (``jr3.bus``) takes
them and a SYNC of their own off the drives' bus.
"""

from __future__ import annotations

from dataclasses import dataclass

CONTROLWORD = 0x60400010
TARGET_POSITION = 0x607A0020
STATUSWORD = 0x60410010
POSITION_ACTUAL = 0x60640020


@dataclass(frozen=True)
class DriveFrameSet:
    name: str
    rpdo1: tuple[int, ...]            # sent every cycle
    rpdo2: tuple[int, ...] | None     # the controlword, sent only when it changes (None: not used)
    tpdo1: tuple[int, ...]            # the drive's answer to every SYNC

    @staticmethod
    def size(entries: tuple[int, ...] | None) -> int:
        """Bytes of a PDO with these mapping entries."""
        return sum(e & 0xFF for e in entries or ()) // 8


FRAME_SETS: dict[str, DriveFrameSet] = {
    "full": DriveFrameSet("full", (CONTROLWORD, TARGET_POSITION), None, (STATUSWORD, POSITION_ACTUAL)),
    "lean": DriveFrameSet("lean", (TARGET_POSITION,), (CONTROLWORD,), (STATUSWORD, POSITION_ACTUAL)),
}

JR3_FRAME_BYTES = 8   # forces, moments: 3 x int16 + uint16 counter (hicdev/specs/jr3.py SAMPLE)
JR3_FRAMES_PER_SYNC = 2
HEARTBEAT_BYTES = 1   # CiA 301 heartbeat: the NMT state
