"""Faults on the wire on purpose: a bus wrapper that drops, delays, corrupts and silences frames.

:class:`FaultyBus` sits where an emulator host opens its bus (hicdev/rig.py
``EmulatedRig``), so the same fault plan works with the lockstep hub, with
python-can's virtual bus and a host thread, or any other python-can bus the
emulators serve. It is the device side of the wire: frames the emulated
devices send toward the controller pass through :meth:`send`, frames toward
the devices through the handler (lockstep) or :meth:`recv` (threaded).

A fault is a :class:`BusFault`: a kind, the device whose frames it hits (by
CANopen node number: ``arb_id & 0x7F``; None for every frame), a start time
on the emulators' clock (simulated time, which SYNC advances in both hosts)
and either a number of frames or a duration. Device-level faults (a drive
that reboots or faults, the JR3 stalled or saturated) are the emulators' own
business: hicdev/emulators/faults.py.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import Callable

import can

from hicdev.wire.frames import data_frame

# kind -> what it does to a matching frame
BUS_KINDS = {
    "drop": "the frame is lost",
    "delay": "the frame arrives delay_ms later",
    "corrupt_length": "the frame arrives one byte short",
    "corrupt_bytes": "the frame arrives with every payload bit inverted",
    "error_frames": "count CAN error frames are put on the wire",
    "bus_off": "nothing crosses the wire either way for duration_s (an error frame flags bus-off first)",
}
FRAME_CLASSES = ("any", "pdo", "heartbeat", "emcy", "sdo")
DIRECTIONS = ("to_controller", "to_device")
SYNC_ID = 0x080
CAN_ERR_BUSOFF = 0x00000040  # linux/can/error.h: the class bit of a bus-off error frame
CAN_ERR_PROT = 0x00000008    # a protocol violation (form/stuff error)


def frame_class(arb_id: int) -> str:
    """The CiA 301 function of a frame ID (predefined connection set)."""
    fc = arb_id >> 7
    if fc == 0xE:
        return "heartbeat"
    if fc == 0x1 and arb_id & 0x7F:
        return "emcy"
    if 0x3 <= fc <= 0xA:
        return "pdo"
    if fc in (0xB, 0xC):
        return "sdo"
    return "other"


@dataclass
class BusFault:
    kind: str
    at_s: float
    node: int | None = None        # CANopen node number the frames belong to; None: every frame
    count: int = 1                 # frames hit (when duration_s is 0)
    duration_s: float = 0.0        # > 0: every matching frame in [at_s, at_s + duration_s)
    delay_ms: float = 0.0
    frames: str = "any"            # one of FRAME_CLASSES
    direction: str = "to_controller"
    hit: int = 0                   # frames hit so far
    started: bool = False

    def __post_init__(self):
        if self.kind not in BUS_KINDS:
            raise ValueError(f"bus fault kind {self.kind!r}: expected one of {', '.join(BUS_KINDS)}")
        if self.frames not in FRAME_CLASSES:
            raise ValueError(f"bus fault frames {self.frames!r}: expected one of {', '.join(FRAME_CLASSES)}")
        if self.direction not in DIRECTIONS:
            raise ValueError(f"bus fault direction {self.direction!r}: expected one of {', '.join(DIRECTIONS)}")
        if self.kind == "bus_off" and not self.duration_s > 0:
            raise ValueError("bus fault bus_off needs duration_s > 0")

    def active(self, now: float) -> bool:
        if now < self.at_s:
            return False
        if self.duration_s > 0:
            return now < self.at_s + self.duration_s
        return self.hit < self.count

    def matches(self, arb_id: int) -> bool:
        if self.node is not None and arb_id & 0x7F != self.node:
            return False
        return self.frames == "any" or frame_class(arb_id) == self.frames


def error_frame(class_bits: int) -> can.Message:
    return can.Message(arbitration_id=class_bits, is_error_frame=True, is_extended_id=False, dlc=8,
                       data=bytes(8))


class FaultyBus:
    """A python-can bus (any) with :class:`BusFault` s applied to what crosses it at the device side.

    ``clock()`` is the emulators' time (s). Delayed frames go out on the first
    frame that crosses the wrapper after they are due (the emulators send
    every cycle, so within a period). ``log`` keeps (time, kind, arb_id) of
    every frame hit, for whoever checks what the controller made of it.

    The emulators' clock only moves on SYNC, so a SYNC the wrapper swallows
    (bus-off) counts ``period`` s here: a bus-off ends after its duration of
    the controller's cycles, not never.
    """

    def __init__(self, bus, faults: list[BusFault], clock: Callable[[], float], period: float = 0.001):
        self.bus = bus
        self.faults = list(faults)
        self._clock = clock
        self.period = period
        self._swallowed = 0.0  # s of SYNCs that never reached the emulators
        self.log: list[tuple[float, str, int]] = []
        self._delayed: collections.deque[tuple[float, can.Message]] = collections.deque()
        self._handler: Callable[[can.Message], None] | None = None
        self.channel_info = getattr(bus, "channel_info", "")

    # The wrapped bus's shortcuts past recv/send would skip the faults: the emulator host and the
    # port see none here and take the ordinary path (hicdev/emulators/node.py, hicdev/wire/port.py).
    read_nowait = None
    cork = None
    uncork = None

    def __getattr__(self, name):  # anything else (channel, state, ...) is the wrapped bus's
        return getattr(self.bus, name)

    def clock(self) -> float:
        return self._clock() + self._swallowed

    # -- the fault logic ------------------------------------------------
    def _start(self, f: BusFault, now: float) -> None:
        f.started = True
        if f.kind == "error_frames":
            for _ in range(f.count):
                self.bus.send(error_frame(CAN_ERR_PROT))
            f.hit = f.count
            self.log.append((now, "error_frames", -1))
        elif f.kind == "bus_off":
            self.bus.send(error_frame(CAN_ERR_BUSOFF))
            self.log.append((now, "bus_off", -1))

    def _release(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            self.bus.send(self._delayed.popleft()[1])

    def _apply(self, msg: can.Message, direction: str) -> can.Message | None:
        """The frame as it arrives, or None if it does not (a delayed frame arrives later)."""
        now = self.clock()
        if self._delayed:
            self._release(now)
        for f in self.faults:
            if not f.started and now >= f.at_s:
                self._start(f, now)
        for f in self.faults:
            if f.kind == "error_frames" or not f.active(now):
                continue
            if f.kind == "bus_off":
                self.log.append((now, "bus_off", msg.arbitration_id))
                if direction == "to_device" and msg.arbitration_id == SYNC_ID:
                    self._swallowed += self.period
                return None
            if f.direction != direction or msg.is_error_frame or not f.matches(msg.arbitration_id):
                continue
            f.hit += 1
            self.log.append((now, f.kind, msg.arbitration_id))
            if f.kind == "drop":
                return None
            if f.kind == "delay":
                self._delayed.append((now + f.delay_ms * 1e-3, msg))
                return None
            data = bytes(msg.data)
            if f.kind == "corrupt_length":
                data = data[:-1] if data else b"\x00"
            else:
                data = bytes(b ^ 0xFF for b in data)
            return data_frame(msg.arbitration_id, data)
        return msg

    # -- the python-can surface the hosts use -----------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        out = self._apply(msg, "to_controller")
        if out is not None:
            self.bus.send(out, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is None:
            if self._delayed:
                self._release(self.clock())
            return None
        return self._apply(msg, "to_device")

    def set_handler(self, handler: Callable[[can.Message], None] | None) -> None:
        """Lockstep hub: frames toward the devices pass here before the host's handler."""
        self._handler = handler
        self.bus.set_handler(None if handler is None else self._on_frame)

    def _on_frame(self, msg: can.Message) -> None:
        out = self._apply(msg, "to_device")
        if out is not None:
            self._handler(out)

    def shutdown(self) -> None:
        self.bus.shutdown()
