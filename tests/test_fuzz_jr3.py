"""Fuzzing the JR3 wire: command, acknowledge and sample decoding, the emulated board, the driver.

Properties: the spec's decoders return a value or raise the ValueError they
document (decode_command never raises: the firmware ignores what it does not
know); the emulated board takes any frame without raising and answers each
command it handles with exactly one acknowledge; after garbage it still
starts streaming on a start-sync command. The driver takes garbage on its
board's IDs without raising from ``read`` (malformed frames are counted), its
values stay finite, a command answered by garbage fails only with
DeviceError, and garbage on other IDs does not change what it reads.
"""

from __future__ import annotations

import math
import uuid

import can
from hypothesis import given, strategies as st

from hicdev.devices import DeviceError
from hicdev.drivers.jr3 import Jr3Sensor
from hicdev.emulators.jr3 import Jr3BoardNode
from hicdev.emulators.node import EmulatedNode, LockstepHost, NodeGroup
from hicdev.specs import jr3 as spec
from hicdev.wire.bus import open_bus
from hicdev.wire.frames import data_frame
from hicdev.wire.port import CanPort

PERIOD = 0.001
firmwares = st.sampled_from(sorted(spec.FIRMWARES))
arb_ids = st.integers(0, 0x7FF)
payloads = st.binary(max_size=8)


@given(fw=firmwares, arb=arb_ids, data=payloads)
def test_decode_command_returns_a_command_or_none(fw, arb, data):
    cmd = spec.decode_command(arb, data, spec.FIRMWARES[fw])
    if cmd is not None:
        assert cmd.name == "sync" or cmd.name in spec.FIRMWARES[fw].command_bases().values()
        assert cmd.cutoff_hz is None or math.isfinite(cmd.cutoff_hz) and cmd.cutoff_hz >= 0


@given(data=payloads)
def test_decode_ack_and_sample_raise_only_value_error(data):
    for decode in (spec.decode_ack, spec.decode_sample):
        try:
            decode(data)
        except ValueError as exc:
            assert "bytes" in str(exc)


def _board_frames(fw: spec.Jr3Firmware, node: int = 1):
    """Frames on the board's own command IDs (any payload), SYNCs, and anything else."""
    ids = [base + node for base in fw.command_bases()] + [spec.SYNC_ID]
    return st.tuples(st.sampled_from(ids) | arb_ids, payloads)


@given(fw=firmwares, data=st.data())
def test_emulated_board_takes_any_frame_and_acknowledges_each_command_once(fw, data):
    firmware = spec.FIRMWARES[fw]
    board = Jr3BoardNode(id_map=firmware)
    sent = []
    board.attach(lambda arb, d=b"": sent.append((arb, bytes(d))))
    board.power_on()
    t = 0.0
    for arb, payload in data.draw(st.lists(_board_frames(firmware), max_size=30)):
        sent.clear()
        handled = board.commands_handled
        if arb == spec.SYNC_ID:
            board.sync_latch()
            board.advance(PERIOD)
            t += PERIOD
            board.tick(t)
            board.sync_publish()
            continue
        board.handle(can.Message(arbitration_id=arb, data=payload, is_extended_id=False))
        acks = [d for a, d in sent if a == firmware.ack + 1]
        assert len(acks) == (board.commands_handled - handled)
        assert all(len(d) in spec.ACK_LENGTHS for d in acks)
    # Valid after the garbage: start sync, then a SYNC gives a forces and a moments frame.
    sent.clear()
    board.handle(can.Message(arbitration_id=firmware.start_sync + 1, data=spec.encode_start_sync(100.0, firmware),
                             is_extended_id=False))
    board.sync_latch()
    board.advance(PERIOD)
    board.tick(t + PERIOD)
    board.sync_publish()
    ids = [a for a, _ in sent]
    assert firmware.forces + 1 in ids and firmware.moments + 1 in ids


class Rig:
    """A JR3 board (or a garbage answerer) on a lockstep hub, the driver's port, and an injecting endpoint."""

    def __init__(self, node, cutoff_hz: float = 100.0, ack_timeout: float = 0.05):
        url = f"virtual:fuzz-{uuid.uuid4().hex[:8]}"
        self.node = node
        self.host = LockstepHost(open_bus(url, lockstep=True), NodeGroup([node], period=PERIOD))
        self.port = CanPort(open_bus(url, lockstep=True))
        self.port.now = lambda: self.port.sync_count * PERIOD
        self.inject_bus = open_bus(url, lockstep=True)
        self.events = []
        self.sensor = Jr3Sensor(self.port, events=self.events.append, ack_timeout=ack_timeout, cutoff_hz=cutoff_hz)

    def inject(self, arb: int, data: bytes) -> None:
        self.inject_bus.send(data_frame(arb, data))

    def close(self) -> None:
        self.sensor.close()
        self.port.close()
        self.inject_bus.shutdown()
        self.host.close()


def _started(cutoff_hz: float = 100.0) -> Rig:
    board = Jr3BoardNode()
    rig = Rig(board, cutoff_hz)
    board.power_on()
    rig.sensor.start(tare=False)
    return rig


own_ids = st.sampled_from([spec.NEW.ack + 1, spec.NEW.forces + 1, spec.NEW.moments + 1, spec.NEW.boot_up + 1])


@given(steps=st.lists(st.one_of(st.tuples(own_ids | arb_ids, payloads), st.just("sync")), min_size=1, max_size=40))
def test_driver_takes_garbage_on_its_ids_without_raising(steps):
    rig = _started()
    try:
        for step in steps:
            if step == "sync":
                rig.port.sync()
            else:
                rig.inject(*step)
            rig.port.poll(0.0)
            rig.sensor.read()
            assert all(math.isfinite(v) for v in rig.sensor.values)
        assert all("\n" not in e.message for e in rig.events)
    finally:
        rig.close()


@given(steps=st.lists(st.tuples(arb_ids.filter(lambda a: a & spec.NODE_MASK != 1 and a != spec.SYNC_ID), payloads),
                      min_size=1, max_size=20))
def test_garbage_for_other_nodes_changes_nothing_the_driver_reads(steps):
    rig = _started(cutoff_hz=0.0)  # unfiltered: each sample is the applied wrench
    try:
        rig.node.applied_wrench = [10.0, -5.0, 2.0, 0.1, -0.2, 0.3]
        for _ in range(3):
            rig.port.sync()
            rig.port.poll(0.0)
            rig.sensor.read()
        before = rig.sensor.values
        for step in steps:
            rig.inject(*step)
            rig.port.poll(0.0)
            rig.sensor.read()
        rig.port.sync()
        rig.port.poll(0.0)
        rig.sensor.read()
        assert rig.sensor.fresh and rig.sensor.malformed_frames == 0
        assert rig.sensor.values == before
    finally:
        rig.close()


class GarbageAcker(EmulatedNode):
    """Answers every frame to node 1 with the next of ``answers`` on the acknowledge ID."""

    def __init__(self, answers):
        self.answers = list(answers)

    def accepts(self, arb_id: int) -> bool:
        return arb_id & spec.NODE_MASK == 1

    def handle(self, msg) -> None:
        if self.answers:
            arb, data = self.answers.pop(0)
            self.send(arb, data)


@given(answers=st.lists(st.tuples(st.sampled_from([spec.NEW.ack + 1, spec.NEW.forces + 1, spec.NEW.moments + 1]),
                                  payloads), max_size=8))
def test_driver_start_against_a_board_that_answers_garbage_raises_only_device_error(answers):
    rig = Rig(GarbageAcker(answers), ack_timeout=0.005)  # lockstep: an answer is queued before send() returns
    try:
        try:
            rig.sensor.start(tare=False)
        except DeviceError as exc:
            assert "\n" not in str(exc)
        else:
            assert rig.sensor.full_scales is not None and all(rig.sensor.full_scales)
    finally:
        rig.close()
