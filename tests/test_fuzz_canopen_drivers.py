"""Fuzzing the CANopen driver side: SDO answers, PDOs, EMCY, heartbeats and NMT no one chose.

The drivers run against their real emulators on the lockstep hub; a third
endpoint on the same wire (``inject``) puts garbage on it. Properties: only
:class:`~hicdev.drivers.canopen.SdoError` (a :class:`~hicdev.devices.DeviceError`)
escapes an SDO transfer with a server that answers garbage; nothing escapes a
driver's frame handlers, ``read`` or ``check_heartbeat``; the CiA 402 driver's
state is always the one its last whole TPDO1 statusword shows (so it reports
OPERATION ENABLED only if the drive said so); every EMCY of a fault class
reaches the event sink as ``disable_now``; after the garbage the driver still
reads the drive's own TPDO1 and a real SDO upload.
"""

from __future__ import annotations

import struct
import uuid

from hypothesis import given, strategies as st

from hicdev.devices import DeviceError
from hicdev.drivers.canopen import SdoClient, SdoError, emcy_is_warning
from hicdev.drivers.cia401 import Cia401IoModule
from hicdev.drivers.cia402 import CiA402Drive, state_of
from hicdev.drivers.cia406 import Cia406Encoder
from hicdev.emulators.cia401 import IoModule
from hicdev.emulators.cia406 import EncoderModule
from hicdev.emulators.copley import CopleyDriveNode
from hicdev.emulators.node import EmulatedNode, LockstepHost, NodeGroup
from hicdev.models.cart import CartAxis
from hicdev.wire.bus import open_bus
from hicdev.wire.frames import data_frame
from hicdev.wire.port import CanPort

NODE = 5
SDO_TIMEOUT = 0.002  # s: in lockstep an answer is in the port's queue before send() returns


class Rig:
    """Emulated nodes on a lockstep hub, the controller's port and an endpoint that injects frames."""

    def __init__(self, nodes, period=0.001):
        url = f"virtual:fuzz-{uuid.uuid4().hex[:8]}"
        self.sim = NodeGroup(nodes, period=period)
        self.host = LockstepHost(open_bus(url, lockstep=True), self.sim)
        self.port = CanPort(open_bus(url, lockstep=True), clock=self.sim.time)
        self.inject_bus = open_bus(url, lockstep=True)
        self.events = []
        self.rx: list[tuple[int, bytes]] = []
        self.port.taps.append(lambda t, arb, data, rx: self.rx.append((arb, data)) if rx else None)

    def inject(self, arb: int, data: bytes) -> None:
        self.inject_bus.send(data_frame(arb, data))

    def close(self) -> None:
        self.port.close()
        self.inject_bus.shutdown()
        self.host.close()


class GarbageServer(EmulatedNode):
    """Answers each SDO request on 0x600 + node with the next of ``answers`` (then with nothing)."""

    def __init__(self, answers):
        self.answers = list(answers)

    def accepts(self, arb_id: int) -> bool:
        return arb_id == 0x600 + NODE

    def handle(self, msg) -> None:
        if self.answers:
            self.send(0x580 + NODE, self.answers.pop(0))


sdo_answer = st.one_of(
    st.binary(min_size=0, max_size=8),
    # answers that pass the client's first checks: a plausible command byte echoing 0x1018:01
    st.builds(lambda cmd, tail: bytes((cmd,)) + b"\x18\x10\x01" + tail, st.integers(0, 255), st.binary(min_size=4, max_size=4)),
    st.builds(lambda cmd, tail: bytes((cmd,)) + tail, st.sampled_from([0x00, 0x01, 0x0B, 0x10, 0x11, 0x1F, 0x20, 0x30, 0x41, 0x60, 0x80]),
              st.binary(min_size=7, max_size=7)),
)


@given(answers=st.lists(sdo_answer, max_size=12), action=st.sampled_from(["upload", "download", "read", "segmented"]),
       data=st.binary(min_size=0, max_size=20))
def test_sdo_client_with_a_server_that_answers_garbage_raises_only_sdo_errors(answers, action, data):
    import canopen

    from hicdev.drivers.cia402 import eds_path
    rig = Rig([GarbageServer(answers)])
    try:
        client = SdoClient(rig.port, NODE, timeout=SDO_TIMEOUT, od=_od(eds_path, canopen))
        try:
            if action == "upload":
                got = client.upload(0x1018, 1)
                assert isinstance(got, bytes)
            elif action == "read":
                assert isinstance(client.read(0x1018, 1), int)
            elif action == "download":
                client.download(0x1018, 1, data[:4])
            else:
                client.download(0x1018, 1, data, segmented=True)
        except SdoError as exc:
            assert isinstance(exc, DeviceError) and str(exc).count("\n") == 0
    finally:
        rig.close()


_ODS = {}


def _od(eds_path, canopen):
    if "od" not in _ODS:
        _ODS["od"] = canopen.import_od(eds_path(), NODE)
    return _ODS["od"]


def _up402(events):
    drive = CopleyDriveNode(NODE, CartAxis(8.0, 5.0, 300.0))
    rig = Rig([drive], period=lambda: drive.cycle_period_s)
    drv = CiA402Drive(rig.port, NODE, "x1", events=events.append, sdo_timeout=0.05, state_timeout=0.05)
    drive.power_on()
    drv.find(1.0)
    drv.configure()
    drv.enable()
    rig.port.sync()  # one TPDO1: the driver's state from the wire
    rig.port.poll(0.0)
    drv.read()
    return rig, drive, drv


garbage = st.tuples(
    st.sampled_from([0x000, 0x080 + NODE, 0x180 + NODE, 0x200 + NODE, 0x580 + NODE, 0x700 + NODE]) | st.integers(0, 0x7FF),
    st.binary(min_size=0, max_size=8))
script = st.lists(st.one_of(garbage, st.just("cycle")), min_size=1, max_size=30)


def _last_statusword(rx) -> int | None:
    for arb, data in reversed(rx):
        if arb == 0x180 + NODE and len(data) >= 6:
            return int.from_bytes(data[:2], "little")
    return None


@given(steps=script)
def test_cia402_driver_state_is_always_what_the_last_tpdo_says(steps):
    events = []
    rig, drive, drv = _up402(events)
    try:
        assert drv.enabled
        for step in steps:
            if step == "cycle":
                rig.port.sync()
            else:
                rig.inject(*step)
            rig.port.poll(0.0)
            drv.read()
            drv.check_heartbeat()
            sw = _last_statusword(rig.rx)
            assert drv.state == state_of(sw), (hex(sw), drv.state)
            assert drv.enabled == (sw & 0x6F == 0x27)
        for arb, data in rig.rx:
            if arb == 0x080 + NODE:
                code = int.from_bytes(bytes(data[:2]).ljust(2, b"\0"), "little")
                if code and not emcy_is_warning(code):
                    assert any(e.kind == "emcy" and e.disable_now and e.data.get("code") == code for e in events)
    finally:
        drv.close()
        rig.close()


@given(steps=st.lists(garbage.filter(lambda g: g[0] not in (0x000, 0x180 + NODE, 0x200 + NODE, 0x600 + NODE,
                                                            0x580 + NODE, 0x080)), min_size=1, max_size=20))
def test_cia402_driver_still_reads_the_drive_after_garbage(steps):
    """Garbage on other IDs than the drive's own: the next SYNC's TPDO1 is read as the drive sent it."""
    events = []
    rig, drive, drv = _up402(events)
    try:
        for step in steps:
            rig.inject(*step)
            rig.port.poll(0.0)
            drv.read()
        drive.cart.position = 0.0123
        rig.port.sync()
        rig.port.poll(0.0)
        drv.read()
        assert drv.fresh and abs(drv.position - drive.position) < 1e-6
        drv.sdo.timeout = 0.05
        assert drv.sdo.read(0x1000) & 0xFFFF == 402
    finally:
        drv.close()
        rig.close()


def _up_other(kind, events):
    if kind == "cia406":
        node = EncoderModule(NODE)
        rig = Rig([node])
        drv = Cia406Encoder(rig.port, NODE, "enc", events=events.append, sdo_timeout=0.05)
    else:
        node = IoModule(NODE)
        rig = Rig([node])
        drv = Cia401IoModule(rig.port, NODE, "io", events=events.append, sdo_timeout=0.05)
    node.power_on()
    drv.find(1.0)
    drv.configure()
    return rig, node, drv


@given(kind=st.sampled_from(["cia406", "cia401"]), steps=script)
def test_cia406_and_cia401_drivers_take_garbage_without_raising(kind, steps):
    events = []
    rig, node, drv = _up_other(kind, events)
    try:
        for step in steps:
            if step == "cycle":
                rig.port.sync()
            else:
                rig.inject(*step)
            rig.port.poll(0.0)
            drv.read()
            drv.check_heartbeat()
        assert all(e.message and "\n" not in e.message for e in events)
    finally:
        drv.close()
        rig.close()


@given(frames=st.lists(st.binary(min_size=0, max_size=8), min_size=1, max_size=10))
def test_a_boot_up_among_garbage_heartbeats_is_always_reported(frames):
    """A heartbeat frame whose state byte is 0 (boot-up) after configuration: a disable_now event, every time."""
    events = []
    rig, drive, drv = _up402(events)
    try:
        for f in frames:
            before = len([e for e in events if e.kind == "state"])
            configured = drv._configured
            rig.inject(0x700 + NODE, f)
            rig.port.poll(0.0)
            drv.check_heartbeat()
            if len(f) and f[0] & 0x7F == 0 and configured:
                new = [e for e in events if e.kind == "state"][before:]
                assert new and new[0].disable_now
    finally:
        drv.close()
        rig.close()


def test_a_forged_tpdo_is_what_the_driver_reports():
    """The state property above can fail: a TPDO1 that says switch on disabled is taken as the drive's state."""
    events = []
    rig, drive, drv = _up402(events)
    try:
        rig.inject(0x180 + NODE, struct.pack("<Hl", 0x0040, 0))  # switch on disabled, forged
        rig.port.poll(0.0)
        drv.read()
        assert drv.state == "SWITCH ON DISABLED" and not drv.enabled
    finally:
        drv.close()
        rig.close()
