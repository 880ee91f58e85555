"""Fuzzing the emulated CANopen slaves: frames no one chose, on every COB-ID they listen to.

The slaves (the Copley CiA 402 drive, the CiA 406 encoder module, the CiA 401
I/O module) take SDO requests, NMT commands, RPDOs and heartbeats from the
wire. Properties: no exception escapes ``handle``/``tick``/the SYNC cycle;
every SDO request is answered by at most one 8-byte response; a drive given
garbage never reaches OPERATION ENABLED unless it was sent an enable-operation
controlword with Copley desired state 30; after the garbage the node still
answers a plain SDO upload of its device type (0x1000) correctly.

Example counts come from the hypothesis profile in tests/conftest.py.
"""

from __future__ import annotations

import struct

import can
from hypothesis import HealthCheck, assume, given, settings, strategies as st

from hicdev.emulators.cia401 import IoModule
from hicdev.emulators.cia406 import EncoderModule
from hicdev.emulators.copley import CopleyDriveNode
from hicdev.models.cart import CartAxis

NODE = 5
SLOW = settings(suppress_health_check=[HealthCheck.too_slow])


class Wire:
    """One emulated slave, attached to a list of the frames it sends."""

    def __init__(self, node):
        self.node = node
        self.sent: list[tuple[int, bytes]] = []
        node.attach(lambda arb, data=b"": self.sent.append((arb, bytes(data))))
        self.t = 0.0

    def reset(self) -> None:
        """Power on again: every object from the EDS defaults, as a fresh node."""
        self.node.power_off()
        self.node.power_on()
        self.sent.clear()

    def frame(self, arb: int, data: bytes) -> None:
        self.node.handle(can.Message(arbitration_id=arb, data=data, is_extended_id=False))

    def sync(self, dt: float = 0.001) -> None:
        n = self.node
        n.sync_latch()
        n.advance(dt)
        self.t += dt
        n.tick(self.t)
        n.sync_publish()

    def upload(self, index: int, sub: int = 0) -> bytes:
        """One expedited SDO upload, as a client sends it; the response's data bytes."""
        self.sent.clear()
        self.frame(0x600 + NODE, struct.pack("<BHBL", 0x40, index, sub, 0))
        answers = [d for arb, d in self.sent if arb == 0x580 + NODE]
        assert len(answers) == 1, answers
        return answers[0]

    def download(self, index: int, sub: int, value: int, size: int) -> bytes:
        self.sent.clear()
        cmd = 0x23 | (4 - size) << 2
        self.frame(0x600 + NODE, struct.pack("<BHB", cmd, index, sub) + value.to_bytes(size, "little", signed=value < 0)
                   + bytes(4 - size))
        answers = [d for arb, d in self.sent if arb == 0x580 + NODE]
        assert len(answers) == 1, answers
        return answers[0]


def _drive():
    return CopleyDriveNode(NODE, CartAxis(8.0, 5.0, 300.0))


SLAVES = {"copley": _drive, "cia406": lambda: EncoderModule(NODE), "cia401": lambda: IoModule(NODE)}
_wires: dict[str, Wire] = {}


def wire_of(kind: str) -> Wire:
    """One node per kind for the whole module (building one parses its EDS); reset per example."""
    if kind not in _wires:
        _wires[kind] = Wire(SLAVES[kind]())
    w = _wires[kind]
    w.reset()
    return w


def device_type_ok(w: Wire) -> None:
    """Valid after the garbage: the node answers a plain upload of 0x1000 with its EDS default."""
    w.frame(0x000, b"\x80\x00")  # NMT pre-operational (a STOPPED node answers no SDO)
    w.node.sdo.reset()  # a segmented transfer the garbage left open ends with the next initiate anyway
    resp = w.upload(0x1000)
    assert resp[0] & 0xE0 == 0x40 and resp[1:4] == b"\x00\x10\x00", resp.hex()
    assert int.from_bytes(resp[4:8], "little") == w.node.od.objects[(0x1000, 0)].default


# COB-IDs a slave listens on (NMT, SDO request, its RPDOs, a consumer heartbeat), and some it does not.
cob_ids = st.sampled_from([0x000, 0x080, 0x200 + NODE, 0x300 + NODE, 0x600 + NODE, 0x700 + 1, 0x7E5]) | st.integers(0, 0x7FF)
payloads = st.binary(min_size=0, max_size=8)
# SDO requests with a real command byte and an index of the node's own, so the server's paths are reached.
sdo_requests = st.builds(
    lambda cmd, index, sub, data: struct.pack("<BHB", cmd, index, sub) + data,
    st.integers(0, 255),
    st.sampled_from([0x1000, 0x1001, 0x1003, 0x1006, 0x1008, 0x1014, 0x1016, 0x1017, 0x1029, 0x1400, 0x1600,
                     0x1800, 0x1A00, 0x2300, 0x6000, 0x6040, 0x6060, 0x607A, 0x6200, 0x6411]) | st.integers(0, 0xFFFF),
    st.integers(0, 8),
    st.binary(min_size=0, max_size=4),
)
frames = st.one_of(
    st.tuples(cob_ids, payloads),
    st.tuples(st.just(0x600 + NODE), sdo_requests),
    st.tuples(st.just(0x000), st.tuples(st.sampled_from([1, 2, 0x80, 0x81, 0x82, 0, 0xFF]),
                                       st.sampled_from([0, NODE, 1])).map(bytes)),
)
events = st.lists(st.one_of(frames, st.just("sync")), max_size=40)


def _apply(w: Wire, evts) -> None:
    for e in evts:
        if e == "sync":
            w.sync()
        else:
            w.frame(*e)


@SLOW
@given(kind=st.sampled_from(sorted(SLAVES)), evts=events)
def test_no_exception_escapes_and_the_node_still_answers(kind, evts):
    w = wire_of(kind)
    _apply(w, evts)
    assert all(len(d) <= 8 and 0 <= arb <= 0x7FF for arb, d in w.sent)
    device_type_ok(w)


@SLOW
@given(kind=st.sampled_from(sorted(SLAVES)), req=sdo_requests)
def test_every_sdo_request_gets_at_most_one_well_formed_answer(kind, req):
    w = wire_of(kind)
    w.sent.clear()
    w.frame(0x600 + NODE, req)
    answers = [d for arb, d in w.sent if arb == 0x580 + NODE]
    assert len(answers) <= 1
    for a in answers:
        assert len(a) == 8
        if a[0] == 0x80:  # an abort names a CiA 301 abort code, not 0
            assert int.from_bytes(a[4:8], "little") != 0


def _is_enable_path(arb: int, data: bytes) -> bool:
    """Frames that may legitimately move a drive towards operation enabled: RPDO1 and SDO writes of 0x6040/0x2300."""
    if arb == 0x200 + NODE:
        return True
    if arb == 0x600 + NODE and len(data) >= 3:
        return (data[1] | data[2] << 8) in (0x6040, 0x2300, 0x1400, 0x1600)
    return False


def _ready_drive() -> Wire:
    """A drive as the driver leaves it before enable(): desired state 30, CSP, NMT operational, RPDO1 mapped."""
    w = wire_of("copley")
    for index, sub, value, size in ((0x2300, 0, 30, 2), (0x6060, 0, 8, 1)):
        assert w.download(index, sub, value, size)[0] == 0x60
    w.frame(0x000, bytes((0x01, NODE)))
    return w


@SLOW
@given(evts=events)
def test_garbage_never_enables_a_drive(evts):
    """No frame that is not RPDO1 or an SDO write of the controlword (or its gates) enables the drive."""
    w = _ready_drive()
    for e in evts:
        if e != "sync":
            assume(not _is_enable_path(*e))
    for e in evts:
        if e == "sync":
            w.sync()
        else:
            w.frame(*e)
        assert w.node.state != "OPERATION ENABLED"
        assert w.node.statusword & 0x6F != 0x27


@SLOW
@given(cws=st.lists(st.integers(0, 0xFFFF), max_size=30), desired=st.sampled_from([0, 30, 31]))
def test_drive_enables_only_on_an_enable_operation_controlword(cws, desired):
    """Any controlword sequence: OPERATION ENABLED only right after enable operation (0x0F, bit 7 clear)
    in desired state 30, or staying there; the statusword always shows the state the drive is in."""
    w = _ready_drive()
    assert w.download(0x2300, 0, desired, 2)[0] == 0x60
    for cw in cws:
        was = w.node.state
        w.frame(0x200 + NODE, struct.pack("<Hl", cw, 0))
        if w.node.state == "OPERATION ENABLED" and was != "OPERATION ENABLED":
            assert desired == 30 and cw & 0x8F == 0x0F, (hex(cw), was)
        w.sync()
        enabled_bits = w.node.statusword & 0x6F == 0x27
        assert enabled_bits == (w.node.state == "OPERATION ENABLED")
