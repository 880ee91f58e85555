"""The SDO client against raw frames: the test is the server, writing CiA 301 frames out by hand.

python-can virtual bus; the server side is a Notifier on its own bus that
answers each request from a script, so every byte the client sees is a
literal from this file, not something our codec made.
"""

from __future__ import annotations

import time
import uuid

import can
import canopen
import pytest

from hicdev.devices import DeviceError
from hicdev.drivers.canopen import SdoAbort, SdoClient, SdoProtocolError, SdoTimeout
from hicdev.drivers.cia402 import eds_path
from hicdev.wire.bus import open_bus
from hicdev.wire.port import CanPort

NODE = 5
H = bytes.fromhex


class RawServer:
    """Answers SDO requests on 0x605 with scripted frames on 0x585 (``script``: request -> answers)."""

    def __init__(self, channel: str):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.script: dict[bytes, list[bytes]] = {}
        self.requests: list[bytes] = []
        self.notifier = can.Notifier(self.bus, [self._on_msg], timeout=0.02)

    def _on_msg(self, msg) -> None:
        if msg.arbitration_id != 0x600 + NODE:
            return
        req = bytes(msg.data)
        self.requests.append(req)
        for answer in self.script.get(req, []):
            self.send(answer)

    def send(self, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=0x580 + NODE, data=data, is_extended_id=False))

    def close(self) -> None:
        self.notifier.stop()
        self.bus.shutdown()


@pytest.fixture
def raw():
    channel = f"sdo-raw-{uuid.uuid4().hex[:8]}"
    server = RawServer(channel)
    port = CanPort(open_bus(f"virtual:{channel}"))
    sdo = SdoClient(port, NODE, timeout=0.3, od=canopen.import_od(eds_path(), NODE))
    yield server, sdo
    sdo.close()
    port.close()
    server.close()


def test_expedited_upload_without_size_is_trimmed_to_the_object(raw):
    server, sdo = raw
    # Statusword (UNSIGNED16) answered with e = 1, s = 0 (0x42): 4 data bytes, the last two not part of it.
    server.script[H("4041600000000000")] = [H("42416000370255aa")]
    assert sdo.upload(0x6041) == H("370255aa")  # raw: all four bytes, as the docstring says
    assert sdo.read(0x6041) == 0x0237
    # Device type (UNSIGNED32) the same way: all four bytes are the value.
    server.script[H("4000100000000000")] = [H("4200100092010200")]
    assert sdo.read(0x1000) == 0x00020192


def test_expedited_upload_with_size(raw):
    server, sdo = raw
    server.script[H("4041600000000000")] = [H("4b41600037020000")]  # e = 1, s = 1, n = 2
    assert sdo.upload(0x6041) == H("3702")
    assert sdo.read(0x6041) == 0x0237


def test_a_late_answer_is_not_taken_for_the_next_transfer(raw):
    server, sdo = raw
    # 0x6041 is not answered in time ...
    with pytest.raises(SdoTimeout, match=r"upload of 0x6041:00 on node 5: no answer"):
        sdo.upload(0x6041)
    sdo.port.wait_until(lambda: len(server.requests) == 2, 1.0)  # the server's thread has seen it
    assert server.requests[-1] == H("8041600000000405")  # the client aborted: 0x05040000 timed out
    # ... its answer arrives late, then the next transfer (position actual) gets its own answer.
    server.send(H("4b41600037020000"))
    server.script[H("4064600000000000")] = [H("4364600039300000")]
    stale = sdo.stale
    assert sdo.read(0x6064) == 12345
    assert sdo.stale == stale + 1


def test_a_late_download_ack_and_a_repeated_segment_are_ignored(raw):
    server, sdo = raw
    # A download acknowledge for another object, sent before the answer to an upload of 0x1008.
    late_ack = H("6085600000000000")
    name = b"Copley A"  # 8 bytes: two segments
    server.script[H("4008100000000000")] = [late_ack, H("4108100008000000")]
    first, second = H("00") + name[:7], H("1d") + name[7:] + bytes(6)  # toggle 0; toggle 1, 6 unused, last
    server.script[H("6000000000000000")] = [first]
    server.script[H("7000000000000000")] = [first, second]  # a repeat of segment 0 before segment 1
    assert sdo.upload(0x1008) == name
    assert sdo.stale >= 2


def test_segment_size_mismatch_names_node_object_and_reason(raw):
    server, sdo = raw
    server.script[H("4008100000000000")] = [H("4108100009000000")]  # announces 9 bytes
    server.script[H("6000000000000000")] = [H("01") + b"Copley "]  # 7 bytes, last segment
    with pytest.raises(SdoProtocolError, match=r"upload of 0x1008:00 on node 5: got 7 bytes, .* announced 9"):
        sdo.upload(0x1008)


def test_abort_of_the_object_in_flight_is_taken_others_ignored(raw):
    server, sdo = raw
    abort_other = H("8064600000000206")        # abort of 0x6064: not this transfer
    abort_this = H("8041600002000106")        # 0x06010002 attempt to write a read only object
    server.script[H("2b41600000000000")] = [abort_other, abort_this]
    with pytest.raises(SdoAbort) as info:
        sdo.download(0x6041, 0, H("0000"))
    assert (info.value.code, info.value.index, info.value.subindex) == (0x06010002, 0x6041, 0)
    assert "node 5" in str(info.value) and "0x6041:00" in str(info.value)
    assert sdo.stale == 1


def test_every_sdo_failure_is_a_device_error_naming_node_and_object(raw):
    server, sdo = raw
    server.script[H("4041600000000000")] = [H("4341600037020000")]  # sized: 4 bytes for a 2-byte object
    failures = []
    for call in (lambda: sdo.read(0x6041), lambda: sdo.upload(0x6064), lambda: sdo.read(0x1234),
                 lambda: SdoClient(sdo.port, NODE).read(0x6041)):
        with pytest.raises(DeviceError) as info:
            call()
        failures.append(str(info.value))
    assert all("node 5" in text for text in failures), failures
    assert "0x6041:00" in failures[0] and "got 4 bytes" in failures[0]
    assert "0x6064:00" in failures[1] and "0x1234:00" in failures[2] and "0x6041:00" in failures[3]


def test_literal_expedited_download_frame(raw):
    """CiA 301 expedited download of 0x6085 sub 0, 4 bytes: 23 85 60 00 + data, answered 60 85 60 00."""
    server, sdo = raw
    server.script[H("2385600080841e00")] = [H("6085600000000000")]
    sdo.write(0x6085, 0, 2_000_000)
    assert server.requests == [H("2385600080841e00")]


def _last_request(server: RawServer, timeout: float = 2.0) -> bytes:
    """The server's last request once an abort has reached its notifier thread (or the last one at timeout)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not (server.requests and server.requests[-1][:1] == H("80")):
        time.sleep(0.005)
    return server.requests[-1]


def test_a_server_that_never_sends_the_last_segment_is_aborted(raw):
    """Segments past the announced size (or past MAX_UPLOAD unannounced) end the transfer with an abort."""
    server, sdo = raw
    server.script[H("4008100000000000")] = [H("4108100009000000")]  # announces 9 bytes
    server.script[H("6000000000000000")] = [H("00") + b"Copley "]  # 7 bytes, not last
    server.script[H("7000000000000000")] = [H("10") + b"Control"]  # 7 more, still not last
    with pytest.raises(SdoProtocolError, match=r"upload of 0x1008:00 on node 5: 14 bytes and no last segment, "
                                               r"more than the 9 announced"):
        sdo.upload(0x1008)
    assert _last_request(server) == H("8008100005000405")  # abort, CiA 301 0x05040005 out of memory


def test_an_unannounced_upload_stops_at_the_cap(raw, monkeypatch):
    server, sdo = raw
    monkeypatch.setattr(SdoClient, "MAX_UPLOAD", 20)
    server.script[H("4008100000000000")] = [H("4008100000000000")]  # segmented, size not indicated
    server.script[H("6000000000000000")] = [H("00") + b"abcdefg"]
    server.script[H("7000000000000000")] = [H("10") + b"hijklmn"]
    with pytest.raises(SdoProtocolError, match=r"21 bytes and no last segment, more than the 20 taken"):
        sdo.upload(0x1008)
    assert _last_request(server)[:1] == H("80") and len(server.requests) == 5


def test_an_announced_size_beyond_the_cap_is_refused_at_once(raw):
    server, sdo = raw
    server.script[H("4008100000000000")] = [H("41081000") + (10**6).to_bytes(4, "little")]
    with pytest.raises(SdoProtocolError, match=r"announced 1000000 bytes, more than the 65536 taken"):
        sdo.upload(0x1008)
    assert _last_request(server) == H("8008100005000405")
