"""One CANopen node as a driver sees it (CiA 301), shared by the CiA 402, 406 and 401 drivers.

Composes the client pieces of :mod:`hicdev.drivers.canopen` as canopen's
RemoteNode does (profiles such as canopen's BaseNode402 subclass it): the
node's object dictionary from its EDS, an SDO client, the heartbeat and EMCY
consumers with their supervision, NMT, the CiA 301 PDO mapping procedure and
finding the node on the bus. A device driver subclasses :class:`CanopenNode`,
declares every object it touches in ``USES`` and adds its profile.
"""

from __future__ import annotations

from typing import Callable

import canopen

from hicdev.devices import DeviceError, DeviceEvent
from hicdev.drivers.canopen import (NMT_STATE_NAMES, EmcyConsumer, HeartbeatConsumer, SdoClient, emcy_is_warning,
                                    emcy_text, nmt_command)
from hicdev.wire.port import CanPort


class CanopenNode:
    """Node ``node_id`` on a shared :class:`CanPort`, described by the EDS at ``eds``.

    Events (EMCY, heartbeat loss and return, a reboot, leaving operational)
    go to ``events`` as :class:`DeviceEvent` named ``name``. Heartbeat
    supervision starts at :meth:`start` with a timeout of 3 heartbeat periods.
    """

    USES: dict[tuple[int, int], str] = {}  # every object the driver touches: "r", "w" or "rw"
    DEVICE_PROFILE = 0                      # CiA device profile number in 0x1000 bits 0-15
    DEVICE_KIND = "CANopen device"          # what the profile is, for messages

    def __init__(self, port: CanPort, node_id: int, name: str, eds: str, heartbeat_ms: int = 100,
                 events: Callable[[DeviceEvent], None] | None = None, sdo_timeout: float = 0.5,
                 state_timeout: float = 1.0):
        if not 1 <= node_id <= 127:
            raise ValueError(f"{name}: CANopen node id {node_id} is not in 1..127")
        if not 0 <= heartbeat_ms <= 0xFFFF:
            raise ValueError(f"{name}: heartbeat {heartbeat_ms} ms is outside 0..65535 ms")
        self.port = port
        self.node_id = node_id
        self.name = name
        self.heartbeat_ms = int(heartbeat_ms)
        self.state_timeout = state_timeout
        self.events = events
        self.od = canopen.import_od(eds, node_id)
        self.sdo = SdoClient(port, node_id, sdo_timeout, self.od)
        self._hb = HeartbeatConsumer(port, node_id, self._on_heartbeat)
        self._emcy = EmcyConsumer(port, node_id, self._on_emcy, self._on_malformed_emcy)
        self._configured = False
        self._started = False          # NMT operational, as far as we know
        self._seen_operational = False # a heartbeat has confirmed it since
        self._hb_timeout = 0.0         # 0: supervision off
        self._hb_lost = False
        self._pending = False          # a cyclic PDO arrived that read() has not taken yet
        self._fresh = False            # the last read() took a new sample
        self.last_emcy: tuple[int, int, bytes] | None = None

    # ------------------------------------------------------------------ events
    def _emit(self, kind: str, message: str, critical: bool = True, disable_now: bool = False, **data) -> None:
        """Report upward; ``disable_now`` for a device that cannot be trusted to stop, or is gone."""
        if self.events is not None:
            self.events(DeviceEvent(self.name, kind, message, self.port.now(), data, critical, disable_now))

    def _on_heartbeat(self, state: int, now: float) -> None:
        if self._hb_lost:
            self._hb_lost = False
            self._emit("heartbeat", f"heartbeat of node {self.node_id} is back ({NMT_STATE_NAMES.get(state)})",
                       critical=False)
        if state == 0x00:
            if self._configured:
                self._emit("state", f"node {self.node_id} booted again: its configuration is lost",
                           disable_now=True, node=self.node_id)
            self._configured = self._started = self._seen_operational = False
        elif state == 0x05:
            self._seen_operational = self._started
        elif self._seen_operational:  # not a heartbeat still in flight from before our NMT start
            self._started = self._seen_operational = False
            self._emit("state", f"node {self.node_id} left NMT operational "
                                f"({NMT_STATE_NAMES.get(state, hex(state))})", disable_now=True, node=self.node_id)

    def _on_emcy(self, code: int, reg: int, manuf: bytes) -> None:
        self.last_emcy = (code, reg, manuf)
        if code == 0:
            self._emit("emcy", "EMCY 0x0000: error reset", critical=False, code=0, register=reg)
        else:
            warning = emcy_is_warning(code)
            self._emit("emcy", f"EMCY 0x{code:04X} ({self.emcy_text(code)}), error register 0x{reg:02X}"
                       + (" (a warning: the drive can still brake)" if warning else ""),
                       disable_now=not warning, code=code, register=reg, manufacturer=manuf.hex())

    def _on_malformed_emcy(self, data: bytes) -> None:
        # a truncated error message from the device: when in doubt, the safe state
        code = int.from_bytes(data[:2].ljust(2, b"\0"), "little")
        self._emit("emcy", f"malformed EMCY from node {self.node_id}: {len(data)} bytes ({data.hex() or 'empty'}), "
                   "CiA 301 gives it 8; taken as an error", disable_now=True, code=code, malformed=True,
                   length=len(data))

    def emcy_text(self, code: int) -> str:
        """Meaning of an EMCY code (a profile adds its own codes)."""
        return emcy_text(code)

    # ------------------------------------------------------------------ bring-up
    def find(self, timeout: float = 2.0) -> None:
        """Find the node whether it booted before or after now: boot-up or heartbeat, else reset communication."""
        port = self.port
        port.poll(0.0)
        deadline = port.wall() + timeout
        if not self._hb.frames:
            seen = lambda: self._hb.frames > 0  # noqa: E731
            if not port.wait_until(seen, min(0.05, timeout / 4)):
                while not self._hb.frames:
                    left = deadline - port.wall()
                    if left <= 0:
                        raise DeviceError(f"{self.name}: no CANopen node {self.node_id} on the bus: no boot-up or "
                                          f"heartbeat within {timeout:g} s, also after NMT reset communication")
                    nmt_command(port, "reset communication", self.node_id)
                    port.wait_until(seen, min(0.2, left))
        if self._hb.state == 0x04:  # NMT stopped answers no SDO
            nmt_command(port, "pre-operational", self.node_id)
        device_type = self._read(0x1000)
        if device_type & 0xFFFF != self.DEVICE_PROFILE:
            raise DeviceError(f"{self.name}: node {self.node_id} has device type 0x{device_type:08X}, "
                              f"not a {self.DEVICE_KIND} (profile {device_type & 0xFFFF})")

    def pre_operational(self) -> None:
        """NMT pre-operational (configuration by SDO; no PDOs)."""
        nmt_command(self.port, "pre-operational", self.node_id)
        self._started = self._seen_operational = False

    def start(self) -> None:
        """NMT start; heartbeat supervision (3 periods) starts now."""
        nmt_command(self.port, "start", self.node_id)
        self._started = self._configured = True
        self._hb_timeout = 3e-3 * self.heartbeat_ms
        self._hb.last_time = self.port.now()  # supervision starts now, with the period just set
        self._hb_lost = False

    def _map_pdo(self, comm: int, mapping: int, cob: int, ttype: int, entries: tuple[int, ...]) -> None:
        """The CiA 301 procedure: disable, clear, write entries, set count, enable; then read back."""
        self._write(comm, 1, 0x80000000 | cob)
        self._write(mapping, 0, 0)
        for k, entry in enumerate(entries, 1):
            self._write(mapping, k, entry)
        self._write(mapping, 0, len(entries))
        self._write(comm, 2, ttype)
        self._write(comm, 1, cob)
        got = tuple(self._read(mapping, k) for k in range(1, self._read(mapping, 0) + 1))
        if got != entries:
            raise DeviceError(f"{self.name}: PDO map 0x{mapping:04X} reads back "
                              f"{[hex(e) for e in got]}, wrote {[hex(e) for e in entries]}")

    # ------------------------------------------------------------------ SDO helpers
    def _check_use(self, index: int, sub: int, how: str) -> None:
        mode = self.USES.get((index, sub))
        if mode is None or how not in mode:
            raise DeviceError(f"{self.name}: driver bug: 0x{index:04X}:{sub:02X} used for {how!r} "
                              f"but not declared in {type(self).__name__}.USES")

    def _read(self, index: int, sub: int = 0):
        self._check_use(index, sub, "r")
        return self.sdo.read(index, sub)

    def _write(self, index: int, sub: int, value) -> None:
        self._check_use(index, sub, "w")
        self.sdo.write(index, sub, value)

    def _wait_for(self, done: Callable[[], bool], what: str) -> None:
        deadline = self.port.wall() + self.state_timeout
        while not done():
            if self.port.wall() > deadline:
                raise DeviceError(f"{self.name}: timed out after {self.state_timeout:g} s waiting for {what}")
            self.port.poll(0.002)

    # ------------------------------------------------------------------ heartbeat supervision
    def check_heartbeat(self) -> bool:
        """True if the node's heartbeat is alive (or not supervised); reports a loss once."""
        self.port.poll(0.0)
        if not self._hb_timeout:
            return True
        if not self._hb_lost:
            self._check_silence()
        return not self._hb_lost

    def _check_silence(self) -> None:
        silent = self.port.now() - self._hb.last_time
        if silent > self._hb_timeout:
            self._heartbeat_lost()
        elif silent < 0.0:  # the port's clock got a new time base (the loop started)
            self._hb.last_time = self.port.now()

    def _heartbeat_lost(self) -> None:
        self._hb_lost = True
        silent = self.port.now() - self._hb.last_time
        self._emit("heartbeat_lost", f"no heartbeat from node {self.node_id} for {silent * 1e3:.0f} ms "
                                     f"(period {self.heartbeat_ms} ms)", disable_now=True, silent_s=silent)

    @property
    def started(self) -> bool:
        """NMT operational, as far as this driver knows."""
        return self._started

    @property
    def fresh(self) -> bool:
        """The last :meth:`read` took a new sample."""
        return self._fresh

    @property
    def pending(self) -> bool:
        """A sample arrived that :meth:`read` has not taken yet (the loop waits for it after SYNC)."""
        return self._pending

    @property
    def heartbeat_alive(self) -> bool:
        return not self._hb_lost

    @property
    def nmt_state(self) -> str:
        return NMT_STATE_NAMES.get(self._hb.state, "UNKNOWN") if self._hb.state is not None else "UNKNOWN"

    def _release(self) -> None:
        """Let go of the port's subscriptions of the CiA 301 services."""
        self._hb.close()
        self._emcy.close()
        self.sdo.close()
