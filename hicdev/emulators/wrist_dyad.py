"""The emulated dual wrist rig (thesis 5.4.1): two handles' nodes on one bus, one simulation clock.

Each handle (:class:`~hicdev.emulators.wrist_handle.WristHandleSim`) is its
own I/O module, encoder counter and hardware; the two share nothing but the
bus and the clock (the coupling between them is the controller's, on the
wire). Every SYNC both advance one period, then both publish.
"""

from __future__ import annotations

from hicdev.emulators.node import NodeGroup
from hicdev.emulators.wrist_handle import WristHandleSim


class WristDyadSim(NodeGroup):
    """Handles ``h1``, ``h2`` (:attr:`handles`) stepped together on SYNC."""

    def __init__(self, handles: list[WristHandleSim], period: float = 0.001):
        self.handles = list(handles)
        super().__init__([n for h in self.handles for n in h.nodes], period)

    def power_on(self) -> None:
        for h in self.handles:
            h.power_on()

    def advance(self, dt: float) -> None:
        t = self.t
        for h in self.handles:
            h.t = t  # the participant's time is the rig's
            h.advance(dt)
