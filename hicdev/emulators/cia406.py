"""An emulated CiA 406 counter module: an incremental encoder's A/B lines in, a position value on the bus.

The module decodes the sampled quadrature states x4 (:mod:`hicdev.models.quadrature`)
into a raw count that starts at 0 at power-on, and publishes (CiA 406,
objects from ``hicdev/specs/cia406_encoder.eds``):

    position 0x6004 = (sign * raw * units_per_rev 0x6001 / resolution 0x6501 + offset) mod range 0x6002

with sign -1 when 0x6000 bit 0 (code sequence) is set, scaling only when
0x6000 bit 2 is set; writing the preset 0x6003 sets the offset so the
position equals the preset now. An illegal transition (a count the counter
missed) sets the position error alarm (0x6503 bit 0) with an EMCY; the alarm
holds until a preset re-references the count (assumed: CiA 406 says "until
the alarm is cleared and the encoder is able to provide an accurate position
value").
"""

from __future__ import annotations

import struct

from hicdev.emulators.canopen import Abort, CanopenSlave
from hicdev.emulators.canopen.emcy import ERR_GENERIC
from hicdev.emulators.canopen.store import ABORT_RANGE
from hicdev.models.quadrature import QuadratureEncoder
from hicdev.specs import spec_path

EDS_NAME = "cia406_encoder.eds"
OP_CODE_SEQUENCE, OP_SCALING = 0x0001, 0x0004  # 0x6000 / 0x6500 bits (CiA 406)
ALARM_POSITION_ERROR = 0x0001                  # 0x6503 bit 0 (CiA 406)
# EMCY for a position error: CiA 406's own code not found; 0x7305 is CiA 402's "incremental sensor 1
# fault" (assumed). Bytes 3-4 alarms 0x6503, 5-6 warnings 0x6505 (Baumer EAM manual, section 8).
EMCY_POSITION_ERROR = 0x7305
_MANUFACTURER = struct.Struct("<HHx")


def eds_path() -> str:
    return str(spec_path(EDS_NAME))


class EncoderModule(CanopenSlave):
    """Counter module ``node_id`` reading ``encoder``; the rig sets :attr:`shaft_angle` (rad) each cycle."""

    _LIVE = {(0x6004, 0): "_position", (0x6503, 0): "_alarms"}

    def __init__(self, node_id: int, encoder: QuadratureEncoder | None = None, angle: float = 0.0,
                 eds: str | None = None):
        self.encoder = encoder or QuadratureEncoder()
        self.shaft_angle = float(angle)
        self._last_angle = self.shaft_angle
        self.illegal_transitions = 0  # since power-on (diagnostics; not an object)
        super().__init__(node_id, eds or eds_path())

    def _profile_hooks(self):
        return {(0x6000, 0): self._cfg_changed, (0x6001, 0): self._cfg_changed,
                (0x6002, 0): self._cfg_changed, (0x6003, 0): self._set_preset}

    def _emcy_manufacturer(self) -> bytes:
        return _MANUFACTURER.pack(self._alarms, self._value(0x6505))

    # ------------------------------------------------------------------ state
    def _on_reset_application(self) -> None:
        self._raw = 0  # an incremental counter counts from where the shaft is at power-on
        self._line_state = self.encoder.state(self.shaft_angle)
        self._last_angle = self.shaft_angle
        self._offset = 0
        self._alarms = 0
        self._cfg_changed(None)

    def _cfg_changed(self, _value) -> None:
        op = self._value(0x6000)
        if self._value(0x6001) == 0:
            raise Abort(ABORT_RANGE)
        self._sign = -1 if op & OP_CODE_SEQUENCE else 1
        self._scaling = bool(op & OP_SCALING)
        self._units = self._value(0x6001)
        self._resolution = self._value(0x6501)
        self._range = self._value(0x6002) or 1 << 32
        self._store[(0x6500, 0)].value = op & (OP_CODE_SEQUENCE | OP_SCALING)
        self._update_position()

    def _scaled(self) -> int:
        counts = self._sign * self._raw
        return counts * self._units // self._resolution if self._scaling else counts

    def _update_position(self) -> None:
        self._position = (self._scaled() + self._offset) % self._range

    def _set_preset(self, value) -> None:
        if value >= self._range:
            raise Abort(ABORT_RANGE)
        self._offset = value - self._scaled()
        self._update_position()
        if self._alarms:  # re-referenced: the position is right again
            self._alarms = 0
            self.emcy.fault_register = 0
            self.emcy.update_register()
            self.emcy.send(0x0000)

    # ------------------------------------------------------------------ cycle
    def advance(self, dt: float) -> None:
        """Sample the A/B lines over the last ``dt`` s (the shaft went to :attr:`shaft_angle`) and count."""
        angle, last = self.shaft_angle, self._last_angle
        self._last_angle = angle
        if not self._powered:
            self.encoder.sample(last, angle, dt)  # the lines move on unseen (a glitch is spent)
            return
        counts, illegal, self._line_state = self.encoder.decode_move(self._line_state, last, angle, dt)
        self._raw += counts
        self._update_position()
        if illegal:
            self.illegal_transitions += illegal
            self._position_error()

    def _position_error(self) -> None:
        if self._alarms & ALARM_POSITION_ERROR:
            return
        self._alarms |= ALARM_POSITION_ERROR
        self.emcy.fault_register |= ERR_GENERIC  # an encoder alarm is a generic error (Baumer EAM, sec. 8)
        self.emcy.update_register()
        self.emcy.send(EMCY_POSITION_ERROR)

    @property
    def position_value(self) -> int:
        return self._position

    @property
    def alarms(self) -> int:
        return self._alarms
