"""CiA 301 client pieces over a :class:`~hicdev.wire.port.CanPort`: NMT, SDO, heartbeat and EMCY.

Written on the port rather than on ``canopen.Network`` so that a driver shares
the controller's single port (one receive path, every frame tapped) and runs
in lockstep, where answers arrive on the sender's thread. The canopen package
supplies the object dictionary (EDS types) and the abort code texts.
"""

from __future__ import annotations

import struct
from typing import Callable

import can
from canopen.objectdictionary import ObjectDictionary, ODVariable
from canopen.sdo.exceptions import SdoAbortedError

from hicdev.devices import DeviceError
from hicdev.wire.port import CanPort

NMT_COMMANDS = {"start": 0x01, "stop": 0x02, "pre-operational": 0x80,
                "reset node": 0x81, "reset communication": 0x82}
NMT_STATE_NAMES = {0x00: "BOOT-UP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}

EMCY_TEXT = {
    0x0000: "error reset / no error", 0x1000: "generic error", 0x2310: "continuous over-current",
    0x2320: "short circuit", 0x3210: "DC-link over-voltage", 0x3220: "DC-link under-voltage",
    0x4210: "amplifier over-temperature", 0x4310: "motor over-temperature", 0x6320: "parameter error",
    0x7305: "incremental encoder error", 0x8110: "CAN overrun", 0x8130: "heartbeat / life guard error",
    0x8210: "PDO not processed due to length error", 0x8611: "following error",
}


def emcy_is_warning(code: int) -> bool:
    """True for an EMCY whose cause leaves the drive able to brake: communication (0x81xx), protocol
    (0x82xx, e.g. a PDO length error) and device software (0x6xxx, e.g. a parameter error), CiA 301's
    error code classes. Current, voltage, temperature, hardware, encoder (0x73xx) and control (0x86xx,
    following error) EMCYs are the drive's own faults."""
    return code >> 8 in (0x81, 0x82) or code >> 12 == 0x6


def emcy_text(code: int) -> str:
    """Meaning of an EMCY error code (CiA 301/402 generic codes; else its class)."""
    if code in EMCY_TEXT:
        return EMCY_TEXT[code]
    classes = {0x1: "generic", 0x2: "current", 0x3: "voltage", 0x4: "temperature", 0x5: "device hardware",
               0x6: "device software", 0x7: "additional modules", 0x8: "monitoring", 0x9: "external error",
               0xF: "additional functions", 0xFF: "device specific"}
    return f"{classes.get(code >> 12, 'unknown')} error"


def nmt_command(port: CanPort, cmd: int | str, node: int) -> None:
    """Send an NMT command (0x000 [command, node]); ``node`` 0 addresses every node."""
    if isinstance(cmd, str):
        if cmd not in NMT_COMMANDS:
            raise ValueError(f"NMT command {cmd!r}: expected one of {', '.join(NMT_COMMANDS)} or a number")
        cmd = NMT_COMMANDS[cmd]
    if cmd not in NMT_COMMANDS.values():
        raise ValueError(f"NMT command 0x{cmd:02X} is not a CiA 301 command")
    if not 0 <= node <= 127:
        raise ValueError(f"NMT node {node}: expected 0 (all) or 1..127")
    port.send(0x000, bytes((cmd, node)))


class SdoError(DeviceError):
    """An SDO transfer failed: the message names the node, the object and the reason."""


class SdoAbort(SdoError):
    """The server aborted an SDO transfer: ``code``, ``index``, ``subindex`` and the meaning."""

    def __init__(self, code: int, index: int, subindex: int, node_id: int | None = None, action: str = ""):
        self.code, self.index, self.subindex = code, index, subindex
        self.meaning = SdoAbortedError.CODES.get(code, "unknown abort code")
        where = f"node {node_id} " if node_id is not None else ""
        what = f"{action} of " if action else ""
        super().__init__(f"SDO {what}0x{index:04X}:{subindex:02X} aborted by {where}"
                         f"with 0x{code:08X}: {self.meaning}")


class SdoTimeout(SdoError):
    """No answer to an SDO request in time."""


class SdoProtocolError(SdoError):
    """The transfer completed but its data cannot be right (size or type does not match the object)."""


_REQ = struct.Struct("<BHB4s")
ABORT_TIMEOUT = 0x05040000  # CiA 301: SDO protocol timed out
ABORT_OUT_OF_MEMORY = 0x05040005  # CiA 301: out of memory


class SdoClient:
    """SDO client (expedited and segmented transfers) for one node over a port.

    ``od`` (a canopen ObjectDictionary, e.g. from the node's EDS) enables the
    typed helpers :meth:`read` and :meth:`write`. A response is taken only if
    it answers the request in flight (CiA 301 command specifier, index and
    sub-index; for segments the toggle bit); anything else on 0x580 + node, such
    as an answer that arrives after its transfer timed out, is ignored and
    counted in :attr:`stale`.
    """

    #: the most a segmented upload takes (bytes): our largest object is far smaller, and a server
    #: that keeps sending segments (or announces more) is aborted with CiA 301's "out of memory"
    MAX_UPLOAD = 65536

    def __init__(self, port: CanPort, node_id: int, timeout: float = 0.5, od: ObjectDictionary | None = None):
        if not 1 <= node_id <= 127:
            raise ValueError(f"SDO node id {node_id}: expected 1..127")
        self.port, self.node_id, self.timeout, self.od = port, node_id, timeout, od
        self._tx = 0x600 + node_id
        self._response: bytes | None = None
        self._accept: Callable[[bytes], bool] | None = None
        self.stale = 0  # responses ignored because they answer no request in flight
        port.subscribe(0x580 + node_id, self._on_response)

    def close(self) -> None:
        self.port.unsubscribe(0x580 + self.node_id, self._on_response)

    def _on_response(self, msg) -> None:
        data = bytes(msg.data)
        if self._accept is not None and self._response is None and len(data) == 8 and self._accept(data):
            self._response = data
        else:
            self.stale += 1

    def _error(self, cls, action: str, index: int, sub: int, reason: str) -> SdoError:
        return cls(f"SDO {action} of 0x{index:04X}:{sub:02X} on node {self.node_id}: {reason}")

    def _request(self, data: bytes, index: int, sub: int, action: str, accept: Callable[[bytes], bool]) -> bytes:
        """Send one request and wait for the response ``accept`` takes (or an abort of this object)."""

        def answers(resp: bytes) -> bool:
            if resp[0] == 0x80:
                return resp[1] | resp[2] << 8 == index and resp[3] == sub
            return accept(resp)

        self._response = None
        self._accept = answers
        stale0 = self.stale
        try:
            try:
                self.port.send(self._tx, data)
            except can.CanError as exc:
                raise self._error(SdoError, action, index, sub, f"request not sent: {exc}") from exc
            if not self.port.wait_until(lambda: self._response is not None, self.timeout):
                self._abort(index, sub, ABORT_TIMEOUT)
                ignored = self.stale - stale0
                extra = f" ({ignored} frames that answer no request in flight ignored)" if ignored else ""
                raise self._error(SdoTimeout, action, index, sub, f"no answer within {self.timeout:g} s{extra}")
        finally:
            self._accept = None
        resp = self._response
        if resp[0] == 0x80:
            raise SdoAbort(int.from_bytes(resp[4:8], "little"), index, sub, self.node_id, action)
        return resp

    def _abort(self, index: int, sub: int, code: int) -> None:
        try:
            self.port.send(self._tx, _REQ.pack(0x80, index, sub, code.to_bytes(4, "little")))
        except Exception:
            pass  # the transfer is dead either way

    @staticmethod
    def _echoes(resp: bytes, index: int, sub: int) -> bool:
        return resp[1] | resp[2] << 8 == index and resp[3] == sub

    def upload(self, index: int, sub: int = 0) -> bytes:
        """Read an object's bytes (expedited or segmented, as the server chooses).

        An expedited answer that does not indicate its size (CiA 301: e = 1,
        s = 0) gives all 4 data bytes; :meth:`read` trims them to the object's
        size from the object dictionary.
        """
        return self._upload(index, sub)[0]

    def _upload(self, index: int, sub: int) -> tuple[bytes, bool]:
        """The object's bytes and whether the server gave their size."""
        resp = self._request(_REQ.pack(0x40, index, sub, b"\0\0\0\0"), index, sub, "upload",
                             lambda r: r[0] >> 5 == 2 and self._echoes(r, index, sub))
        cmd = resp[0]
        if cmd & 0x02:  # expedited
            if not cmd & 0x01:
                return resp[4:8], False
            return resp[4:8 - ((cmd >> 2) & 0x03)], True
        size = int.from_bytes(resp[4:8], "little") if cmd & 0x01 else None
        limit = self.MAX_UPLOAD if size is None else min(size, self.MAX_UPLOAD)
        if size is not None and size > self.MAX_UPLOAD:
            self._abort(index, sub, ABORT_OUT_OF_MEMORY)
            raise self._error(SdoProtocolError, "upload", index, sub,
                              f"the server announced {size} bytes, more than the {self.MAX_UPLOAD} taken")
        data = bytearray()
        toggle = 0
        while True:
            seg = self._request(bytes((0x60 | toggle << 4,)) + bytes(7), index, sub, "upload",
                                lambda r, t=toggle: r[0] >> 5 == 0 and (r[0] >> 4) & 1 == t)
            data += seg[1:8 - ((seg[0] >> 1) & 0x07)]
            if seg[0] & 0x01:
                break
            if len(data) > limit:
                self._abort(index, sub, ABORT_OUT_OF_MEMORY)
                raise self._error(SdoProtocolError, "upload", index, sub,
                                  f"{len(data)} bytes and no last segment, more than the "
                                  + (f"{size} announced" if size is not None else f"{self.MAX_UPLOAD} taken"))
            toggle ^= 1
        if size is not None and len(data) != size:
            raise self._error(SdoProtocolError, "upload", index, sub,
                              f"got {len(data)} bytes, the server announced {size}")
        return bytes(data), size is not None

    def download(self, index: int, sub: int, data: bytes, segmented: bool = False) -> None:
        """Write an object's bytes (expedited up to 4 bytes unless ``segmented``, segmented beyond)."""
        data = bytes(data)
        n = len(data)
        ack = lambda r: r[0] == 0x60 and self._echoes(r, index, sub)  # noqa: E731
        if 0 < n <= 4 and not segmented:
            cmd = 0x23 | (4 - n) << 2
            self._request(_REQ.pack(cmd, index, sub, data + bytes(4 - n)), index, sub, "download", ack)
            return
        self._request(_REQ.pack(0x21, index, sub, n.to_bytes(4, "little")), index, sub, "download", ack)
        toggle = 0
        for off in range(0, max(n, 1), 7):
            chunk = data[off:off + 7]
            last = off + 7 >= n
            cmd = toggle << 4 | (7 - len(chunk)) << 1 | int(last)
            self._request(bytes((cmd,)) + chunk + bytes(7 - len(chunk)), index, sub, "download",
                          lambda r, t=toggle: r[0] >> 5 == 1 and (r[0] >> 4) & 1 == t)
            toggle ^= 1

    # -- typed helpers (need the object dictionary) ---------------------
    def variable(self, index: int, sub: int = 0) -> ODVariable:
        if self.od is None:
            raise DeviceError(f"typed SDO access to 0x{index:04X}:{sub:02X} of node {self.node_id} needs the "
                              "node's object dictionary (od=...)")
        try:
            entry = self.od[index]
            return entry if isinstance(entry, ODVariable) else entry[sub]
        except KeyError:
            raise DeviceError(f"0x{index:04X}:{sub:02X} is not in the object dictionary of node "
                              f"{self.node_id}") from None

    def read(self, index: int, sub: int = 0):
        """Upload and decode with the object's EDS data type."""
        var = self.variable(index, sub)
        data, sized = self._upload(index, sub)
        if var.fixed_size:
            size = len(var) // 8
            if not sized and len(data) >= size:
                data = data[:size]  # expedited without size: the object's own size
            if len(data) != size:
                raise self._error(SdoProtocolError, "upload", index, sub,
                                  f"got {len(data)} bytes, {var.name} is {size}")
        try:
            return var.decode_raw(data)
        except (ValueError, TypeError, struct.error, UnicodeDecodeError) as exc:
            raise self._error(SdoProtocolError, "upload", index, sub, f"cannot decode {data.hex()}: {exc}") from None

    def write(self, index: int, sub: int, value) -> None:
        """Encode with the object's EDS data type and download."""
        var = self.variable(index, sub)
        try:
            data = var.encode_raw(value)
        except (ValueError, TypeError, struct.error) as exc:
            raise ValueError(f"value {value!r} does not fit 0x{index:04X}:{sub:02X} {var.name} of node "
                             f"{self.node_id}: {exc}") from None
        self.download(index, sub, data)


class HeartbeatConsumer:
    """Heartbeat and boot-up frames (0x700 + node) of one node, on the port's control clock."""

    def __init__(self, port: CanPort, node_id: int, on_frame: Callable[[int, float], None] | None = None):
        self.port, self.node_id = port, node_id
        self.state: int | None = None      # last NMT state reported
        self.last_time: float | None = None
        self.bootups = 0
        self.frames = 0
        self.on_frame = on_frame
        port.subscribe(0x700 + node_id, self._on_frame)

    def _on_frame(self, msg) -> None:
        if msg.dlc < 1:
            return
        state = msg.data[0] & 0x7F
        now = self.port.now()
        self.state, self.last_time = state, now
        self.frames += 1
        if state == 0x00:
            self.bootups += 1
        if self.on_frame is not None:
            self.on_frame(state, now)

    def silent_for(self, now: float | None = None) -> float:
        """Seconds since the last frame (inf if none yet)."""
        if self.last_time is None:
            return float("inf")
        return (self.port.now() if now is None else now) - self.last_time

    def close(self) -> None:
        self.port.unsubscribe(0x700 + self.node_id, self._on_frame)


_EMCY = struct.Struct("<HB5s")


class EmcyConsumer:
    """EMCY frames (0x080 + node): ``on_emcy(code, error_register, manufacturer_bytes)``.

    CiA 301 (7.2.7.3; docs/devices.md) gives the EMCY message 8 bytes: error code, error
    register, 5 manufacturer bytes. A shorter frame goes to ``on_malformed(data)``
    instead (counted in :attr:`malformed`); zero-padding it would read a
    truncated error as whatever the padding says, a 1-byte ``00`` as an error reset.
    Without ``on_malformed`` it is only counted.
    """

    def __init__(self, port: CanPort, node_id: int, on_emcy: Callable[[int, int, bytes], None],
                 on_malformed: Callable[[bytes], None] | None = None):
        self.port, self.node_id, self.on_emcy, self.on_malformed = port, node_id, on_emcy, on_malformed
        self.last: tuple[int, int, bytes] | None = None
        self.malformed = 0
        port.subscribe(0x080 + node_id, self._on_frame)

    def _on_frame(self, msg) -> None:
        data = bytes(msg.data)
        if len(data) != 8:
            self.malformed += 1
            if self.on_malformed is not None:
                self.on_malformed(data)
            return
        code, reg, manuf = _EMCY.unpack(data)
        self.last = (code, reg, manuf)
        self.on_emcy(code, reg, manuf)

    def close(self) -> None:
        self.port.unsubscribe(0x080 + self.node_id, self._on_frame)
