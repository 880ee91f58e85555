"""An in-process CAN bus for lockstep runs: frames are delivered on the sender's thread.

python-can's ``virtual`` bus hands every frame to a queue that another thread
drains; in lockstep that costs two thread hand-offs and a deep copy per frame.
A :class:`HubBus` is still a python-can bus (``can.Bus(interface="hicdev-lockstep",
channel="rig")``) carrying ``can.Message`` bytes, but a frame sent on one
endpoint is handed at once to the other endpoints of the same channel: to a
handler function if the endpoint has one (an emulator node), otherwise to the
endpoint's receive queue (a driver's port). No threads, so a run is
deterministic.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Callable

import can

_hubs: dict[object, "Hub"] = {}
_hubs_lock = threading.Lock()


class Hub:
    """The wire of one channel: the endpoints attached to it."""

    def __init__(self, channel: object):
        self.channel = channel
        self.endpoints: list[HubBus] = []
        # Time stamps of sent frames; None leaves them as the sender set them
        # (in lockstep the recording stamps frames with control time anyway).
        self.clock: Callable[[], float] | None = None


    def rewire(self) -> None:
        """Each endpoint's list of receivers (handler or queue), rebuilt when an endpoint or handler changes."""
        for ep in self.endpoints:
            ep._peers = [other._receiver() for other in self.endpoints
                         if other is not ep or ep.receive_own_messages]


def get_hub(channel: object) -> Hub:
    with _hubs_lock:
        hub = _hubs.get(channel)
        if hub is None:
            hub = _hubs[channel] = Hub(channel)
        return hub


class HubBus(can.BusABC):
    """One endpoint on a lockstep hub; a python-can interface plugin."""

    def __init__(self, channel: object = "default", receive_own_messages: bool = False, **kwargs):
        self.channel_info = f"hicdev lockstep hub {channel!r}"
        self.receive_own_messages = receive_own_messages
        self._queue: collections.deque[can.Message] = collections.deque()
        self._handler: Callable[[can.Message], None] | None = None
        self._peers: list[Callable[[can.Message], None]] = []  # how each other endpoint takes a frame
        self.hub = get_hub(channel)
        self.hub.endpoints.append(self)
        super().__init__(channel=channel, **kwargs)
        self.channel = channel
        self.hub.rewire()

    def set_handler(self, handler: Callable[[can.Message], None] | None) -> None:
        """Receive frames by a direct call instead of the queue (emulator nodes)."""
        self._handler = handler
        self.hub.rewire()

    def _receiver(self) -> Callable[[can.Message], None]:
        return self._handler if self._handler is not None else self._queue.append

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        hub = self.hub
        if hub.clock is not None and msg.timestamp == 0.0:
            msg.timestamp = hub.clock()
        msg.channel = self.channel
        # Hand the frame to every other endpoint now (this runs for every frame).
        for receive in self._peers:
            receive(msg)

    def _recv_internal(self, timeout: float | None):
        if self._queue:
            return self._queue.popleft(), False
        if timeout:
            # Nothing can arrive while this thread waits: another thread would
            # have to send. Sleep briefly so a threaded sender still works.
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                time.sleep(min(0.0005, timeout))
                if self._queue:
                    return self._queue.popleft(), False
        return None, False

    def recv_nowait(self) -> can.Message | None:
        """The next queued frame or None; no filtering, no waiting (hot path)."""
        return self._queue.popleft() if self._queue else None

    def shutdown(self) -> None:
        if self in self.hub.endpoints:
            self.hub.endpoints.remove(self)
            self.hub.rewire()
        with _hubs_lock:
            if not self.hub.endpoints and _hubs.get(self.hub.channel) is self.hub:
                del _hubs[self.hub.channel]
        super().shutdown()
