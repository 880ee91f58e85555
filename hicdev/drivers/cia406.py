"""A CiA 406 encoder (counter module of an incremental encoder) over CANopen; implements ``devices.WristEncoder``.

Bring-up (:meth:`configure`): heartbeat, operating parameters 0x6000 (scaling
on, code sequence per ``direction``), measuring units per revolution 0x6001
and range 0x6002 (one revolution), TPDO1 = position value 0x6004 + alarms
0x6503 on every SYNC, then the zero by preset (0x6003 = 0, which also clears a
position error alarm), NMT start. Per cycle :meth:`read` takes TPDO1: the
position in counts becomes an angle in rad in [-pi, pi) (a single-turn
range wraps); a new alarm or an EMCY is reported as a critical event, as is
a lost heartbeat.
"""

from __future__ import annotations

import math
import struct
from typing import Callable

from hicdev.devices import DeviceError, DeviceEvent
from hicdev.drivers.node import CanopenNode
from hicdev.specs import spec_path
from hicdev.wire.port import CanPort

EDS_NAME = "cia406_encoder.eds"
DEVICE_PROFILE_406 = 406
OP_CODE_SEQUENCE, OP_SCALING = 0x0001, 0x0004
ALARM_BITS = {0x0001: "position error", 0x1000: "EEPROM error"}  # 0x6503 (CiA 406; TR-Electronic CEH-110 10.12.4)
_TPDO1 = struct.Struct("<LH")  # position value, alarms


def eds_path() -> str:
    return str(spec_path(EDS_NAME))


def alarm_text(bits: int) -> str:
    names = [text for bit, text in ALARM_BITS.items() if bits & bit]
    names += [f"bit {k}" for k in range(16) if bits & (1 << k) and (1 << k) not in ALARM_BITS]
    return ", ".join(names) if names else "none"


class Cia406Encoder(CanopenNode):
    """Encoder node ``node_id`` with ``counts_per_rev`` counts per revolution (x4 of the line count)."""

    USES = {
        (0x1000, 0): "r", (0x1017, 0): "w", (0x6000, 0): "w", (0x6001, 0): "rw", (0x6002, 0): "rw",
        (0x6003, 0): "w", (0x6004, 0): "r", (0x6500, 0): "r", (0x6501, 0): "r", (0x6503, 0): "r",
        (0x1800, 1): "w", (0x1800, 2): "w", (0x1A00, 0): "rw", (0x1A00, 1): "rw", (0x1A00, 2): "rw",
    }
    PDO_USES = {(0x6004, 0): "tpdo", (0x6503, 0): "tpdo"}
    TPDO1_MAP = (0x60040020, 0x65030010)
    DEVICE_PROFILE = DEVICE_PROFILE_406
    DEVICE_KIND = "CiA 406 encoder"

    def __init__(self, port: CanPort, node_id: int, name: str, counts_per_rev: int = 20000, direction: int = 1,
                 cycle_period_us: int = 1000, heartbeat_ms: int = 100,
                 events: Callable[[DeviceEvent], None] | None = None, sdo_timeout: float = 0.5,
                 eds: str | None = None):
        if not counts_per_rev > 0:
            raise ValueError(f"{name}: counts per revolution must be > 0, got {counts_per_rev!r}")
        if direction not in (1, -1):
            raise ValueError(f"{name}: direction must be 1 or -1, got {direction!r}")
        super().__init__(port, node_id, name, eds or eds_path(), heartbeat_ms, events, sdo_timeout)
        self.counts_per_rev = int(counts_per_rev)
        self.direction = direction
        self._period = cycle_period_us * 1e-6
        self._rad_per_count = 2.0 * math.pi / self.counts_per_rev
        self._tpdo_cob = 0x180 + node_id
        port.subscribe(self._tpdo_cob, self._on_tpdo)
        self._rx_pos = self._rx_alarms = 0
        self._rx_time = 0.0
        self._have_sample = False
        self._angle = self._velocity = 0.0
        self._t_sample = 0.0
        self._alarms = 0

    def _on_tpdo(self, msg) -> None:
        data = msg.data
        if len(data) < _TPDO1.size:
            self._emit("frame_gap", f"TPDO1 of node {self.node_id} has {len(data)} bytes, expected {_TPDO1.size}",
                       critical=False)
            return
        self._rx_pos, self._rx_alarms = _TPDO1.unpack_from(data)
        self._rx_time = self.port.now()
        self._pending = True

    # ------------------------------------------------------------------ bring-up
    def configure(self) -> None:
        """Scaling, range, TPDO1 on SYNC, zero by preset, NMT start; each write confirmed by SDO."""
        self.pre_operational()
        self._write(0x1017, 0, self.heartbeat_ms)
        self._write(0x6000, 0, OP_SCALING | (OP_CODE_SEQUENCE if self.direction < 0 else 0))
        self._write(0x6001, 0, self.counts_per_rev)
        self._write(0x6002, 0, self.counts_per_rev)
        status = self._read(0x6500)
        if not status & OP_SCALING:
            raise DeviceError(f"{self.name}: operating status 0x{status:04X} shows scaling off after 0x6000 "
                              "enabled it")
        self._map_pdo(0x1800, 0x1A00, self._tpdo_cob, 1, self.TPDO1_MAP)
        self.zero()
        self.start()

    def zero(self) -> None:
        """Preset 0x6003 = 0: the angle is 0 here (CiA 406 preset; clears a position error alarm)."""
        self._write(0x6003, 0, 0)
        position = self._read(0x6004)
        if position != 0:
            raise DeviceError(f"{self.name}: position value reads {position} after preset 0")
        self._alarms = self._read(0x6503)
        self._have_sample = False
        self._angle = self._velocity = 0.0

    # ------------------------------------------------------------------ cycle
    def read(self) -> None:
        """Take the latest TPDO1 (angle, alarms); check the heartbeat."""
        self._fresh = self._pending
        if self._pending:
            self._pending = False
            counts = self._rx_pos
            if counts >= self.counts_per_rev // 2:
                counts -= self.counts_per_rev  # single-turn: the upper half is negative
            angle = counts * self._rad_per_count
            t = self._rx_time
            if self._have_sample:
                n = round((t - self._t_sample) / self._period)
                step = (angle - self._angle + math.pi) % (2.0 * math.pi) - math.pi
                self._velocity = step / ((n if n > 1 else 1) * self._period)
            self._have_sample = True
            self._angle, self._t_sample = angle, t
            if self._rx_alarms != self._alarms:
                new = self._rx_alarms & ~self._alarms
                self._alarms = self._rx_alarms
                if new:
                    self._emit("alarm", f"encoder alarm 0x{new:04X} ({alarm_text(new)}): the angle is not "
                                        "trustworthy", disable_now=True, alarms=self._alarms)
        if self._hb_timeout and not self._hb_lost:
            silent = self.port.now() - self._hb.last_time  # _check_silence()'s test, inlined: every cycle
            if silent > self._hb_timeout or silent < 0.0:
                self._check_silence()

    @property
    def angle(self) -> float:
        return self._angle

    @property
    def velocity(self) -> float:
        return self._velocity

    @property
    def alarms(self) -> int:
        return self._alarms

    @property
    def position_counts(self) -> int:
        """The last position value 0x6004 as received."""
        return self._rx_pos

    @property
    def healthy(self) -> bool:
        return not self._alarms and not self._hb_lost

    def close(self) -> None:
        self.port.unsubscribe(self._tpdo_cob, self._on_tpdo)
        self._release()
