"""One emulated CANopen slave (CiA 301): an object store from an EDS and the services on it.

The services are composed as canopen's LocalNode composes its own: the object
store (:mod:`.store`), the SDO server (:mod:`.sdo`), the PDO engine
(:mod:`.pdo`), the EMCY producer (:mod:`.emcy`) and the heartbeat consumer
(:mod:`.nmt`). The node itself is the NMT slave: boot-up, NMT commands, the
heartbeat producer (0x1017), the reaction to a lost heartbeat (0x1029).

A device profile subclasses :class:`CanopenSlave` and fills in:

- ``_LIVE``: each PDO-mappable object -> the attribute that holds its value;
- ``_PDO_DIRECT``: RPDO-mapped objects whose value goes straight to a method
  (no range check, no store update: the hot set-points);
- ``_profile_hooks()``: the objects whose writes the profile acts on;
- ``_on_reset_application()``, ``_on_sync()`` (SYNC latched the RPDOs),
  ``_on_heartbeat_lost()``, ``_on_nmt_state()``, ``_on_power_off()``,
  ``_before_sdo()``, ``_emcy_manufacturer()``.

Hot path (``sync_latch``/``advance``/``sync_publish``): the values a PDO maps
live in attributes; the SDO server reads them lazily through getters, so
nothing keeps a dictionary in step every cycle.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Callable

from hicdev.emulators.canopen.emcy import EmcyProducer
from hicdev.emulators.canopen.nmt import (ERROR_BEHAVIOUR_PREOP, ERROR_BEHAVIOUR_STOPPED, NMT_BOOT,
                                          NMT_OPERATIONAL, NMT_PREOP, NMT_STOPPED, HeartbeatConsumer)
from hicdev.emulators.canopen.pdo import PdoEngine, Rpdo
from hicdev.emulators.canopen.sdo import SdoServer
from hicdev.emulators.canopen.store import ABORT_RANGE, Abort, Obj, ObjectStore
from hicdev.emulators.node import SyncedNode


class CanopenSlave(SyncedNode):
    """The CiA 301 part of an emulated device with node id ``node_id`` and the EDS at ``eds``."""

    _LIVE: dict[tuple[int, int], str] = {}
    _PDO_DIRECT: dict[tuple[int, int], str] = {}

    def __init__(self, node_id: int, eds: str):
        if not 1 <= int(node_id) <= 127:
            raise ValueError(f"CANopen node id must be 1..127, got {node_id!r}")
        self.node_id = int(node_id)
        self.od = ObjectStore(eds, self.node_id, self, self._LIVE)
        self._store = self.od.objects
        self.sdo = SdoServer(self.od, self)
        self.pdo = PdoEngine(self.od, self)
        self.emcy = EmcyProducer(self.od, self)
        self.consumer = HeartbeatConsumer()
        if (0x1001, 0) in self.od and (0x1001, 0) not in self._LIVE:
            self.od.getters[(0x1001, 0)] = lambda: self.emcy.register  # the error register is always live
        hooks = self.od.hooks
        hooks[(0x1006, 0)] = self._set_cycle_period
        hooks[(0x1017, 0)] = self._set_heartbeat
        hooks[(0x1016, 1)] = self._set_consumer
        hooks.update(self._profile_hooks())
        self._powered = False
        self._nmt = NMT_BOOT
        self._now = 0.0
        self._next_hb = math.inf
        self._hb_s = 0.0
        self._period_s = 0.001
        self._rx: dict[int, Callable[[bytes], None]] = {}
        self._reset_application()
        self._apply_comm()

    # ------------------------------------------------------------------ profile interface
    def _profile_hooks(self) -> dict[tuple[int, int], Callable[[object], None]]:
        return {}

    def _on_reset_application(self) -> None:
        """NMT reset node or power on: the profile's state from its defaults."""

    def _on_sync(self) -> None:
        """SYNC: the synchronous RPDOs are applied; latch what the profile takes at SYNC."""

    def _on_heartbeat_lost(self) -> None:
        """The watched heartbeat (0x1016) timed out; the EMCY 0x8130 is out, NMT follows 0x1029 after this."""

    def _on_nmt_state(self, state: int) -> None:
        """The NMT state changed by a command or by the error behaviour."""

    def _on_power_off(self) -> None:
        """Power is gone: the device's outputs are dead."""

    def _before_sdo(self) -> None:
        """An SDO request is about to be served (a profile may refresh live values)."""

    def _emcy_manufacturer(self) -> bytes:
        """The 5 manufacturer-specific bytes of an EMCY frame."""
        return bytes(5)

    # ------------------------------------------------------------------ store access
    def _value(self, index: int, sub: int = 0):
        return self._store[(index, sub)].value

    def read_object(self, obj: Obj) -> bytes:
        """The object's current value as wire bytes (live values through their getters)."""
        return self.od.read(obj)

    def write_object(self, obj: Obj, payload: bytes) -> None:
        """Decode, range-check and apply a value; raises Abort with the CiA 301 code."""
        self.od.write(obj, payload)

    # ------------------------------------------------------------------ power, NMT
    def power_on(self) -> None:
        """Switch the device on: boot-up frame, NMT pre-operational, defaults from the EDS."""
        self._powered = True
        self._reset_application()
        self._reset_communication()

    def power_off(self) -> None:
        """Switch the device off: it answers nothing (heartbeat-loss tests)."""
        self._powered = False
        self._nmt = NMT_BOOT
        self.sdo.reset()
        self._on_power_off()

    @property
    def powered(self) -> bool:
        return self._powered

    @property
    def nmt_state(self) -> int:
        return self._nmt

    @property
    def cycle_period_s(self) -> float:
        """The communication cycle period (0x1006): what the rig uses as its SYNC period."""
        return self._period_s

    @property
    def _error_register(self) -> int:
        return self.emcy.register

    def _reset_application(self) -> None:
        self.od.load_defaults(0x2000, 0xFFFF)
        self.emcy.reset_application()
        self._on_reset_application()

    def _reset_communication(self) -> None:
        self.od.load_defaults(0x1000, 0x1FFF)
        self._apply_comm()
        self.sdo.reset()
        self.emcy.reset_communication()
        self._nmt = NMT_PREOP
        self._set_heartbeat(None)
        if self._powered:
            self.send(0x700 + self.node_id, b"\x00")

    def _apply_comm(self) -> None:
        self.emcy.apply_comm()
        if (0x1006, 0) in self._store:
            self._period_s = self._value(0x1006) * 1e-6
        self._hb_s = self._value(0x1017) * 1e-3 if (0x1017, 0) in self._store else 0.0
        self._set_consumer(self._value(0x1016, 1) if (0x1016, 1) in self._store else 0, rebuild=False)
        self._rebuild_pdos()

    def _set_nmt(self, state: int) -> None:
        if state != self._nmt:
            self._nmt = state
            self._on_nmt_state(state)

    def _on_nmt(self, data: bytes) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        cmd = data[0]
        if cmd == 0x01:
            self._set_nmt(NMT_OPERATIONAL)
        elif cmd == 0x02:
            self._set_nmt(NMT_STOPPED)
            self.sdo.reset()
        elif cmd == 0x80:
            self._set_nmt(NMT_PREOP)
        elif cmd == 0x81:
            self._reset_application()
            self._reset_communication()
        elif cmd == 0x82:
            self._reset_communication()

    # ------------------------------------------------------------------ heartbeat
    def _set_heartbeat(self, _value) -> None:
        self._hb_s = self._value(0x1017) * 1e-3 if (0x1017, 0) in self._store else 0.0
        self._next_hb = self._now + self._hb_s if self._hb_s > 0 else math.inf

    def _set_consumer(self, value, rebuild: bool = True) -> None:
        self.consumer.configure(value)
        if rebuild:
            if not self.consumer.node_id:
                self.emcy.clear_error(0x8130)  # nobody is watched any more
            self._rebuild_rx()

    def _on_consumer_heartbeat(self, data: bytes) -> None:
        self.consumer.seen(self._now)
        if self.emcy.errors:
            self.emcy.clear_error(0x8130)  # the heartbeat is back

    def _consumer_timeout(self) -> None:
        """The watched node went silent (CiA 301 heartbeat event): EMCY, the profile's reaction, 0x1029."""
        self.emcy.raise_error(0x8130)  # life guard / heartbeat error
        self._on_heartbeat_lost()
        behaviour = self._value(0x1029, 1) if (0x1029, 1) in self._store else ERROR_BEHAVIOUR_PREOP
        if behaviour == ERROR_BEHAVIOUR_PREOP and self._nmt == NMT_OPERATIONAL:
            self._set_nmt(NMT_PREOP)
        elif behaviour == ERROR_BEHAVIOUR_STOPPED:
            self._set_nmt(NMT_STOPPED)
            self.sdo.reset()

    def _set_cycle_period(self, value) -> None:
        if not 100 <= value <= 1_000_000:
            raise Abort(ABORT_RANGE)
        self._period_s = value * 1e-6

    # ------------------------------------------------------------------ frames in
    def handle(self, msg) -> None:
        if not self._powered:
            return
        fn = self._rx.get(msg.arbitration_id)
        if fn is not None:
            fn(msg.data)

    def _rebuild_rx(self) -> None:
        rx: dict[int, Callable[[bytes], None]] = {0x000: self._on_nmt, 0x600 + self.node_id: self._on_sdo}
        cob = self.consumer.cob
        if cob is not None:
            rx[cob] = self._on_consumer_heartbeat
        for rp in self.pdo.rpdos:
            rx[rp.cob] = partial(self._on_rpdo, rp)
        self._rx = rx
        self.routes_changed()

    def accepts(self, arb_id: int) -> bool:
        return arb_id in self._rx

    def _on_sdo(self, data: bytes) -> None:
        if self._nmt == NMT_STOPPED:
            return
        self._before_sdo()
        self.sdo.on_request(data, self._now)

    # ------------------------------------------------------------------ PDOs
    @property
    def _sync_tpdos(self):
        return self.pdo.sync_tpdos

    def _rebuild_pdos(self) -> None:
        self.pdo.rebuild(self._now)
        self._rebuild_rx()

    def _on_rpdo(self, rp: Rpdo, data: bytes) -> None:
        if self._nmt != NMT_OPERATIONAL:
            return
        if len(data) < rp.size:
            self.emcy.raise_error(0x8210)  # PDO not processed due to length error
            return
        if self.emcy.errors:
            self.emcy.clear_error(0x8210)  # a PDO of the right length again
        if rp.synchronous:
            rp.pending = bytes(data)
            return
        for setter, value in zip(rp.setters, rp.unpack(data)):
            setter(value)

    def _pdo_setter(self, obj: Obj) -> Callable[[int], None]:
        direct = self._PDO_DIRECT.get((obj.index, obj.sub))
        if direct is not None:
            return getattr(self, direct)  # hot: no wrapper
        emcy = self.emcy

        def setter(value) -> None:
            try:
                self.od.write(obj, obj.encode(value))
            except Abort:  # a PDO has no answer: report it as an EMCY
                emcy.raise_error(0x6320)  # parameter error
                return
            if emcy.errors:
                emcy.clear_error(0x6320)  # a value taken again

        return setter

    # ------------------------------------------------------------------ cycle
    # The three below run every cycle: the PDO loops over the engine's lists are here, not behind
    # another call.
    def sync_latch(self) -> None:
        if not self._powered:
            return
        for rp in self.pdo.rpdos:
            if rp.pending is not None:
                data, rp.pending = rp.pending, None
                for setter, value in zip(rp.setters, rp.unpack(data)):
                    setter(value)
        self._on_sync()

    def sync_publish(self) -> None:
        if not self._powered or self._nmt != NMT_OPERATIONAL:
            return
        send = self.send
        for tp in self.pdo.sync_tpdos:
            if tp.every == 0:  # acyclic synchronous: on change
                data = tp.pack(*tp.values(self))
                if data != tp.last:
                    tp.last = data
                    send(tp.cob, data)
                continue
            tp.count += 1
            if tp.count >= tp.every:
                tp.count = 0
                send(tp.cob, tp.pack(*tp.values(self)))

    def tick(self, now: float) -> None:
        self._now = now
        if not self._powered:
            return
        if self.sdo.xfer is not None:
            self.sdo.tick(now)
        consumer = self.consumer
        last = consumer.last
        if last is not None and now - last > consumer.timeout:  # consumer.expired(now), inlined: every SYNC
            consumer.last = None
            self._consumer_timeout()
        if now >= self._next_hb:
            self.send(0x700 + self.node_id, bytes((self._nmt,)))
            self._next_hb += self._hb_s
            if self._next_hb <= now:
                self._next_hb = now + self._hb_s
        if self.pdo.event_tpdos and self._nmt == NMT_OPERATIONAL:
            self.pdo.publish_events(now)
