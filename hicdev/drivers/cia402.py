"""A Copley servo amplifier (ThrustTube linear axis) over CANopen: CiA 402 cyclic synchronous position.

Per cycle the loop sends SYNC; the drive answers TPDO1 (statusword + position
actual); :meth:`CiA402Drive.read` decodes it, the controller stages a target
with :meth:`set_target`, and :meth:`write` sends RPDO1 (controlword + target
position). RPDO1 is asynchronous (type 255), so a controlword (quick stop,
disable) takes effect on receipt; the drive latches the target at the next
SYNC, as cyclic synchronous position mode does.

Everything slow (finding the drive, configuring it, the state transitions) is
confirmed over SDO and raises :class:`DeviceError` naming what failed. The
per-cycle :meth:`read`/:meth:`write` are plain attribute work and one frame.
"""

from __future__ import annotations

import math
import struct
from typing import Callable

from hicdev.devices import DeviceError, DeviceEvent
from hicdev.drivers.canopen import nmt_command
from hicdev.drivers.node import CanopenNode
from hicdev.specs import spec_path
from hicdev.specs.copley_units import to_drive
from hicdev.specs.frame_sets import FRAME_SETS
from hicdev.wire.port import CanPort

EDS_NAME = "copley_thrusttube.eds"


def eds_path() -> str:
    """Path of the Copley drive's EDS (package data of hicdev.specs)."""
    return str(spec_path(EDS_NAME))


# CiA 402 states by statusword (canopen's profiles/p402 table).
_SW_MASKS = (
    ("NOT READY TO SWITCH ON", 0x4F, 0x00), ("SWITCH ON DISABLED", 0x4F, 0x40),
    ("READY TO SWITCH ON", 0x6F, 0x21), ("SWITCHED ON", 0x6F, 0x23), ("OPERATION ENABLED", 0x6F, 0x27),
    ("QUICK STOP ACTIVE", 0x6F, 0x07), ("FAULT REACTION ACTIVE", 0x4F, 0x0F), ("FAULT", 0x4F, 0x08),
)


def state_of(statusword: int) -> str:
    """The CiA 402 state a statusword shows ("UNKNOWN" if none matches)."""
    for name, mask, value in _SW_MASKS:
        if statusword & mask == value:
            return name
    return "UNKNOWN"


_STATE_BY_BITS = tuple(state_of(bits) for bits in range(0x80))  # indexed by statusword & 0x7F

CW_DISABLE_VOLTAGE, CW_QUICK_STOP, CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION, CW_FAULT_RESET = (
    0x0000, 0x0002, 0x0006, 0x0007, 0x000F, 0x0080)
SW_FAULT, SW_REMOTE = 0x0008, 0x0200
DESIRED_STATE_CANOPEN = 30  # Copley 0x2300
MODE_CSP = 8
DEVICE_PROFILE_402 = 402

COPLEY_FAULT_BITS = {
    0x001: "flash corrupt", 0x002: "ADC offset", 0x004: "short circuit", 0x008: "amplifier over-temperature",
    0x010: "motor over-temperature", 0x020: "over-voltage", 0x040: "under-voltage", 0x080: "encoder power",
    0x100: "phasing error", 0x200: "tracking error", 0x400: "I2t limit",
}


def copley_faults(bits: int) -> str:
    """Copley latched fault bits (0x2183) as text."""
    names = [text for bit, text in COPLEY_FAULT_BITS.items() if bits & bit]
    return ", ".join(names) if names else "none"


_RPDO1 = struct.Struct("<Hl")  # controlword, target position
_TARGET = struct.Struct("<l")        # lean RPDO1: target position
_CONTROLWORD = struct.Struct("<H")   # lean RPDO2: controlword
_TPDO1 = struct.Struct("<Hl")  # statusword, position actual
_INT32 = (-(1 << 31), (1 << 31) - 1)


class CiA402Drive(CanopenNode):
    """One CiA 402 axis (a Copley amplifier) on a shared :class:`CanPort`; implements ``devices.Axis``.

    ``counts_per_m`` may be negative to flip the axis. ``following_error_m``
    is written to 0x2120, Copley's tracking-error (fault) window, and half of
    it to 0x6065, its tracking-warning window; ``quick_stop_option`` to 0x605A (2: ramp, then
    switch on disabled); ``quick_stop_decel`` (m/s^2) to the ramp that option
    uses (CiA 402: 0x6085 quick-stop deceleration for 2 and 6, 0x6084 profile
    deceleration for 1 and 5; 0x6085 is always written), in Copley's units
    (:mod:`hicdev.specs.copley_units`), and to 0x2102, the deceleration at which
    the drive's velocity loop stops the motor after a tracking error (0 there
    would mean unlimited: the force limit), whatever ``quick_stop_option`` (a
    tracking error brakes even where a quick stop would coast).
    """

    # Every object this driver touches and how: the EDS test checks these against the EDS,
    # and the SDO helpers refuse an object that is not listed here.
    USES: dict[tuple[int, int], str] = {
        (0x1000, 0): "r", (0x1001, 0): "r", (0x2183, 0): "r", (0x6041, 0): "r", (0x6061, 0): "r",
        (0x6064, 0): "r",
        (0x2300, 0): "w", (0x6060, 0): "w", (0x1006, 0): "w", (0x1017, 0): "w", (0x605A, 0): "w",
        (0x2120, 0): "w", (0x6065, 0): "w", (0x6084, 0): "w", (0x6085, 0): "w", (0x607A, 0): "w",
        (0x2102, 0): "w",
        (0x6040, 0): "w",
        (0x607D, 1): "w", (0x607D, 2): "w",
        (0x1016, 1): "w",
        (0x1400, 1): "w", (0x1400, 2): "w", (0x1800, 1): "w", (0x1800, 2): "w",
        (0x1401, 1): "w", (0x1801, 1): "w", (0x1401, 2): "w", (0x1601, 0): "rw", (0x1601, 1): "rw",
        (0x1600, 0): "rw", (0x1600, 1): "rw", (0x1600, 2): "rw",
        (0x1A00, 0): "rw", (0x1A00, 1): "rw", (0x1A00, 2): "rw",
    }
    # Objects mapped into PDOs: "rpdo" (the driver writes them), "tpdo" (the drive sends them).
    PDO_USES: dict[tuple[int, int], str] = {
        (0x6040, 0): "rpdo", (0x607A, 0): "rpdo", (0x6041, 0): "tpdo", (0x6064, 0): "tpdo",
    }
    DEVICE_PROFILE = DEVICE_PROFILE_402
    DEVICE_KIND = "CiA 402 drive"
    RPDO1_MAP = FRAME_SETS["full"].rpdo1
    TPDO1_MAP = FRAME_SETS["full"].tpdo1

    def __init__(self, port: CanPort, node_id: int, name: str, counts_per_m: float = 1e6,
                 cycle_period_us: int = 1000, heartbeat_ms: int = 100,
                 events: Callable[[DeviceEvent], None] | None = None, sdo_timeout: float = 0.5,
                 following_error_m: float = 0.01, quick_stop_decel: float = 20.0, quick_stop_option: int = 2,
                 state_timeout: float = 1.0, eds: str | None = None,
                 position_limits: tuple[float, float] | None = None,
                 master_node_id: int = 0, master_timeout_ms: int = 0, frame_set: str = "full"):
        if not 1 <= node_id <= 127:
            raise ValueError(f"{name}: CANopen node id {node_id} is not in 1..127")
        if position_limits is not None and not position_limits[0] < position_limits[1]:
            raise ValueError(f"{name}: position limits {position_limits} need low < high (m)")
        self.position_limits = position_limits  # m; written to 0x607D, the drive's own backstop
        if master_node_id and not (1 <= master_node_id <= 127 and 0 < master_timeout_ms <= 0xFFFF):
            raise ValueError(f"{name}: controller heartbeat node {master_node_id} / {master_timeout_ms} ms out of range")
        self.master_node_id = master_node_id      # the controller's heartbeat, consumed by the drive (0x1016)
        self.master_timeout_ms = master_timeout_ms
        if not counts_per_m or not math.isfinite(counts_per_m):
            raise ValueError(f"{name}: counts_per_m must be finite and nonzero, got {counts_per_m!r}")
        if not 100 <= cycle_period_us <= 1_000_000:
            raise ValueError(f"{name}: cycle period {cycle_period_us} us is outside 100..1e6 us")
        if not 0 <= heartbeat_ms <= 0xFFFF:
            raise ValueError(f"{name}: heartbeat {heartbeat_ms} ms is outside 0..65535 ms")
        if not following_error_m > 0 or not quick_stop_decel > 0:
            raise ValueError(f"{name}: following_error_m and quick_stop_decel must be > 0")
        if frame_set not in FRAME_SETS:
            raise ValueError(f"{name}: frame set {frame_set!r} is not one of {', '.join(FRAME_SETS)}")
        if not 0 <= quick_stop_option <= 8:
            raise ValueError(f"{name}: quick stop option {quick_stop_option} is not a CiA 402 option (0..8)")
        super().__init__(port, node_id, name, eds or eds_path(), heartbeat_ms, events, sdo_timeout, state_timeout)
        self.counts_per_m = float(counts_per_m)
        self._inv_cpm = 1.0 / self.counts_per_m
        self.cycle_period_us = int(cycle_period_us)
        self._period = self.cycle_period_us * 1e-6
        self.following_error_m = float(following_error_m)
        self.quick_stop_decel = float(quick_stop_decel)
        self.quick_stop_option = int(quick_stop_option)
        self.frame_set = FRAME_SETS[frame_set]
        self._rpdo_cob = 0x200 + node_id
        # The lean frame set sends the controlword in RPDO2, only when it changes (specs/frame_sets.py).
        self._cw_cob = 0x300 + node_id if self.frame_set.rpdo2 else None
        self._tpdo_cob = 0x180 + node_id
        port.subscribe(self._tpdo_cob, self._on_tpdo)
        self._send = port.send
        self._pack = _RPDO1.pack
        self._unpack = _TPDO1.unpack_from

        self._controlword = CW_DISABLE_VOLTAGE
        self._cw_on_drive = None   # the controlword last sent to the drive (None: not known)
        self._target_counts = 0
        self._statusword = 0
        self._state = _STATE_BY_BITS[0]
        self._position = 0.0
        self._velocity = 0.0
        self._have_sample = False
        self._t_sample = 0.0
        self._rx_sw = 0
        self._rx_pos = 0
        self._rx_time = 0.0
        self._rx_count = 0

    def _on_tpdo(self, msg) -> None:
        data = msg.data
        if len(data) < 6:
            self._emit("frame_gap", f"TPDO1 of node {self.node_id} has {len(data)} bytes, expected 6",
                       critical=False)
            return
        self._rx_sw, self._rx_pos = self._unpack(data)
        self._rx_time = self.port.now()
        self._rx_count += 1
        self._pending = True

    def configure(self) -> None:
        """Copley desired state 30, CSP mode, cycle, heartbeat, limits, PDO maps; then NMT start."""
        self.pre_operational()
        self._write(0x2300, 0, DESIRED_STATE_CANOPEN)
        self._write(0x6060, 0, MODE_CSP)
        self._wait_for(lambda: self._read(0x6061) == MODE_CSP, "0x6061 mode display to show CSP (8)")
        self._write(0x1006, 0, self.cycle_period_us)
        self._write(0x1017, 0, self.heartbeat_ms)
        # The drive watches the controller's heartbeat: if this process dies or
        # hangs, the drive brakes and leaves operational by itself.
        if self.master_node_id and self.master_timeout_ms:
            self._write(0x1016, 1, (self.master_node_id << 16) | self.master_timeout_ms)
        self._write(0x605A, 0, self.quick_stop_option)
        # Copley (CML Amp.cpp): a position error beyond 0x2120 is a tracking error, a fault; beyond 0x6065 only
        # a warning bit. The warning at half the fault window is a project choice.
        window = min(0xFFFFFFFE, round(abs(self.following_error_m * self.counts_per_m)))
        self._write(0x2120, 0, window)
        self._write(0x6065, 0, window // 2)
        cpm = abs(self.counts_per_m)
        decel = min(0xFFFFFFFF, to_drive("acceleration", self.quick_stop_decel, cpm))
        self._write(0x6085, 0, decel)
        if self.quick_stop_option in (1, 5):  # these ramp on the profile deceleration (CiA 402)
            self._write(0x6084, 0, decel)
        # CML (Amp.cpp, SetPositionErrorWindow; CML_AmpStruct.h, VelLoopConfig::estopDec): after a tracking
        # error the velocity loop stops the motor at 0x2102, where 0 is unlimited: the same ramp as a quick stop.
        self._write(0x2102, 0, max(1, min(0x7FFFFFFF, to_drive("vloop_acceleration", self.quick_stop_decel, cpm))))
        if self.position_limits is not None:
            lo, hi = sorted(round(x * self.counts_per_m) for x in self.position_limits)
            self._write(0x607D, 1, lo)
            self._write(0x607D, 2, hi)
        fs = self.frame_set
        self._map_pdo(0x1400, 0x1600, self._rpdo_cob, 255, fs.rpdo1)
        self._map_pdo(0x1800, 0x1A00, self._tpdo_cob, 1, fs.tpdo1)
        if fs.rpdo2:
            self._map_pdo(0x1401, 0x1601, self._cw_cob, 255, fs.rpdo2)
        unused = ((0x1801, 0x280),) if fs.rpdo2 else ((0x1401, 0x300), (0x1801, 0x280))
        for comm, cob in unused:
            if comm in self.od:
                self._write(comm, 1, 0x80000000 | (cob + self.node_id))
        self.start()

    def read_statusword(self) -> int:
        """Statusword by SDO upload (works without SYNC); updates :attr:`state`."""
        sw = self._read(0x6041)
        self._set_status(sw)
        return sw

    def latched_faults(self) -> int:
        """Copley latched fault bits (0x2183) by SDO."""
        return self._read(0x2183)

    # ------------------------------------------------------------------ state transitions
    def _command(self, cw: int) -> None:
        """A controlword now: by RPDO when the drive is operational (applied on receipt), else by SDO."""
        self._controlword = cw
        if self._started:
            self._pdo_controlword(cw)
        else:
            self._sdo_controlword(cw)

    def _pdo_controlword(self, cw: int) -> None:
        """The controlword by RPDO (applied on receipt): RPDO2 alone (lean), or RPDO1 with the target."""
        if self._cw_cob is None:
            self._send(self._rpdo_cob, self._pack(cw, self._target_counts))
        else:
            self._send(self._cw_cob, _CONTROLWORD.pack(cw))
        self._cw_on_drive = cw

    def _sdo_controlword(self, cw: int) -> None:
        self._write(0x6040, 0, cw)
        self._cw_on_drive = cw

    def _transition(self, cw: int, expected: tuple[str, ...], action: str) -> str:
        """Send ``cw`` by SDO (confirmed) and verify the state from the statusword (SDO or TPDO)."""
        self._controlword = cw
        self._sdo_controlword(cw)
        rx0 = self._rx_count
        deadline = self.port.wall() + self.state_timeout
        while True:
            self.port.poll(0.0)
            if self._rx_count != rx0 and _STATE_BY_BITS[self._rx_sw & 0x7F] in expected:
                self._set_status(self._rx_sw)
                return self._state
            sw = self.read_statusword()
            if self._state in expected:
                return self._state
            if self.port.wall() > deadline:
                hint = ""
                if not sw & SW_REMOTE:
                    hint = "; remote bit 9 is clear: the drive ignores the controlword (0x2300 is not 30: configure())"
                raise DeviceError(f"{self.name}: {action}: sent controlword 0x{cw:04X} and expected "
                                  f"{' or '.join(expected)}, the drive is in {self._state} "
                                  f"(statusword 0x{sw:04X}){hint}")
            self.port.poll(0.002)

    def enable(self) -> None:
        """Shutdown, switch on, enable operation, each verified; from FAULT call :meth:`fault_reset` first."""
        sw = self.read_statusword()
        state = self._state
        if state in ("FAULT", "FAULT REACTION ACTIVE"):
            try:
                bits = self.latched_faults()
                faults = f"latched faults 0x{bits:04X}: {copley_faults(bits)}"
            except DeviceError as exc:
                faults = f"latched faults unknown ({exc})"
            raise DeviceError(f"{self.name}: cannot enable: the drive is in {state} ({faults}); "
                              "call fault_reset() first")
        if state == "OPERATION ENABLED":
            return
        if not sw & SW_REMOTE:
            raise DeviceError(f"{self.name}: cannot enable: remote bit 9 of statusword 0x{sw:04X} is clear, the "
                              "drive ignores the controlword (Copley desired state 0x2300 is not 30: call configure())")
        if state == "QUICK STOP ACTIVE":
            state = self._transition(CW_DISABLE_VOLTAGE, ("SWITCH ON DISABLED",), "enable (leave quick stop)")
        if state == "NOT READY TO SWITCH ON":
            self._wait_for(self._left_not_ready, "the drive to leave NOT READY TO SWITCH ON")
            state = self._state
        if state == "SWITCH ON DISABLED":
            state = self._transition(CW_SHUTDOWN, ("READY TO SWITCH ON",), "enable: shutdown")
        if state == "READY TO SWITCH ON":
            state = self._transition(CW_SWITCH_ON, ("SWITCHED ON",), "enable: switch on")
        self._hold_here()
        self._transition(CW_ENABLE_OPERATION, ("OPERATION ENABLED",), "enable: enable operation")

    def _hold_here(self) -> None:
        """Target := actual position, in the drive (0x607A) and here, before the motor is enabled.

        In cyclic synchronous position the drive follows 0x607A from the first
        SYNC after enable operation; whatever an earlier session left there
        would otherwise be a step.
        """
        self._target_counts = self._read(0x6064)
        self._write(0x607A, 0, self._target_counts)
        self._position = self._target_counts * self._inv_cpm  # so a controller starts from here, not 0

    def _left_not_ready(self) -> bool:
        self.read_statusword()
        return self._state != "NOT READY TO SWITCH ON"

    def disable(self) -> None:
        """Disable voltage, verified: the motor is off (switch on disabled, or fault)."""
        self._transition(CW_DISABLE_VOLTAGE, ("SWITCH ON DISABLED", "FAULT", "NOT READY TO SWITCH ON"), "disable")

    def quick_stop(self) -> None:
        """Quick stop now (the drive ramps per 0x605A); does not wait."""
        self._command(CW_QUICK_STOP)

    def emergency_stop(self, disable_now: bool = False) -> None:
        """Stop now; never blocks on an answer.

        Quick stop: the drive ramps the cart to standstill at 0x6085 and then
        disables itself (0x605A = 2), so a moving cart is braked, not let
        coast. With ``disable_now`` disable voltage follows at once (motor
        unpowered), for when the drive cannot be trusted to brake. The
        controlword applies on receipt (RPDO1 is event-driven). A drive that
        is not NMT operational gets NMT pre-operational first (a STOPPED
        node serves no PDO and no SDO) and the controlword by SDO.
        """
        words = (CW_QUICK_STOP, CW_DISABLE_VOLTAGE) if disable_now else (CW_QUICK_STOP,)
        self._controlword = words[-1]
        if self._started:
            for cw in words:
                self._pdo_controlword(cw)
        else:  # not operational (NMT STOPPED behind our back, say): no PDO reaches it, SDO will
            nmt_command(self.port, "pre-operational", self.node_id)
            for cw in words:  # unconfirmed expedited SDO downloads of 0x6040
                self._send(0x600 + self.node_id, bytes((0x2B, 0x40, 0x60, 0x00, cw & 0xFF, cw >> 8, 0, 0)))
            self._cw_on_drive = None  # unconfirmed: the next write() sends it again (lean)

    def fault_reset(self) -> None:
        """Rising edge of controlword bit 7; verified: the drive leaves FAULT for switch on disabled.

        A drive still in FAULT REACTION ACTIVE (a Copley braking on its velocity loop after a tracking
        error) ignores the controlword, the edge included (CiA 402): wait up to ``state_timeout`` for
        FAULT first, and say so if it does not come."""
        deadline = self.port.wall() + self.state_timeout
        self.read_statusword()
        while self._state == "FAULT REACTION ACTIVE":
            if self.port.wall() > deadline:
                raise DeviceError(f"{self.name}: fault reset: the drive is still in FAULT REACTION ACTIVE after "
                                  f"{self.state_timeout:g} s (braking after a fault); reset it once it shows FAULT")
            self.port.poll(0.002)
            self.read_statusword()
        self._sdo_controlword(CW_DISABLE_VOLTAGE)  # bit 7 low first: the reset is its rising edge
        self._transition(CW_FAULT_RESET, ("SWITCH ON DISABLED",), "fault reset")
        self._controlword = CW_DISABLE_VOLTAGE
        self._sdo_controlword(CW_DISABLE_VOLTAGE)

    # ------------------------------------------------------------------ cycle
    def set_target(self, position: float) -> None:
        """Stage a position set-point (m); :meth:`write` sends it."""
        counts = round(position * self.counts_per_m)
        if not _INT32[0] <= counts <= _INT32[1]:
            raise ValueError(f"{self.name}: target {position!r} m is {counts} counts, outside INT32")
        self._target_counts = counts

    def write(self) -> None:
        """Send RPDO1: controlword + target position (full), or the target and a changed controlword (lean)."""
        if not self._started:
            raise DeviceError(f"{self.name}: write() before configure(): RPDO1 is not mapped and the drive "
                              "is not NMT operational")
        if self._cw_cob is None:
            self._send(self._rpdo_cob, self._pack(self._controlword, self._target_counts))
            return
        if self._controlword != self._cw_on_drive:
            self._pdo_controlword(self._controlword)
        self._send(self._rpdo_cob, _TARGET.pack(self._target_counts))

    def read(self) -> None:
        """Take the latest TPDO1 (position, velocity estimate, statusword); check the heartbeat."""
        self._fresh = self._pending
        if self._pending:
            self._pending = False
            pos = self._rx_pos * self._inv_cpm
            t = self._rx_time
            if self._have_sample:
                n = round((t - self._t_sample) / self._period)
                self._velocity = (pos - self._position) / ((n if n > 1 else 1) * self._period)
            self._have_sample = True
            self._position, self._t_sample = pos, t
            if self._rx_sw != self._statusword:
                self._set_status(self._rx_sw)
        if self._hb_timeout and not self._hb_lost:
            silent = self.port.now() - self._hb.last_time  # _check_silence()'s test, inlined: every cycle
            if silent > self._hb_timeout or silent < 0.0:
                self._check_silence()

    def _set_status(self, sw: int) -> None:
        old = self._statusword
        self._statusword = sw
        self._state = _STATE_BY_BITS[sw & 0x7F]
        if sw & SW_FAULT and not old & SW_FAULT:
            self._emit("fault", f"drive entered {self._state} (statusword 0x{sw:04X})", disable_now=True,
                       statusword=sw)

    # ------------------------------------------------------------------ properties
    @property
    def position(self) -> float:
        return self._position

    @property
    def velocity(self) -> float:
        return self._velocity

    @property
    def target(self) -> float:
        return self._target_counts * self._inv_cpm

    @property
    def statusword(self) -> int:
        return self._statusword

    @property
    def state(self) -> str:
        return self._state

    @property
    def enabled(self) -> bool:
        return self._state == "OPERATION ENABLED"

    def close(self) -> None:
        """Disable (best effort: never raises, also on a dead bus) and let go of the port."""
        try:
            self.emergency_stop(disable_now=True)
            old = self.sdo.timeout
            self.sdo.timeout = min(old, 0.1)
            try:
                self.disable()
                if self.master_node_id and self._configured:
                    self._write(0x1016, 0 + 1, 0)  # a clean exit: stop watching the controller
            finally:
                self.sdo.timeout = old
        except Exception:
            pass
        for arb, fn in ((self._tpdo_cob, self._on_tpdo),):
            self.port.unsubscribe(arb, fn)
        self._release()
