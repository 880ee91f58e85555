"""Smoke test of real SocketCAN on vcan0: python-can and can-utils as peers.

These run in the vcan selection (``make test-vcan``: in a qemu VM here, or
directly on a lab PC that has vcan0). They check the plumbing every socketcan
protocol test relies on: frames cross the kernel both ways, kernel filters
apply, a burst is not dropped, and can-utils (a peer outside Python) sees what
python-can sends and vice versa. Timeouts scale with HICDEV_TIME_SLACK.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import threading
import time

import can
import pytest

from conftest import VCAN, vcan_available

_NO_VCAN = vcan_available()
pytestmark = [pytest.mark.vcan, pytest.mark.skipif(_NO_VCAN is not None, reason=_NO_VCAN or "")]

SLACK = float(os.environ.get("HICDEV_TIME_SLACK", "1"))
TIMEOUT = 2.0 * SLACK  # per frame; generous, nothing here measures time
PROBE_ID = 0x7E5  # readiness probe for candump; not used by any test frame
END_ID = 0x7E6  # end-of-capture marker

# One line of `candump -L`: "(1700000000.123456) vcan0 123#DEADBEEF"
CANDUMP_LINE = re.compile(r"^\((\d+\.\d+)\) (\S+) ([0-9A-F]{3}|[0-9A-F]{8})#([0-9A-F]*)$")


def needs(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.skip(f"{tool} not found: install can-utils (apt-get install can-utils)")
    return path


@pytest.fixture
def bus_pair():
    """Two python-can socketcan endpoints on vcan0 (kernel loopback joins them)."""
    a = can.Bus(interface="socketcan", channel=VCAN)
    b = can.Bus(interface="socketcan", channel=VCAN)
    yield a, b
    a.shutdown()
    b.shutdown()


def recv_or_fail(bus: can.BusABC, what: str) -> can.Message:
    msg = bus.recv(timeout=TIMEOUT)
    assert msg is not None, f"no frame received on {VCAN} within {TIMEOUT:.0f} s while waiting for {what}"
    return msg


def frame_key(msg: can.Message) -> tuple[int, bool, bytes]:
    return msg.arbitration_id, msg.is_extended_id, bytes(msg.data)


def test_python_can_send_receive(bus_pair):
    tx, rx = bus_pair
    sent = [
        can.Message(arbitration_id=0x181, data=b"\x01\x02\x03\x04\x05\x06", is_extended_id=False),
        can.Message(arbitration_id=0x000, data=b"\x81\x05", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE01, data=b"\xff" * 8, is_extended_id=True),
        can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),
    ]
    for msg in sent:
        tx.send(msg)
    got = [recv_or_fail(rx, f"frame {i}") for i in range(len(sent))]
    assert [frame_key(m) for m in got] == [frame_key(m) for m in sent]
    assert all(m.channel == VCAN for m in got)
    assert all(m.timestamp > 0 for m in got), "kernel timestamps missing"


def test_kernel_filter_drops_other_ids(bus_pair):
    tx, rx = bus_pair
    rx.set_filters([{"can_id": 0x581, "can_mask": 0x7FF, "extended": False}])
    tx.send(can.Message(arbitration_id=0x601, data=b"\x40\x00\x10\x00\x00\x00\x00\x00", is_extended_id=False))
    tx.send(can.Message(arbitration_id=0x581, data=b"\x43\x00\x10\x00\x92\x01\x02\x00", is_extended_id=False))
    msg = recv_or_fail(rx, "the filtered 0x581 answer")
    assert msg.arbitration_id == 0x581, f"the kernel filter let 0x{msg.arbitration_id:X} through"
    assert rx.recv(timeout=0.2 * SLACK) is None


def test_burst_arrives_complete_and_in_order(bus_pair):
    tx, rx = bus_pair
    total, batch = 600, 50  # more than one default receive buffer, read as it comes
    seen: list[int] = []
    for start in range(0, total, batch):
        for i in range(start, start + batch):
            tx.send(can.Message(arbitration_id=0x200, data=i.to_bytes(2, "little"), is_extended_id=False))
        for _ in range(batch):
            seen.append(int.from_bytes(recv_or_fail(rx, f"burst frame {len(seen)}").data, "little"))
    assert seen == list(range(total))


class Candump:
    """`candump -L` on vcan0 in a subprocess, its lines collected by a thread."""

    def __init__(self):
        cmd = [needs("candump"), "-L", VCAN]
        if shutil.which("stdbuf"):  # line-buffer candump's stdout into the pipe
            cmd = ["stdbuf", "-oL", *cmd]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.strip())
                self._cond.notify_all()

    def wait_for(self, can_id_hex: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not any(f" {can_id_hex}#" in line for line in self.lines):
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    return False
                self._cond.wait(left)
        return True

    def wait_ready(self, bus: can.BusABC):
        """Send probes until candump prints one: then its socket is bound."""
        deadline = time.monotonic() + 5 * TIMEOUT
        while time.monotonic() < deadline:
            bus.send(can.Message(arbitration_id=PROBE_ID, data=b"\x00", is_extended_id=False))
            if self.wait_for(f"{PROBE_ID:03X}", 0.1 * SLACK):
                return
        self.stop()
        pytest.fail(f"candump printed nothing within {5 * TIMEOUT:.0f} s; stderr: {self.proc.stderr.read()!r}")

    def stop(self) -> list[str]:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=TIMEOUT)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._reader.join(timeout=TIMEOUT)
        return list(self.lines)


def parse_candump(lines: list[str]) -> list[tuple[int, bool, bytes]]:
    frames = []
    for line in lines:
        m = CANDUMP_LINE.match(line)
        assert m, f"candump -L printed a line that is not a log record: {line!r}"
        _, iface, ident, data = m.groups()
        assert iface == VCAN
        frames.append((int(ident, 16), len(ident) == 8, bytes.fromhex(data)))
    return frames


def test_candump_captures_what_python_can_sends():
    sent = [
        can.Message(arbitration_id=0x000, data=b"\x01\x00", is_extended_id=False),
        can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x201, data=b"\x0f\x00\x10\x27\x00\x00", is_extended_id=False),
        can.Message(arbitration_id=0x18FF0042, data=b"\xde\xad\xbe\xef", is_extended_id=True),
    ]
    with can.Bus(interface="socketcan", channel=VCAN) as bus:
        dump = Candump()
        dump.wait_ready(bus)
        for msg in sent:
            bus.send(msg)
        bus.send(can.Message(arbitration_id=END_ID, data=b"\xff", is_extended_id=False))
        ended = dump.wait_for(f"{END_ID:03X}", 5 * TIMEOUT)
        lines = dump.stop()
    assert ended, f"candump did not print the end marker; it printed {lines!r}"
    captured = [f for f in parse_candump(lines) if f[0] not in (PROBE_ID, END_ID)]
    assert captured == [frame_key(m) for m in sent]


def test_python_can_receives_what_cansend_sends():
    cansend = needs("cansend")
    with can.Bus(interface="socketcan", channel=VCAN) as bus:
        for frame in ("601#2F00600001000000", "1F334455#1122334455667788", "080#"):
            subprocess.run([cansend, VCAN, frame], check=True, timeout=5 * TIMEOUT)
        got = [recv_or_fail(bus, f"frame {i} from cansend") for i in range(3)]
    assert [frame_key(m) for m in got] == [
        (0x601, False, bytes.fromhex("2F00600001000000")),
        (0x1F334455, True, bytes.fromhex("1122334455667788")),
        (0x080, False, b""),
    ]
