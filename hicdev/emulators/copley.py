"""An emulated Copley servo amplifier with a ThrustTube cart: CANopen (CiA 301) + CiA 402 on the wire.

The object store is built from ``hicdev/specs/copley_thrusttube.eds`` (types,
access, limits, defaults), so the EDS and the emulator cannot disagree. What
the node does, as a real Copley drive does it:

- NMT slave with boot-up and heartbeat (0x1017); SDO server, expedited and
  segmented, with CiA 301 abort codes; PDOs per 0x14xx/0x16xx/0x18xx/0x1Axx,
  re-mappable by the CiA 301 procedure (disable via COB-ID bit 31, sub0 = 0,
  entries, sub0 = n, enable);
- CiA 402 state machine behind Copley's gate: while 0x2300 (desired state) is
  not 30 the controlword is ignored;
- cyclic synchronous position (mode 8): the target latched at SYNC, linearly
  interpolated by a 4 kHz PD loop with the set-point difference as velocity
  feed-forward; quick stop per 0x605A; following-error and I2t faults with
  EMCY and Copley's latched fault bits (0x2183).

Units on the wire are the drive's (:mod:`hicdev.specs.copley_units`, from
Copley's CML): positions in encoder counts, velocity in 0.1 counts/s,
decelerations in 10 counts/s^2, current in 0.01 A.

Hot path (``sync_latch``/``advance``/``sync_publish``): the values a PDO maps
live in attributes; the SDO server reads them lazily through getters, so
nothing keeps a dictionary in step every cycle.
"""

from __future__ import annotations

import math
import struct
from operator import attrgetter
from typing import Callable

import canopen
from canopen.objectdictionary import ODArray, ODRecord, ODVariable, datatypes

from hicdev.emulators.node import SyncedNode
from hicdev.models.cart import CartAxis
from hicdev.specs import spec_path
from hicdev.specs.copley_units import COUNTS_PER_UNIT, from_drive

EDS_NAME = "copley_thrusttube.eds"


def eds_path() -> str:
    """Path of the drive's EDS (package data of hicdev.specs)."""
    return str(spec_path(EDS_NAME))


# NMT states as the heartbeat reports them.
NMT_BOOT, NMT_STOPPED, NMT_OPERATIONAL, NMT_PREOP = 0x00, 0x04, 0x05, 0x7F

# CiA 402 states.
NOT_READY, SWITCH_ON_DISABLED, READY, SWITCHED_ON, OP_ENABLED, QUICK_STOP, FAULT_REACTION, FAULT = range(8)
STATE_NAMES = ("NOT READY TO SWITCH ON", "SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON",
               "OPERATION ENABLED", "QUICK STOP ACTIVE", "FAULT REACTION ACTIVE", "FAULT")
# Statusword bits 0-6 per state: bit 4 voltage enabled, bit 5 = 1 unless quick stop is active.
_STATUS_BASE = (0x20, 0x60, 0x31, 0x33, 0x37, 0x17, 0x3F, 0x28)
SW_WARNING, SW_REMOTE, SW_TARGET_REACHED, SW_LIMIT, SW_CSP_FOLLOWING, SW_FOLLOWING_ERROR = (
    0x80, 0x200, 0x400, 0x800, 0x1000, 0x2000)

DESIRED_STATE_CANOPEN = 30  # Copley 0x2300: servo controlled over CANopen
MODE_CSP = 8
_MODE_BITS = {1: 0x001, 3: 0x004, 4: 0x008, 6: 0x020, 7: 0x040, 8: 0x080, 9: 0x100, 10: 0x200}

# Faults: EMCY code -> (Copley 0x2183 latched bit, CiA 301 error register bits besides generic).
FAULTS: dict[int, tuple[int, int, str]] = {
    0x8611: (0x200, 0x20, "following error (tracking)"),
    0x2310: (0x400, 0x02, "continuous over-current (I2t)"),
    0x2320: (0x004, 0x02, "short circuit"),
    0x3210: (0x020, 0x04, "DC-link over-voltage"),
    0x3220: (0x040, 0x04, "DC-link under-voltage"),
    0x4210: (0x008, 0x08, "amplifier over-temperature"),
    0x4310: (0x010, 0x08, "motor over-temperature"),
    0x7305: (0x080, 0x80, "encoder"),
}
OVERCURRENT_TIME = 0.050  # s at the force limit before the I2t fault
STANDSTILL = 0.002  # m/s: a quick-stop ramp ends when the cart is this slow

# Errors that are no faults: they last while their cause does. EMCY code -> error register (0x1001)
# bits, CiA 301: bit 0 generic (set with any other), bit 4 communication (0x81xx, 0x82xx);
# 0x6320 (device software class) has no bit of its own. One EMCY when the error starts, EMCY 0x0000
# with the remaining register when it ends (CiA 301 emergency object: error free / error occurred).
ERR_GENERIC, ERR_COMMUNICATION = 0x01, 0x10
LASTING_ERRORS = {0x8130: ERR_GENERIC | ERR_COMMUNICATION, 0x8210: ERR_GENERIC | ERR_COMMUNICATION,
                  0x6320: ERR_GENERIC}
SDO_SERVER_TIMEOUT = 1.0  # s with no request before a segmented transfer is aborted (assumed)

# SDO abort codes (CiA 301).
ABORT_TOGGLE = 0x05030000
ABORT_TIMEOUT = 0x05040000
ABORT_COMMAND = 0x05040001
ABORT_UNSUPPORTED = 0x06010000
ABORT_WRITE_ONLY = 0x06010001
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_INCOMPATIBLE = 0x06040043
ABORT_LENGTH = 0x06070010
ABORT_NO_SUBINDEX = 0x06090011
ABORT_RANGE = 0x06090030
ABORT_TOO_HIGH = 0x06090031
ABORT_TOO_LOW = 0x06090032
ABORT_DEVICE_STATE = 0x08000022

PDO_INVALID = 0x80000000  # COB-ID bit 31: the PDO (or the EMCY, 0x1014) does not exist
_HDR = struct.Struct("<BHB")          # SDO command, index, subindex
_ABORT = struct.Struct("<BHBL")
_INIT_UP = struct.Struct("<BHBL")     # segmented upload initiate: size
_EMCY = struct.Struct("<HBL1x")       # code, error register, Copley latched faults, pad


class _Abort(Exception):
    def __init__(self, code: int):
        super().__init__(f"SDO abort 0x{code:08X}")
        self.code = code


class _Obj:
    """One object dictionary entry of the store."""

    __slots__ = ("index", "sub", "name", "data_type", "codec", "size", "readable", "writable",
                 "minimum", "maximum", "default", "value", "mappable")

    def __init__(self, var: ODVariable):
        self.index, self.sub, self.name = var.index, var.subindex, var.qualname
        self.data_type = var.data_type
        self.codec = ODVariable.STRUCT_TYPES.get(var.data_type)
        if self.codec is not None and not isinstance(self.codec, struct.Struct):
            raise ValueError(f"EDS object 0x{var.index:04X}:{var.subindex:02X}: type 0x{var.data_type:X} "
                             "is not supported by the emulator")
        self.size = self.codec.size if self.codec else None
        self.readable = var.readable
        self.writable = var.writable
        self.minimum, self.maximum = var.min, var.max
        self.default = var.default if var.default is not None else (0 if self.codec else "")
        self.value = self.default
        self.mappable = var.pdo_mappable

    def encode(self, value) -> bytes:
        if self.codec is not None:
            return self.codec.pack(value)
        if isinstance(value, (bytes, bytearray)):
            return bytes(value)
        return str(value).encode("ascii")

    def decode(self, data: bytes):
        if self.codec is not None:
            if len(data) != self.size:
                raise _Abort(ABORT_LENGTH)
            return self.codec.unpack(data)[0]
        if self.data_type == datatypes.VISIBLE_STRING:
            try:
                return data.decode("ascii")
            except UnicodeDecodeError:
                raise _Abort(ABORT_RANGE) from None
        return bytes(data)


class _Rpdo:
    __slots__ = ("cob", "size", "unpack", "setters", "synchronous", "pending")

    def __init__(self, cob, size, unpack, setters, synchronous):
        self.cob, self.size, self.unpack, self.setters = cob, size, unpack, setters
        self.synchronous = synchronous
        self.pending: bytes | None = None


class _Tpdo:
    __slots__ = ("cob", "pack", "values", "every", "count", "last", "event_ms", "next_event")

    def __init__(self, cob, pack, values, every, event_ms):
        self.cob, self.pack, self.values, self.every = cob, pack, values, every
        self.count = 0
        self.last: bytes | None = None
        self.event_ms = event_ms
        self.next_event = 0.0


class CopleyDriveNode(SyncedNode):
    """The emulated drive of one linear axis.

    ``cart`` is the physics it moves; ``counts_per_m`` the encoder (1e6: 1 um);
    ``loop_rate`` the inner PD loop (Hz); ``kp``/``kd`` the PD gains (N/m, N s/m),
    by default critically damped at ``bandwidth_hz`` for the cart's mass.
    Nothing is random: the same frames in give the same frames out.
    """

    # Live value of each PDO-mappable object (attribute name).
    _LIVE = {
        (0x1001, 0): "_error_register", (0x2183, 0): "_latched", (0x221C, 0): "_current",
        (0x6040, 0): "_controlword", (0x6041, 0): "_statusword", (0x6060, 0): "_mode",
        (0x6061, 0): "_mode_display", (0x6062, 0): "_demand_counts", (0x6064, 0): "_pos_counts",
        (0x606C, 0): "_vel_counts", (0x607A, 0): "_rx_target", (0x60F4, 0): "_fe_counts",
    }

    def __init__(self, node_id: int, cart: CartAxis, counts_per_m: float = 1e6, loop_rate: float = 4000.0,
                 kp: float | None = None, kd: float | None = None, bandwidth_hz: float = 40.0,
                 force_constant: float = 30.0, position_window: int = 100, eds: str | None = None):
        if not 1 <= int(node_id) <= 127:
            raise ValueError(f"CANopen node id must be 1..127, got {node_id!r}")
        if not counts_per_m or not math.isfinite(counts_per_m):
            raise ValueError(f"counts_per_m must be a finite nonzero number, got {counts_per_m!r}")
        if not loop_rate > 0:
            raise ValueError(f"inner loop rate must be > 0 Hz, got {loop_rate!r}")
        self.node_id = int(node_id)
        self.cart = cart
        self._cpm = float(counts_per_m)
        self._vel_scale = self._cpm / COUNTS_PER_UNIT["velocity"]  # m/s -> 0.1 counts/s
        self._loop_rate = float(loop_rate)
        wn = 2.0 * math.pi * bandwidth_hz
        self.kp = cart.mass * wn * wn if kp is None else float(kp)
        self.kd = max(0.0, 2.0 * cart.mass * wn - cart.viscous) if kd is None else float(kd)
        self.force_constant = float(force_constant)
        self.position_window = int(position_window)
        self.external_force = 0.0  # N, set by the rig before advance()

        self._build_store(eds or eds_path())
        self._powered = False
        self._nmt = NMT_BOOT
        self._now = 0.0
        self._cons_node, self._cons_time, self._cons_last = 0, 0.0, None  # heartbeat consumer (0x1016)
        self._next_hb = math.inf
        self._xfer: tuple | None = None  # SDO transfer in progress
        self._xfer_time = 0.0            # when its last request came (node clock)
        self._rx: dict[int, Callable[[bytes], None]] = {}
        self._rpdos: list[_Rpdo] = []
        self._sync_tpdos: list[_Tpdo] = []
        self._event_tpdos: list[_Tpdo] = []
        self._dt = -1.0
        self._reset_application()
        self._apply_comm()

    # ------------------------------------------------------------------ store
    def _build_store(self, path: str) -> None:
        od = canopen.import_od(path, self.node_id)
        self._store: dict[tuple[int, int], _Obj] = {}
        self._indices: set[int] = set()
        for index in od:
            entry = od[index]
            self._indices.add(index)
            variables = entry.values() if isinstance(entry, (ODRecord, ODArray)) else [entry]
            for var in variables:
                self._store[(var.index, var.subindex)] = _Obj(var)
        for key, obj in self._store.items():
            if obj.mappable and key not in self._LIVE:
                raise ValueError(f"EDS marks 0x{key[0]:04X}:{key[1]:02X} {obj.name} PDO-mappable, "
                                 "but the emulator has no live value for it")
        live = {key: (lambda a=attr: getattr(self, a)) for key, attr in self._LIVE.items()}
        self._getters: dict[tuple[int, int], Callable[[], object]] = live
        self._hooks: dict[tuple[int, int], Callable[[object], None]] = {
            (0x6040, 0): self._on_controlword, (0x607A, 0): self._set_rx_target,
            (0x6060, 0): self._set_mode, (0x2300, 0): self._set_desired_state,
            (0x6065, 0): self._cfg_changed, (0x605A, 0): self._cfg_changed, (0x6085, 0): self._cfg_changed,
            (0x6084, 0): self._cfg_changed,
            (0x607D, 1): self._cfg_changed, (0x607D, 2): self._cfg_changed,
            (0x1006, 0): self._set_cycle_period, (0x1017, 0): self._set_heartbeat,
            (0x1016, 1): self._set_consumer, (0x1014, 0): self._set_emcy_cob,
            (0x1003, 0): self._clear_error_history,
        }
        self._history = [self._store[(0x1003, k)] for k in range(1, 255) if (0x1003, k) in self._store]
        for index, sub in self._store:
            if 0x1400 <= index < 0x1600 or 0x1800 <= index < 0x1A00:
                self._hooks[(index, sub)] = self._pdo_comm_hook(index, sub)
            elif 0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00:
                self._hooks[(index, sub)] = self._pdo_map_hook(index, sub)

    def _value(self, index: int, sub: int = 0):
        return self._store[(index, sub)].value

    def _load_defaults(self, lo: int, hi: int) -> None:
        for (index, _), obj in self._store.items():
            if lo <= index <= hi:
                obj.value = obj.default

    # ------------------------------------------------------------------ power, NMT
    def power_on(self) -> None:
        """Switch the amplifier on: boot-up frame, NMT pre-operational, defaults from the EDS."""
        self._powered = True
        self._reset_application()
        self._demand = self._x_prev = self._x_target = self.cart.position
        self._update_feedback()  # the encoder reads where the cart is, before any SYNC
        self._reset_communication()

    def power_off(self) -> None:
        """Switch the amplifier off: it answers nothing and the motor is unpowered (heartbeat-loss tests)."""
        self._powered = False
        self._nmt = NMT_BOOT
        self._xfer = None
        self._go(SWITCH_ON_DISABLED)

    @property
    def powered(self) -> bool:
        return self._powered

    @property
    def nmt_state(self) -> int:
        return self._nmt

    def _reset_application(self) -> None:
        self._load_defaults(0x2000, 0xFFFF)
        self._controlword = self._value(0x6040)
        self._rx_target = self._value(0x607A)
        self._mode = self._mode_display = self._value(0x6060)
        self._desired = self._value(0x2300)
        self._latched = 0
        self._fault_register = 0  # error register bits of the latched fault
        self._errors: dict[int, int] = {}  # lasting errors (LASTING_ERRORS) now active
        self._error_register = 0
        self._current = 0
        self._state = NOT_READY
        self._motor = 0          # 0 off (coast), 1 track the interpolated target, 2 quick-stop ramp
        self._sat_time = 0.0
        self._limit_active = False
        x = self.cart.position
        self._demand = self._x_prev = self._x_target = x
        self._ramp_v = self._ramp_a = 0.0
        self._cfg_changed(None)
        self._update_feedback()
        self._go(SWITCH_ON_DISABLED)  # automatic transition 1

    def _reset_communication(self) -> None:
        self._load_defaults(0x1000, 0x1FFF)
        self._apply_comm()
        self._xfer = None
        self._errors.clear()  # communication errors start over with communication
        self._update_error_register()
        self._nmt = NMT_PREOP
        self._set_heartbeat(None)
        if self._powered:
            self.send(0x700 + self.node_id, b"\x00")

    def _apply_comm(self) -> None:
        self._emcy_cob = self._value(0x1014)
        self._period_s = self._value(0x1006) * 1e-6
        self._hb_s = self._value(0x1017) * 1e-3
        self._set_consumer(self._value(0x1016, 1), rebuild=False)
        self._rebuild_pdos()

    def _set_consumer(self, value, rebuild: bool = True) -> None:
        """0x1016 sub 1: watch node (bits 16-22)'s heartbeat, timeout in ms (bits 0-15); 0 = off."""
        self._cons_node = (value >> 16) & 0x7F
        self._cons_time = (value & 0xFFFF) * 1e-3 if self._cons_node else 0.0
        self._cons_last = None  # monitoring starts with the first heartbeat seen
        if rebuild:
            if not self._cons_node:
                self._clear_error(0x8130)  # nobody is watched any more
            self._rebuild_rx()

    def _on_consumer_heartbeat(self, data: bytes) -> None:
        self._cons_last = self._now
        if self._errors:
            self._clear_error(0x8130)  # the heartbeat is back

    def _consumer_timeout(self) -> None:
        """The controller went silent (CiA 301 heartbeat event, 0x1029 default): brake, then pre-operational."""
        self._cons_last = None
        self._raise_error(0x8130)  # life guard / heartbeat error
        if self._state == OP_ENABLED:
            self._start_quick_stop()
        if self._nmt == NMT_OPERATIONAL:
            self._nmt = NMT_PREOP

    def _on_nmt(self, data: bytes) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        cmd = data[0]
        if cmd == 0x01:
            self._nmt = NMT_OPERATIONAL
        elif cmd == 0x02:
            self._nmt = NMT_STOPPED
            self._xfer = None
        elif cmd == 0x80:
            self._nmt = NMT_PREOP
        elif cmd == 0x81:
            self._reset_application()
            self._reset_communication()
        elif cmd == 0x82:
            self._reset_communication()

    # ------------------------------------------------------------------ frames in
    def handle(self, msg) -> None:
        if not self._powered:
            return
        fn = self._rx.get(msg.arbitration_id)
        if fn is not None:
            fn(msg.data)

    def _rebuild_rx(self) -> None:
        rx: dict[int, Callable[[bytes], None]] = {0x000: self._on_nmt, 0x600 + self.node_id: self._on_sdo}
        if getattr(self, "_cons_time", 0.0):
            rx[0x700 + self._cons_node] = self._on_consumer_heartbeat
        for rp in self._rpdos:
            rx[rp.cob] = (lambda data, rp=rp: self._on_rpdo(rp, data))
        self._rx = rx
        self.routes_changed()

    def accepts(self, arb_id: int) -> bool:
        return arb_id in self._rx

    def _on_rpdo(self, rp: _Rpdo, data: bytes) -> None:
        if self._nmt != NMT_OPERATIONAL:
            return
        if len(data) < rp.size:
            self._raise_error(0x8210)  # PDO not processed due to length error
            return
        if self._errors:
            self._clear_error(0x8210)  # a PDO of the right length again
        if rp.synchronous:
            rp.pending = bytes(data)
            return
        for setter, value in zip(rp.setters, rp.unpack(data)):
            setter(value)

    # ------------------------------------------------------------------ SDO server
    def _on_sdo(self, data: bytes) -> None:
        if self._nmt == NMT_STOPPED:
            return
        if self._motor == 0:
            self._update_feedback()  # the encoder is live between SYNCs too (the cart may be pushed)
        if len(data) < 8:
            data = bytes(data) + bytes(8 - len(data))
        self._xfer_time = self._now
        cmd = data[0]
        ccs = cmd >> 5
        index, sub = data[1] | data[2] << 8, data[3]
        try:
            if ccs == 1:
                self._sdo_init_download(cmd, index, sub, data)
            elif ccs == 0:
                self._sdo_download_segment(cmd, data)
            elif ccs == 2:
                self._sdo_init_upload(index, sub)
            elif ccs == 3:
                self._sdo_upload_segment(cmd)
            elif ccs == 4:
                self._xfer = None  # the client aborted
            else:
                raise _Abort(ABORT_COMMAND)  # block transfers are not supported
        except _Abort as exc:
            if self._xfer is not None and ccs in (0, 3):
                index, sub = self._xfer[1].index, self._xfer[1].sub
            self._xfer = None
            self.send(0x580 + self.node_id, _ABORT.pack(0x80, index, sub, exc.code))

    def _lookup(self, index: int, sub: int) -> _Obj:
        obj = self._store.get((index, sub))
        if obj is None:
            raise _Abort(ABORT_NO_SUBINDEX if index in self._indices else ABORT_NO_OBJECT)
        return obj

    def _respond(self, data: bytes) -> None:
        self.send(0x580 + self.node_id, data)

    def _sdo_init_download(self, cmd: int, index: int, sub: int, data: bytes) -> None:
        obj = self._lookup(index, sub)
        self._xfer = None
        if not obj.writable:
            raise _Abort(ABORT_READ_ONLY)
        expedited, size_given = cmd & 0x02, cmd & 0x01
        if expedited:
            if size_given:
                payload = data[4:8 - ((cmd >> 2) & 0x03)]
            else:
                payload = data[4:4 + obj.size] if obj.size else data[4:8]
            self.write_object(obj, bytes(payload))
            self._respond(_HDR.pack(0x60, index, sub) + b"\x00\x00\x00\x00")
            return
        size = int.from_bytes(data[4:8], "little") if size_given else None
        if size is not None and obj.size is not None and size != obj.size:
            raise _Abort(ABORT_LENGTH)
        self._xfer = ("down", obj, bytearray(), size, 0)
        self._respond(_HDR.pack(0x60, index, sub) + b"\x00\x00\x00\x00")

    def _sdo_download_segment(self, cmd: int, data: bytes) -> None:
        x = self._xfer
        if x is None or x[0] != "down":
            raise _Abort(ABORT_COMMAND)
        _, obj, buf, size, toggle = x
        if (cmd >> 4) & 1 != toggle:
            raise _Abort(ABORT_TOGGLE)
        buf += data[1:8 - ((cmd >> 1) & 0x07)]
        if cmd & 0x01:
            if size is not None and len(buf) != size:
                raise _Abort(ABORT_LENGTH)
            self.write_object(obj, bytes(buf))
            self._xfer = None
        else:
            self._xfer = ("down", obj, buf, size, toggle ^ 1)
        self._respond(bytes((0x20 | toggle << 4,)) + bytes(7))

    def _sdo_init_upload(self, index: int, sub: int) -> None:
        obj = self._lookup(index, sub)
        self._xfer = None
        if not obj.readable:
            raise _Abort(ABORT_WRITE_ONLY)
        payload = self.read_object(obj)
        n = len(payload)
        if 0 < n <= 4:
            self._respond(_HDR.pack(0x43 | (4 - n) << 2, index, sub) + payload + bytes(4 - n))
            return
        self._xfer = ("up", obj, payload, 0, 0)
        self._respond(_INIT_UP.pack(0x41, index, sub, n))

    def _sdo_upload_segment(self, cmd: int) -> None:
        x = self._xfer
        if x is None or x[0] != "up":
            raise _Abort(ABORT_COMMAND)
        _, obj, payload, offset, toggle = x
        if (cmd >> 4) & 1 != toggle:
            raise _Abort(ABORT_TOGGLE)
        chunk = payload[offset:offset + 7]
        offset += len(chunk)
        last = offset >= len(payload)
        self._xfer = None if last else ("up", obj, payload, offset, toggle ^ 1)
        self._respond(bytes((toggle << 4 | (7 - len(chunk)) << 1 | int(last),)) + chunk + bytes(7 - len(chunk)))

    def read_object(self, obj: _Obj) -> bytes:
        """The object's current value as wire bytes (live values through their getters)."""
        getter = self._getters.get((obj.index, obj.sub))
        return obj.encode(getter() if getter is not None else obj.value)

    def write_object(self, obj: _Obj, payload: bytes) -> None:
        """Decode, range-check and apply a value; raises _Abort with the CiA 301 code."""
        value = obj.decode(payload)
        if obj.minimum is not None and value < obj.minimum:
            raise _Abort(ABORT_TOO_LOW)
        if obj.maximum is not None and value > obj.maximum:
            raise _Abort(ABORT_TOO_HIGH)
        old = obj.value
        obj.value = value
        hook = self._hooks.get((obj.index, obj.sub))
        if hook is not None:
            try:
                hook(value)
            except _Abort:
                obj.value = old
                raise

    # ------------------------------------------------------------------ object hooks
    def _cfg_changed(self, _value) -> None:
        self._fe_window = self._value(0x6065)
        self._qs_option = self._value(0x605A)
        cpm, full = abs(self._cpm), self.cart.force_limit / self.cart.mass
        self._qs_decel = from_drive("acceleration", self._value(0x6085), cpm) or full
        self._profile_decel = from_drive("acceleration", self._value(0x6084), cpm) or full
        self._limit_lo, self._limit_hi = self._value(0x607D, 1), self._value(0x607D, 2)

    def _set_cycle_period(self, value) -> None:
        if not 100 <= value <= 1_000_000:
            raise _Abort(ABORT_RANGE)
        self._period_s = value * 1e-6

    def _set_heartbeat(self, _value) -> None:
        self._hb_s = self._value(0x1017) * 1e-3
        self._next_hb = self._now + self._hb_s if self._hb_s > 0 else math.inf

    def _set_desired_state(self, value) -> None:
        self._desired = value
        if value != DESIRED_STATE_CANOPEN and self._state in (READY, SWITCHED_ON, OP_ENABLED, QUICK_STOP):
            self._go(SWITCH_ON_DISABLED)
        self._update_status()

    def _set_mode(self, value) -> None:
        if value != 0 and not _MODE_BITS.get(value, 0) & self._value(0x6502):
            raise _Abort(ABORT_RANGE)
        if self._state == OP_ENABLED and value != self._mode:
            raise _Abort(ABORT_DEVICE_STATE)  # refuse a mode change while the motor is enabled
        self._mode = self._mode_display = value
        self._update_status()

    def _set_rx_target(self, value) -> None:
        self._rx_target = value

    def _pdo_comm_hook(self, index: int, sub: int) -> Callable[[object], None]:
        def hook(value) -> None:
            if sub == 1:
                old = self._cob_cache.get(index, PDO_INVALID)  # the COB-ID before this write
                if value & 0x20000000:
                    raise _Abort(ABORT_RANGE)  # no 29-bit PDOs
                if not old & PDO_INVALID and not value & PDO_INVALID and (old ^ value) & 0x7FF:
                    raise _Abort(ABORT_RANGE)  # a valid PDO's COB-ID changes only while disabled
            elif sub == 2 and not (value <= 240 or value in (254, 255)):
                raise _Abort(ABORT_RANGE)
            self._rebuild_pdos()

        return hook

    def _pdo_map_hook(self, index: int, sub: int) -> Callable[[object], None]:
        tx = index >= 0x1A00
        comm = index - 0x200

        def hook(value) -> None:
            if not self._cob_cache.get(comm, PDO_INVALID) & PDO_INVALID:
                raise _Abort(ABORT_DEVICE_STATE)  # disable the PDO (COB-ID bit 31) first
            if sub == 0:
                if (index, value) not in self._store:
                    raise _Abort(ABORT_TOO_HIGH)
                bits = sum(self._check_entry(self._value(index, k), tx) for k in range(1, value + 1))
                if bits > 64:
                    raise _Abort(ABORT_PDO_LENGTH)
                self._rebuild_pdos()
            else:
                if self._value(index, 0) != 0:
                    raise _Abort(ABORT_DEVICE_STATE)  # set sub0 = 0 before changing entries
                self._check_entry(value, tx)

        return hook

    def _check_entry(self, entry: int, tx: bool) -> int:
        obj = self._store.get((entry >> 16, (entry >> 8) & 0xFF))
        if obj is None:
            raise _Abort(ABORT_NO_OBJECT)
        if not obj.mappable or not (obj.readable if tx else obj.writable):
            raise _Abort(ABORT_NOT_MAPPABLE)
        if obj.size is None or entry & 0xFF != obj.size * 8:
            raise _Abort(ABORT_INCOMPATIBLE)
        return entry & 0xFF

    # ------------------------------------------------------------------ PDO encoders
    def _mapped(self, map_index: int) -> list[_Obj]:
        n = self._value(map_index, 0)
        out = []
        for k in range(1, n + 1):
            e = self._value(map_index, k)
            out.append(self._store[(e >> 16, (e >> 8) & 0xFF)])
        return out

    def _rebuild_pdos(self) -> None:
        self._cob_cache = {}
        rpdos, sync_t, event_t = [], [], []
        for n in range(512):
            rc, tc = 0x1400 + n, 0x1800 + n
            if rc not in self._indices and tc not in self._indices:
                break
            if rc in self._indices:
                cob = self._value(rc, 1)
                self._cob_cache[rc] = cob
                if not cob & PDO_INVALID:
                    objs = self._mapped(0x1600 + n)
                    fmt = struct.Struct("<" + "".join(o.codec.format.lstrip("<") for o in objs))
                    setters = [self._pdo_setter(o) for o in objs]
                    rpdos.append(_Rpdo(cob & 0x7FF, fmt.size, fmt.unpack_from, setters,
                                       self._value(rc, 2) <= 240))
            if tc in self._indices:
                cob = self._value(tc, 1)
                self._cob_cache[tc] = cob
                if not cob & PDO_INVALID:
                    objs = self._mapped(0x1A00 + n)
                    fmt = struct.Struct("<" + "".join(o.codec.format.lstrip("<") for o in objs))
                    attrs = [self._LIVE[(o.index, o.sub)] for o in objs]
                    if len(attrs) == 1:
                        one = attrgetter(attrs[0])
                        values = (lambda s, one=one: (one(s),))
                    elif attrs:
                        values = attrgetter(*attrs)
                    else:
                        values = (lambda s: ())
                    ttype = self._value(tc, 2)
                    event_ms = self._value(tc, 5) if (tc, 5) in self._store else 0
                    tp = _Tpdo(cob & 0x7FF, fmt.pack, values, ttype, event_ms)
                    (sync_t if ttype <= 240 else event_t).append(tp)
        self._rpdos, self._sync_tpdos, self._event_tpdos = rpdos, sync_t, event_t
        for tp in event_t:
            tp.next_event = self._now + tp.event_ms * 1e-3 if tp.event_ms else math.inf
        self._rebuild_rx()

    def _pdo_setter(self, obj: _Obj) -> Callable[[int], None]:
        def setter(value) -> None:
            try:
                self.write_object(obj, obj.encode(value))
            except _Abort:  # a PDO has no answer: report it as an EMCY
                self._raise_error(0x6320)  # parameter error
                return
            if self._errors:
                self._clear_error(0x6320)  # a value taken again

        if (obj.index, obj.sub) == (0x6040, 0):
            return self._on_controlword  # hot: no wrapper
        if (obj.index, obj.sub) == (0x607A, 0):
            return self._set_rx_target
        return setter

    # ------------------------------------------------------------------ CiA 402
    @property
    def state(self) -> str:
        return STATE_NAMES[self._state]

    @property
    def statusword(self) -> int:
        return self._statusword

    @property
    def latched_faults(self) -> int:
        return self._latched

    def _go(self, state: int) -> None:
        """Enter ``state``; the motor follows: only operation enabled and quick stop drive it."""
        if state == OP_ENABLED and self._state != OP_ENABLED:
            # Hold here until the next SYNC latches 0x607A, which keeps whatever
            # it holds: setting it to the actual position first is the master's job.
            x = self.cart.position
            self._demand = self._x_prev = self._x_target = x
            self._motor = 1
        elif state not in (OP_ENABLED, QUICK_STOP):
            self._motor = 0
        self._state = state
        self._sat_time = 0.0
        self._update_status()

    def _on_controlword(self, cw: int) -> None:
        """Apply a controlword at once (RPDO or SDO), as a Copley drive does."""
        prev, self._controlword = self._controlword, cw
        if self._desired != DESIRED_STATE_CANOPEN:
            return  # Copley: CiA 402 control only in desired state 30
        st = self._state
        if st == FAULT:
            if cw & 0x80 and not prev & 0x80:
                self._fault_reset()
            return
        if st in (FAULT_REACTION, NOT_READY) or cw & 0x80:
            return
        if not cw & 0x02:                               # disable voltage
            if st != SWITCH_ON_DISABLED:
                self._go(SWITCH_ON_DISABLED)
        elif not cw & 0x04:                             # quick stop
            if st in (READY, SWITCHED_ON):
                self._go(SWITCH_ON_DISABLED)
            elif st == OP_ENABLED:
                self._start_quick_stop()
        elif not cw & 0x01:                             # shutdown
            if st in (SWITCH_ON_DISABLED, SWITCHED_ON, OP_ENABLED):
                self._go(READY)
        elif not cw & 0x08:                             # switch on / disable operation
            if st in (READY, OP_ENABLED):
                self._go(SWITCHED_ON)
        elif st in (SWITCHED_ON, READY):                # enable operation (3+4 from ready)
            self._go(OP_ENABLED)
        elif st == QUICK_STOP and self._qs_option >= 5:  # transition 16
            self._go(OP_ENABLED)

    def _start_quick_stop(self) -> None:
        opt = self._qs_option
        if opt == 0:
            self._go(SWITCH_ON_DISABLED)  # disable drive function: coast
            return
        self._ramp_v = self.cart.velocity
        # CiA 402 0x605A: 1/5 slow-down ramp (0x6084), 2/6 quick-stop ramp (0x6085), 3/7 current limit,
        # 4/8 voltage limit (here also the force limit: the emulated amplifier has no voltage model).
        if opt in (1, 5):
            self._ramp_a = self._profile_decel
        elif opt in (2, 6):
            self._ramp_a = self._qs_decel
        else:
            self._ramp_a = self.cart.force_limit / self.cart.mass
        self._x_target = self._demand
        self._motor = 2
        self._go(QUICK_STOP)

    def _fault(self, code: int) -> None:
        if self._state in (FAULT, FAULT_REACTION):
            return
        bit, reg, _ = FAULTS[code]
        self._latched |= bit
        self._fault_register |= reg | ERR_GENERIC
        self._update_error_register()
        self._go(FAULT_REACTION)  # the reaction is "motor off": done at once
        self._emcy(code)
        self._go(FAULT)

    def inject_fault(self, code: int) -> None:
        """Test hook for tests of fault handling: raise the fault with EMCY ``code`` now."""
        if code not in FAULTS:
            known = ", ".join(f"0x{c:04X} {t}" for c, (_, _, t) in FAULTS.items())
            raise ValueError(f"no emulated fault has EMCY code 0x{code:04X} (known: {known})")
        self._fault(code)

    def _fault_reset(self) -> None:
        self._latched = 0
        self._fault_register = 0
        self._update_error_register()  # lasting errors keep their bits
        self._go(SWITCH_ON_DISABLED)
        self._emcy(0x0000)

    def _raise_error(self, code: int) -> None:
        """A lasting error starts: its error register bits, one EMCY (none again while it lasts)."""
        if code in self._errors:
            return
        self._errors[code] = LASTING_ERRORS[code]
        self._update_error_register()
        self._emcy(code)

    def _clear_error(self, code: int) -> None:
        """A lasting error ends: EMCY 0x0000 with the error register that remains."""
        if self._errors.pop(code, None) is None:
            return
        self._update_error_register()
        self._emcy(0x0000)

    def _update_error_register(self) -> None:
        reg = self._fault_register
        for bits in self._errors.values():
            reg |= bits
        self._error_register = reg

    def _emcy(self, code: int) -> None:
        """Send an EMCY on 0x1014's COB-ID (none while its bit 31 is set); errors go into 0x1003."""
        if code:
            self._log_error(code)
        cob = self._emcy_cob
        if self._powered and self._nmt in (NMT_PREOP, NMT_OPERATIONAL) and not cob & PDO_INVALID:
            self.send(cob & 0x7FF, _EMCY.pack(code, self._error_register, self._latched))

    def _log_error(self, code: int) -> None:
        """0x1003 pre-defined error field: newest at sub 1, the count in sub 0 (CiA 301)."""
        history = self._history
        if not history:
            return
        for k in range(len(history) - 1, 0, -1):
            history[k].value = history[k - 1].value
        history[0].value = code  # bits 16-31, manufacturer-specific information: none
        count = self._store[(0x1003, 0)]
        count.value = min(count.value + 1, len(history))

    def _clear_error_history(self, value) -> None:
        if value != 0:
            raise _Abort(ABORT_RANGE)  # CiA 301: only 0 may be written, and it clears the field
        for obj in self._history:
            obj.value = 0

    def _set_emcy_cob(self, value) -> None:
        if value & 0x60000000:
            raise _Abort(ABORT_RANGE)  # no 29-bit EMCY; bit 30 is reserved
        old = self._emcy_cob
        if not old & PDO_INVALID and not value & PDO_INVALID and (old ^ value) & 0x7FF:
            raise _Abort(ABORT_RANGE)  # CiA 301: the CAN-ID changes only while the EMCY is invalid
        self._emcy_cob = value

    def _update_status(self) -> None:
        st = self._state
        sw = _STATUS_BASE[st]
        if self._desired == DESIRED_STATE_CANOPEN:
            sw |= SW_REMOTE
        if st == OP_ENABLED or st == QUICK_STOP:
            fe = self._fe_counts
            if fe < 0:
                fe = -fe
            if fe > self._fe_window >> 1:
                sw |= SW_WARNING
            if self._limit_active or self._sat_time > 0.0:
                sw |= SW_LIMIT
            if st == OP_ENABLED:
                if self._mode == MODE_CSP:
                    sw |= SW_CSP_FOLLOWING
                if abs(self._rx_target - self._pos_counts) <= self.position_window:
                    sw |= SW_TARGET_REACHED
            elif self._motor == 1:
                sw |= SW_TARGET_REACHED  # quick stop ramp finished
        if self._latched & 0x200:
            sw |= SW_FOLLOWING_ERROR
        self._statusword = sw

    # ------------------------------------------------------------------ cycle
    @property
    def cycle_period_s(self) -> float:
        """The communication cycle period (0x1006): what the rig uses as its SYNC period."""
        return self._period_s

    @property
    def position(self) -> float:
        """True cart position, m."""
        return self.cart.position

    @property
    def velocity(self) -> float:
        """True cart velocity, m/s."""
        return self.cart.velocity

    def sync_latch(self) -> None:
        if not self._powered:
            return
        for rp in self._rpdos:
            if rp.pending is not None:
                data, rp.pending = rp.pending, None
                for setter, value in zip(rp.setters, rp.unpack(data)):
                    setter(value)
        if self._state == OP_ENABLED and self._mode == MODE_CSP:
            t = self._rx_target
            lo, hi = self._limit_lo, self._limit_hi
            self._limit_active = False
            if lo < hi:
                if t < lo:
                    t, self._limit_active = lo, True
                elif t > hi:
                    t, self._limit_active = hi, True
            self._x_target = t / self._cpm

    def advance(self, dt: float) -> None:
        if dt != self._dt:
            self._dt = dt
            self._n = max(1, int(dt * self._loop_rate + 0.5))
            self._h = dt / self._n
        n, h = self._n, self._h
        cart, fext = self.cart, self.external_force
        motor = self._motor
        if motor == 0:
            for _ in range(n):
                cart.step(h, 0.0, fext)
            self._demand = cart.position
        elif motor == 1:
            self._track(n, h, dt, cart, fext)
        else:
            self._ramp(n, h, cart, fext)
        self._update_feedback()

    def _track(self, n: int, h: float, dt: float, cart: CartAxis, fext: float) -> None:
        x0 = self._x_prev
        dx = self._x_target - x0
        vff = dx / dt
        kp, kd, limit = self.kp, self.kd, cart.force_limit
        sat = self._sat_time
        inv_n = 1.0 / n
        # CartAxis.step inlined: this loop runs 4 times per cycle per axis.
        x, v = cart.position, cart.velocity
        b, inv_m = cart.viscous, cart._inv_mass
        xd = x0
        f = 0.0
        for i in range(1, n + 1):
            xd = x0 + dx * (i * inv_n)
            f = kp * (xd - x) + kd * (vff - v)
            if f >= limit:
                f = limit
                sat += h
            elif f <= -limit:
                f = -limit
                sat += h
            else:
                sat = 0.0
            v += h * (f + fext - b * v) * inv_m
            x += h * v
        cart.position, cart.velocity, cart.motor_force = x, v, f
        self._demand = xd
        self._x_prev = self._x_target
        self._sat_time = sat
        if sat > OVERCURRENT_TIME:
            self._fault(0x2310)

    def _ramp(self, n: int, h: float, cart: CartAxis, fext: float) -> None:
        kp, kd, a = self.kp, self.kd, self._ramp_a
        v, x = self._ramp_v, self._x_target
        for _ in range(n):
            if v > 0.0:
                v = max(0.0, v - a * h)
            elif v < 0.0:
                v = min(0.0, v + a * h)
            x += v * h
            cart.step(h, kp * (x - cart.position) + kd * (v - cart.velocity), fext)
        self._ramp_v, self._x_target, self._demand = v, x, x
        # At the end of the ramp the loop holds the stop point until the cart
        # has settled, as a drive waits for zero speed before it disables.
        if v == 0.0 and abs(cart.velocity) < STANDSTILL:
            if self._qs_option <= 4:
                self._go(SWITCH_ON_DISABLED)
            else:
                self._x_prev = x
                self._motor = 1  # hold the stop position, stay in quick stop active

    def _update_feedback(self) -> None:
        cpm = self._cpm
        cart = self.cart
        pos = round(cart.position * cpm)
        self._pos_counts = pos
        self._vel_counts = round(cart.velocity * self._vel_scale)
        demand = round(self._demand * cpm)
        self._demand_counts = demand
        fe = demand - pos
        self._fe_counts = fe
        self._current = round(cart.motor_force * 100.0 / self.force_constant)
        if self._motor and self._fe_window != 0xFFFFFFFF and (fe > self._fe_window or -fe > self._fe_window):
            self._fault(0x8611)
        self._update_status()

    def sync_publish(self) -> None:
        if not self._powered or self._nmt != NMT_OPERATIONAL:
            return
        send = self.send
        for tp in self._sync_tpdos:
            if tp.every == 0:  # acyclic synchronous: on change
                data = tp.pack(*tp.values(self))
                if data != tp.last:
                    tp.last = data
                    send(tp.cob, data)
                continue
            tp.count += 1
            if tp.count >= tp.every:
                tp.count = 0
                send(tp.cob, tp.pack(*tp.values(self)))

    def tick(self, now: float) -> None:
        self._now = now
        if not self._powered:
            return
        if self._xfer is not None and now - self._xfer_time > SDO_SERVER_TIMEOUT:
            obj, self._xfer = self._xfer[1], None  # the client went quiet in mid transfer
            self.send(0x580 + self.node_id, _ABORT.pack(0x80, obj.index, obj.sub, ABORT_TIMEOUT))
        if self._cons_last is not None and now - self._cons_last > self._cons_time:
            self._consumer_timeout()
        if now >= self._next_hb:
            self.send(0x700 + self.node_id, bytes((self._nmt,)))
            self._next_hb += self._hb_s
            if self._next_hb <= now:
                self._next_hb = now + self._hb_s
        if self._event_tpdos and self._nmt == NMT_OPERATIONAL:
            for tp in self._event_tpdos:
                if now >= tp.next_event:
                    tp.next_event = now + tp.event_ms * 1e-3
                    self.send(tp.cob, tp.pack(*tp.values(self)))
