"""An emulated CiA 401 I/O module: 8 digital inputs and outputs, a 16-bit analog input and output.

Objects from ``hicdev/specs/cia401_io.eds``: digital inputs 0x6000:1, digital
outputs 0x6200:1, analog input 0x6401:1, analog output 0x6411:1 (INTEGER16,
+-32767 = +-10 V, assumed). The rig wires the lines (:meth:`set_inputs`,
:attr:`digital_out`, :attr:`analog_out_v`).

When the module loses its master (the heartbeat consumer 0x1016 times out)
it sets its outputs by itself: each digital output whose bit is set in the
error mode 0x6206 takes its bit of the error value 0x6207, the analog output
takes 0x6444 if its error mode 0x6443 is 1; then NMT follows 0x1029 (0:
pre-operational, where no RPDO changes them again). Powered off, every
output is dead: 0 V, all lines low.
"""

from __future__ import annotations

from hicdev.emulators.canopen import CanopenSlave
from hicdev.specs import spec_path

EDS_NAME = "cia401_io.eds"
FULL_SCALE_V = 10.0
FULL_SCALE_CODE = 32767  # 16-bit converter code at +10 V (assumed)


def eds_path() -> str:
    return str(spec_path(EDS_NAME))


def volts_to_code(volts: float) -> int:
    """A 16-bit converter: +-10 V = +-32767, clipped at the codes' ends."""
    return max(-32768, min(32767, round(volts / FULL_SCALE_V * FULL_SCALE_CODE)))


def code_to_volts(code: int) -> float:
    return code * FULL_SCALE_V / FULL_SCALE_CODE


class IoModule(CanopenSlave):
    """I/O module ``node_id``; its error reaction on a lost master is the module's own."""

    _LIVE = {(0x6000, 1): "_din", (0x6200, 1): "_dout", (0x6401, 1): "_ain", (0x6411, 1): "_aout"}
    _PDO_DIRECT = {(0x6200, 1): "_set_dout", (0x6411, 1): "_set_aout"}

    def __init__(self, node_id: int, eds: str | None = None):
        self._din = 0
        self._ain = 0
        self.cable_cut = False
        super().__init__(node_id, eds or eds_path())

    def cut_cable(self) -> None:
        """A fault to inject: the module's CAN cable is cut. It hears nothing and sends into nothing; its own
        timers (the heartbeat consumer) run on, so it loses its master and reacts as configured."""
        self.cable_cut = True
        self.send = lambda arb_id, data=b"": None

    def handle(self, msg) -> None:
        if not self.cable_cut:
            super().handle(msg)

    def _profile_hooks(self):
        return {(0x6200, 1): self._set_dout, (0x6411, 1): self._set_aout}

    def _on_reset_application(self) -> None:
        self._dout = self._value(0x6200, 1)
        self._aout = self._value(0x6411, 1)

    def _set_dout(self, value: int) -> None:
        self._dout = value

    def _set_aout(self, value: int) -> None:
        self._aout = value

    def _on_heartbeat_lost(self) -> None:
        """The master went silent: the outputs take their error values (0x6206/0x6207, 0x6443/0x6444)."""
        mask = self._value(0x6206, 1)
        self._dout = (self._dout & ~mask & 0xFF) | (self._value(0x6207, 1) & mask)
        if self._value(0x6443, 1) == 1:
            self._aout = max(-32768, min(32767, self._value(0x6444, 1)))

    def _on_power_off(self) -> None:
        self._dout = 0
        self._aout = 0

    # ------------------------------------------------------------------ the lines
    def set_inputs(self, analog_v: float, digital: int) -> None:
        """The rig's input lines now: the analog input in volts, the digital inputs as bits."""
        self._ain = volts_to_code(analog_v)
        self._din = digital & 0xFF

    @property
    def digital_out(self) -> int:
        return self._dout if self._powered else 0

    @property
    def analog_out_code(self) -> int:
        return self._aout if self._powered else 0

    @property
    def analog_out_v(self) -> float:
        return code_to_volts(self.analog_out_code)
