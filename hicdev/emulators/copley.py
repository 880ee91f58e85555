"""An emulated Copley servo amplifier with a ThrustTube cart: CANopen (CiA 301) + CiA 402 on the wire.

The object store is built from ``hicdev/specs/copley_thrusttube.eds`` (types,
access, limits, defaults), so the EDS and the emulator cannot disagree. What
the node does, as a real Copley drive does it:

- CiA 301 (NMT slave with boot-up and heartbeat, SDO server, PDOs, EMCY,
  heartbeat consumer) from the shared slave, :mod:`hicdev.emulators.canopen`;
- CiA 402 state machine behind Copley's gate: while 0x2300 (desired state) is
  not 30 the controlword is ignored;
- cyclic synchronous position (mode 8): the target latched at SYNC, linearly
  interpolated by a 4 kHz PD loop with the set-point difference as velocity
  feed-forward; quick stop per 0x605A; following-error and I2t faults with
  EMCY and Copley's latched fault bits (0x2183). A tracking error brakes on the
  velocity loop at 0x2102 before the motor goes off (CML; see ``_fault``).

Units on the wire are the drive's (:mod:`hicdev.specs.copley_units`, from
Copley's CML): positions in encoder counts, velocity in 0.1 counts/s,
decelerations in 10 counts/s^2, current in 0.01 A.

This module is the CiA 402 profile on that slave: the state machine, the
fault model and the inner loop; the values a PDO maps live in attributes.
"""

from __future__ import annotations

import math
import struct
from typing import Callable

from hicdev.emulators.canopen import CanopenSlave
from hicdev.emulators.canopen.emcy import ERR_GENERIC
from hicdev.emulators.canopen.store import ABORT_DEVICE_STATE, ABORT_RANGE, Abort
from hicdev.models.cart import CartAxis
from hicdev.specs import spec_path
from hicdev.specs.copley_units import COUNTS_PER_UNIT, from_drive

EDS_NAME = "copley_thrusttube.eds"


def eds_path() -> str:
    """Path of the drive's EDS (package data of hicdev.specs)."""
    return str(spec_path(EDS_NAME))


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
VELOCITY_STOP_SETTLE = 0.1  # s at zero command before a tracking error's velocity-loop stop ends anyway (assumed)

_MANUFACTURER = struct.Struct("<L1x")  # EMCY bytes 3-7: Copley latched faults (0x2183), pad


class CopleyDriveNode(CanopenSlave):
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
    _PDO_DIRECT = {(0x6040, 0): "_on_controlword", (0x607A, 0): "_set_rx_target"}

    def __init__(self, node_id: int, cart: CartAxis, counts_per_m: float = 1e6, loop_rate: float = 4000.0,
                 kp: float | None = None, kd: float | None = None, bandwidth_hz: float = 40.0,
                 force_constant: float = 30.0, position_window: int = 100, eds: str | None = None):
        if not counts_per_m or not math.isfinite(counts_per_m):
            raise ValueError(f"counts_per_m must be a finite nonzero number, got {counts_per_m!r}")
        if not loop_rate > 0:
            raise ValueError(f"inner loop rate must be > 0 Hz, got {loop_rate!r}")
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

        self._dt = -1.0
        super().__init__(node_id, eds or eds_path())

    def _profile_hooks(self) -> dict[tuple[int, int], Callable[[object], None]]:
        return {
            (0x6040, 0): self._on_controlword, (0x607A, 0): self._set_rx_target,
            (0x6060, 0): self._set_mode, (0x2300, 0): self._set_desired_state,
            (0x2120, 0): self._cfg_changed, (0x6065, 0): self._cfg_changed, (0x605A, 0): self._cfg_changed,
            (0x6085, 0): self._cfg_changed, (0x2102, 0): self._cfg_changed,
            (0x6084, 0): self._cfg_changed,
            (0x607D, 1): self._cfg_changed, (0x607D, 2): self._cfg_changed,
        }

    def _emcy_manufacturer(self) -> bytes:
        return _MANUFACTURER.pack(self._latched)

    # ------------------------------------------------------------------ profile hooks
    def _on_power_off(self) -> None:
        self._go(SWITCH_ON_DISABLED)  # the motor is unpowered

    def _before_sdo(self) -> None:
        if self._motor == 0:
            self._update_feedback()  # the encoder is live between SYNCs too (the cart may be pushed)

    def _on_heartbeat_lost(self) -> None:
        """The controller went silent: brake (then 0x1029's default: pre-operational)."""
        if self._state == OP_ENABLED:
            self._start_quick_stop()

    def _on_reset_application(self) -> None:
        self._controlword = self._value(0x6040)
        self._rx_target = self._value(0x607A)
        self._mode = self._mode_display = self._value(0x6060)
        self._desired = self._value(0x2300)
        self._latched = 0
        self._current = 0
        self._state = NOT_READY
        self._motor = 0          # 0 off (coast), 1 track the interpolated target, 2 quick-stop ramp,
        #                          3 the velocity loop's stop after a tracking error
        self._sat_time = 0.0
        self._limit_active = False
        x = self.cart.position
        self._demand = self._x_prev = self._x_target = x
        self._ramp_v = self._ramp_a = 0.0
        self._stop_v = self._stop_settle = 0.0
        self._cfg_changed(None)
        self._update_feedback()
        self._go(SWITCH_ON_DISABLED)  # automatic transition 1

    # ------------------------------------------------------------------ object hooks
    def _cfg_changed(self, _value) -> None:
        # Copley's windows (CML Amp.cpp): 0x2120 a tracking error (fault), 0x6065 a tracking warning (a bit).
        self._fe_window = self._value(0x2120)
        self._warn_window = self._value(0x6065)
        self._qs_option = self._value(0x605A)
        cpm, full = abs(self._cpm), self.cart.force_limit / self.cart.mass
        self._qs_decel = from_drive("acceleration", self._value(0x6085), cpm) or full
        self._profile_decel = from_drive("acceleration", self._value(0x6084), cpm) or full
        # 0x2102 = 0: "the deceleration is unlimited" (CML VelLoopConfig::estopDec): the force limit brakes
        self._estop_decel = from_drive("vloop_acceleration", self._value(0x2102), cpm) or math.inf
        self._limit_lo, self._limit_hi = self._value(0x607D, 1), self._value(0x607D, 2)

    def _set_desired_state(self, value) -> None:
        self._desired = value
        if value != DESIRED_STATE_CANOPEN and self._state in (READY, SWITCHED_ON, OP_ENABLED, QUICK_STOP):
            self._go(SWITCH_ON_DISABLED)
        self._update_status()

    def _set_mode(self, value) -> None:
        if value != 0 and not _MODE_BITS.get(value, 0) & self._value(0x6502):
            raise Abort(ABORT_RANGE)
        if self._state == OP_ENABLED and value != self._mode:
            raise Abort(ABORT_DEVICE_STATE)  # refuse a mode change while the motor is enabled
        self._mode = self._mode_display = value
        self._update_status()

    def _set_rx_target(self, value) -> None:
        self._rx_target = value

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
        if cw == prev and self._state == OP_ENABLED:
            # The command that enabled the drive, again (every cycle in the full frame set): only a
            # controlword enters operation enabled, so repeating the last one there changes nothing.
            return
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
        if self._state == FAULT or (self._state == FAULT_REACTION and code == 0x8611):
            return  # FAULT REACTION lasts only while the velocity loop brakes after a tracking error
        bit, reg, _ = FAULTS[code]
        self._latched |= bit
        self.emcy.fault_register |= reg | ERR_GENERIC
        self.emcy.update_register()
        if self._state == FAULT_REACTION:  # another fault while the velocity loop brakes: motor off now
            self.emcy.send(code)
            self._go(FAULT)
            return
        braking = code == 0x8611 and self._motor != 0 and abs(self.cart.velocity) >= STANDSTILL
        self._go(FAULT_REACTION)
        self.emcy.send(code)
        if braking:
            # CML (Amp.cpp, Amp::SetPositionErrorWindow): "A tracking error causes the amplifier to abort
            # any move in progress, and attempt to bring the motor to a stop using its velocity loop",
            # at 0x2102 (CML_AmpStruct.h, VelLoopConfig::estopDec: "If a tracking error occurs, the velocity
            # loop takes over control and drives to zero velocity using this deceleration value"; Amp.cpp
            # adds "subject to the velocity loop acceleration and deceleration limits", 0x2100/0x2101, not
            # modelled). Then FAULT, motor off: assumed (CiA 402 transition 14 at the end of the reaction).
            # Meanwhile the controlword is ignored: a small 0x2102 is a long brake.
            self._stop_v, self._stop_settle = self.cart.velocity, 0.0
            self._motor = 3
            return
        self._go(FAULT)  # any other fault: the reaction is "motor off", done at once

    def inject_fault(self, code: int) -> None:
        """Test hook for tests of fault handling: raise the fault with EMCY ``code`` now."""
        if code not in FAULTS:
            known = ", ".join(f"0x{c:04X} {t}" for c, (_, _, t) in FAULTS.items())
            raise ValueError(f"no emulated fault has EMCY code 0x{code:04X} (known: {known})")
        self._fault(code)

    def _fault_reset(self) -> None:
        self._latched = 0
        self.emcy.fault_register = 0
        self.emcy.update_register()  # lasting errors keep their bits
        self._go(SWITCH_ON_DISABLED)
        self.emcy.send(0x0000)

    def _update_status(self) -> None:
        st = self._state
        sw = _STATUS_BASE[st]
        if self._desired == DESIRED_STATE_CANOPEN:
            sw |= SW_REMOTE
        if st == OP_ENABLED or st == QUICK_STOP:
            fe = self._fe_counts
            if fe < 0:
                fe = -fe
            if fe > self._warn_window:
                sw |= SW_WARNING  # assumed: the tracking warning shows as the CiA 402 warning bit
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
    def position(self) -> float:
        """True cart position, m."""
        return self.cart.position

    @property
    def velocity(self) -> float:
        """True cart velocity, m/s."""
        return self.cart.velocity

    def _on_sync(self) -> None:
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
        elif motor == 2:
            self._ramp(n, h, cart, fext)
        else:
            self._velocity_stop(n, h, cart, fext)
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

    def _velocity_stop(self, n: int, h: float, cart: CartAxis, fext: float) -> None:
        """The velocity loop alone: its command ramps to zero at 0x2102; the PD loop's damping gain stands
        for the velocity loop's gain (assumed). The reaction ends at standstill, or (assumed) VELOCITY_STOP_SETTLE
        after the command reached zero: this P loop lets a steady push creep the cart, where the drive's PI loop
        would hold it."""
        a, kv, v_cmd, settle = self._estop_decel, self.kd, self._stop_v, self._stop_settle
        for _ in range(n):
            if v_cmd > 0.0:
                v_cmd = max(0.0, v_cmd - a * h)
            elif v_cmd < 0.0:
                v_cmd = min(0.0, v_cmd + a * h)
            else:
                settle += h
            cart.step(h, kv * (v_cmd - cart.velocity), fext)
        self._stop_v, self._stop_settle = v_cmd, settle
        self._demand = cart.position  # no position loop: no position error
        if v_cmd == 0.0 and (abs(cart.velocity) < STANDSTILL or settle >= VELOCITY_STOP_SETTLE):
            self._go(FAULT)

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
        # 0xFFFFFFFF = no monitoring: CiA 402's rule for 0x6065, assumed for Copley's 0x2120
        if self._motor and self._fe_window != 0xFFFFFFFF and (fe > self._fe_window or -fe > self._fe_window):
            self._fault(0x8611)
        self._update_status()
