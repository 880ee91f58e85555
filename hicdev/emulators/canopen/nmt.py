"""NMT states and the heartbeat consumer of an emulated slave (CiA 301).

The NMT slave itself (commands, boot-up, the heartbeat producer 0x1017) lives
in :class:`~hicdev.emulators.canopen.slave.CanopenSlave`, because its reset
commands reset the profile as well.
"""

from __future__ import annotations

# NMT states as the heartbeat reports them.
NMT_BOOT, NMT_STOPPED, NMT_OPERATIONAL, NMT_PREOP = 0x00, 0x04, 0x05, 0x7F

# 0x1029 sub 1 (error behaviour, communication error), CiA 301: what the NMT state does on a
# heartbeat consumer timeout. 0: pre-operational (if operational), 1: no change, 2: stopped.
ERROR_BEHAVIOUR_PREOP, ERROR_BEHAVIOUR_NONE, ERROR_BEHAVIOUR_STOPPED = 0, 1, 2


class HeartbeatConsumer:
    """0x1016 sub 1: watch node (bits 16-22)'s heartbeat with a timeout in ms (bits 0-15); 0 = off.

    Monitoring starts with the first heartbeat seen (CiA 301) and stops after a
    timeout until the next one.
    """

    def __init__(self):
        self.node_id = 0
        self.timeout = 0.0   # s; 0: off
        self.last: float | None = None

    def configure(self, value: int) -> None:
        self.node_id = (value >> 16) & 0x7F
        self.timeout = (value & 0xFFFF) * 1e-3 if self.node_id else 0.0
        self.last = None

    @property
    def cob(self) -> int | None:
        """The COB-ID to listen on, None while off."""
        return 0x700 + self.node_id if self.timeout else None

    def seen(self, now: float) -> None:
        self.last = now

    def expired(self, now: float) -> bool:
        """True once when the watched node has been silent longer than the timeout."""
        if self.last is not None and now - self.last > self.timeout:
            self.last = None
            return True
        return False
