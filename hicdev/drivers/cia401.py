"""A CiA 401 I/O module over CANopen: 8 digital lines each way, a 16-bit analog input and output.

Bring-up (:meth:`configure`): heartbeat; the module watches the controller's
heartbeat (0x1016) and, if the controller falls silent, sets its outputs by
itself: the digital outputs in ``error_mask`` to ``error_value`` (0x6206,
0x6207), the analog output to ``analog_error_code`` (0x6443 = 1, 0x6444), and
goes pre-operational (0x1029 = 0). RPDO1 = digital outputs 0x6200:1 +
analog output 0x6411:1, event-driven (applied on receipt); TPDO1 = digital
inputs 0x6000:1 + analog input 0x6401:1 on every SYNC. Then NMT start.
"""

from __future__ import annotations

import struct
from typing import Callable

from hicdev.devices import DeviceError, DeviceEvent
from hicdev.drivers.node import CanopenNode
from hicdev.specs import spec_path
from hicdev.wire.port import CanPort

EDS_NAME = "cia401_io.eds"
DEVICE_PROFILE_401 = 401
FULL_SCALE_V = 10.0
FULL_SCALE_CODE = 32767  # 16-bit converters: +-32767 = +-10 V (assumed, docs/devices.md)
_RPDO1 = struct.Struct("<Bh")  # digital outputs, analog output
_TPDO1 = struct.Struct("<Bh")  # digital inputs, analog input


def eds_path() -> str:
    return str(spec_path(EDS_NAME))


def volts_to_code(volts: float) -> int:
    return max(-32768, min(32767, round(volts / FULL_SCALE_V * FULL_SCALE_CODE)))


def code_to_volts(code: int) -> float:
    return code * FULL_SCALE_V / FULL_SCALE_CODE


class Cia401IoModule(CanopenNode):
    """I/O module ``node_id``; ``master_node_id``/``master_timeout_ms``: the controller heartbeat it watches."""

    USES = {
        (0x1000, 0): "r", (0x1017, 0): "w", (0x1016, 1): "rw", (0x1029, 1): "w",
        (0x6206, 1): "w", (0x6207, 1): "w", (0x6443, 1): "w", (0x6444, 1): "w",
        (0x6000, 1): "r", (0x6200, 1): "rw", (0x6401, 1): "r", (0x6411, 1): "rw",
        (0x1400, 1): "w", (0x1400, 2): "w", (0x1600, 0): "rw", (0x1600, 1): "rw", (0x1600, 2): "rw",
        (0x1800, 1): "w", (0x1800, 2): "w", (0x1A00, 0): "rw", (0x1A00, 1): "rw", (0x1A00, 2): "rw",
    }
    PDO_USES = {(0x6200, 1): "rpdo", (0x6411, 1): "rpdo", (0x6000, 1): "tpdo", (0x6401, 1): "tpdo"}
    RPDO1_MAP = (0x62000108, 0x64110110)
    TPDO1_MAP = (0x60000108, 0x64010110)
    DEVICE_PROFILE = DEVICE_PROFILE_401
    DEVICE_KIND = "CiA 401 I/O module"

    def __init__(self, port: CanPort, node_id: int, name: str, heartbeat_ms: int = 100,
                 master_node_id: int = 0, master_timeout_ms: int = 0, error_mask: int = 0xFF,
                 error_value: int = 0x00, analog_error_code: int = 0,
                 events: Callable[[DeviceEvent], None] | None = None, sdo_timeout: float = 0.5,
                 eds: str | None = None):
        if master_node_id and not (1 <= master_node_id <= 127 and 0 < master_timeout_ms <= 0xFFFF):
            raise ValueError(f"{name}: controller heartbeat node {master_node_id} / {master_timeout_ms} ms "
                             "out of range")
        if not (0 <= error_mask <= 0xFF and 0 <= error_value <= 0xFF and -32768 <= analog_error_code <= 32767):
            raise ValueError(f"{name}: error mask/value must be 8-bit and the analog error code 16-bit")
        super().__init__(port, node_id, name, eds or eds_path(), heartbeat_ms, events, sdo_timeout)
        self.master_node_id, self.master_timeout_ms = master_node_id, master_timeout_ms
        self.error_mask, self.error_value, self.analog_error_code = error_mask, error_value, analog_error_code
        self._rpdo_cob, self._tpdo_cob = 0x200 + node_id, 0x180 + node_id
        port.subscribe(self._tpdo_cob, self._on_tpdo)
        self._send = port.send
        self._dout = 0
        self._aout = 0
        self._din = self._ain = 0
        self._rx_din = self._rx_ain = 0

    def _on_tpdo(self, msg) -> None:
        data = msg.data
        if len(data) < _TPDO1.size:
            self._emit("frame_gap", f"TPDO1 of node {self.node_id} has {len(data)} bytes, expected {_TPDO1.size}",
                       critical=False)
            return
        self._rx_din, self._rx_ain = _TPDO1.unpack_from(data)
        self._pending = True

    # ------------------------------------------------------------------ bring-up
    def configure(self) -> None:
        """Heartbeat, the module's own reaction to a silent controller, PDO maps; then NMT start."""
        self.pre_operational()
        self._write(0x6200, 1, 0)  # outputs off before anything else
        self._write(0x6411, 1, 0)
        self._write(0x1017, 0, self.heartbeat_ms)
        self._write(0x6206, 1, self.error_mask)
        self._write(0x6207, 1, self.error_value)
        self._write(0x6443, 1, 1)
        self._write(0x6444, 1, self.analog_error_code)
        self._write(0x1029, 1, 0)  # communication error: pre-operational
        if self.master_node_id:
            self._write(0x1016, 1, (self.master_node_id << 16) | self.master_timeout_ms)
            got = self._read(0x1016, 1)
            if got != (self.master_node_id << 16) | self.master_timeout_ms:
                raise DeviceError(f"{self.name}: consumer heartbeat 0x1016:1 reads 0x{got:08X}")
        self._map_pdo(0x1400, 0x1600, self._rpdo_cob, 255, self.RPDO1_MAP)
        self._map_pdo(0x1800, 0x1A00, self._tpdo_cob, 1, self.TPDO1_MAP)
        self._dout, self._aout = 0, 0
        self.start()

    # ------------------------------------------------------------------ cycle
    def set_outputs(self, digital: int, analog_code: int) -> None:
        """Stage the digital outputs (bits) and the analog output (converter code); :meth:`write` sends them."""
        if not 0 <= digital <= 0xFF or not -32768 <= analog_code <= 32767:
            raise ValueError(f"{self.name}: outputs {digital!r}, {analog_code!r} do not fit 8 bits / INT16")
        self._dout, self._aout = digital, analog_code

    def write(self) -> None:
        """Send RPDO1 (digital outputs, analog output)."""
        if not self._started:
            raise DeviceError(f"{self.name}: write() before configure(): RPDO1 is not mapped and the module "
                              "is not NMT operational")
        self._send(self._rpdo_cob, _RPDO1.pack(self._dout, self._aout))

    def read(self) -> None:
        """Take the latest TPDO1 (digital inputs, analog input); check the heartbeat."""
        self._fresh = self._pending
        if self._pending:
            self._pending = False
            self._din, self._ain = self._rx_din, self._rx_ain
        if self._hb_timeout and not self._hb_lost:
            silent = self.port.now() - self._hb.last_time  # _check_silence()'s test, inlined: every cycle
            if silent > self._hb_timeout or silent < 0.0:
                self._check_silence()

    def stop_watching(self) -> None:
        """A clean exit: the module stops watching the controller (0x1016:1 = 0)."""
        if self.master_node_id and self._configured:
            self._write(0x1016, 1, 0)

    @property
    def digital_in(self) -> int:
        return self._din

    @property
    def analog_in_code(self) -> int:
        return self._ain

    @property
    def digital_out(self) -> int:
        return self._dout

    @property
    def analog_out_code(self) -> int:
        return self._aout

    def close(self) -> None:
        self.port.unsubscribe(self._tpdo_cob, self._on_tpdo)
        self._release()
