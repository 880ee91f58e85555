"""SDO server of an emulated slave (CiA 301): expedited and segmented transfers, aborts.

Block transfers are refused with ABORT_COMMAND. A segmented transfer whose
client goes quiet for longer than :data:`SDO_SERVER_TIMEOUT` is aborted with
0x05040000 (SDO protocol timed out).
"""

from __future__ import annotations

import struct
from hicdev.emulators.canopen.store import (ABORT_COMMAND, ABORT_LENGTH, ABORT_READ_ONLY, ABORT_TIMEOUT,
                                            ABORT_TOGGLE, ABORT_WRITE_ONLY, Abort, ObjectStore)

SDO_SERVER_TIMEOUT = 1.0  # s with no request before a segmented transfer is aborted (assumed)

_HDR = struct.Struct("<BHB")          # SDO command, index, subindex
_ABORT = struct.Struct("<BHBL")
_INIT_UP = struct.Struct("<BHBL")     # segmented upload initiate: size


class SdoServer:
    """Answers requests on 0x600 + node with responses on 0x580 + node."""

    def __init__(self, store: ObjectStore, node):
        self.store = store
        self.node = node  # its send() puts the responses on the wire
        self.tx = 0x580 + node.node_id
        self.xfer: tuple | None = None  # transfer in progress
        self.xfer_time = 0.0            # when its last request came (node clock)

    def reset(self) -> None:
        self.xfer = None

    def tick(self, now: float) -> None:
        if self.xfer is not None and now - self.xfer_time > SDO_SERVER_TIMEOUT:
            obj, self.xfer = self.xfer[1], None  # the client went quiet in mid transfer
            self.node.send(self.tx, _ABORT.pack(0x80, obj.index, obj.sub, ABORT_TIMEOUT))

    def on_request(self, data: bytes, now: float) -> None:
        if len(data) < 8:
            data = bytes(data) + bytes(8 - len(data))
        self.xfer_time = now
        cmd = data[0]
        ccs = cmd >> 5
        index, sub = data[1] | data[2] << 8, data[3]
        try:
            if ccs == 1:
                self._init_download(cmd, index, sub, data)
            elif ccs == 0:
                self._download_segment(cmd, data)
            elif ccs == 2:
                self._init_upload(index, sub)
            elif ccs == 3:
                self._upload_segment(cmd)
            elif ccs == 4:
                self.xfer = None  # the client aborted
            else:
                raise Abort(ABORT_COMMAND)  # block transfers are not supported
        except Abort as exc:
            if self.xfer is not None and ccs in (0, 3):
                index, sub = self.xfer[1].index, self.xfer[1].sub
            self.xfer = None
            self.node.send(self.tx, _ABORT.pack(0x80, index, sub, exc.code))

    def _respond(self, data: bytes) -> None:
        self.node.send(self.tx, data)

    def _init_download(self, cmd: int, index: int, sub: int, data: bytes) -> None:
        obj = self.store.lookup(index, sub)
        self.xfer = None
        if not obj.writable:
            raise Abort(ABORT_READ_ONLY)
        expedited, size_given = cmd & 0x02, cmd & 0x01
        if expedited:
            if size_given:
                payload = data[4:8 - ((cmd >> 2) & 0x03)]
            else:
                payload = data[4:4 + obj.size] if obj.size else data[4:8]
            self.store.write(obj, bytes(payload))
            self._respond(_HDR.pack(0x60, index, sub) + b"\x00\x00\x00\x00")
            return
        size = int.from_bytes(data[4:8], "little") if size_given else None
        if size is not None and obj.size is not None and size != obj.size:
            raise Abort(ABORT_LENGTH)
        self.xfer = ("down", obj, bytearray(), size, 0)
        self._respond(_HDR.pack(0x60, index, sub) + b"\x00\x00\x00\x00")

    def _download_segment(self, cmd: int, data: bytes) -> None:
        x = self.xfer
        if x is None or x[0] != "down":
            raise Abort(ABORT_COMMAND)
        _, obj, buf, size, toggle = x
        if (cmd >> 4) & 1 != toggle:
            raise Abort(ABORT_TOGGLE)
        buf += data[1:8 - ((cmd >> 1) & 0x07)]
        if cmd & 0x01:
            if size is not None and len(buf) != size:
                raise Abort(ABORT_LENGTH)
            self.store.write(obj, bytes(buf))
            self.xfer = None
        else:
            self.xfer = ("down", obj, buf, size, toggle ^ 1)
        self._respond(bytes((0x20 | toggle << 4,)) + bytes(7))

    def _init_upload(self, index: int, sub: int) -> None:
        obj = self.store.lookup(index, sub)
        self.xfer = None
        if not obj.readable:
            raise Abort(ABORT_WRITE_ONLY)
        payload = self.store.read(obj)
        n = len(payload)
        if 0 < n <= 4:
            self._respond(_HDR.pack(0x43 | (4 - n) << 2, index, sub) + payload + bytes(4 - n))
            return
        self.xfer = ("up", obj, payload, 0, 0)
        self._respond(_INIT_UP.pack(0x41, index, sub, n))

    def _upload_segment(self, cmd: int) -> None:
        x = self.xfer
        if x is None or x[0] != "up":
            raise Abort(ABORT_COMMAND)
        _, obj, payload, offset, toggle = x
        if (cmd >> 4) & 1 != toggle:
            raise Abort(ABORT_TOGGLE)
        chunk = payload[offset:offset + 7]
        offset += len(chunk)
        last = offset >= len(payload)
        self.xfer = None if last else ("up", obj, payload, offset, toggle ^ 1)
        self._respond(bytes((toggle << 4 | (7 - len(chunk)) << 1 | int(last),)) + chunk + bytes(7 - len(chunk)))
