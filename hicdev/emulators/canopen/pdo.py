"""PDO engine of an emulated slave (CiA 301): 0x14xx/0x16xx RPDOs, 0x18xx/0x1Axx TPDOs.

Mappings change by the CiA 301 procedure only: disable the PDO (COB-ID bit
31), set sub0 = 0, write the entries, set sub0 = n, enable. Transmission
types 0..240 are synchronous (an RPDO applies at the next SYNC; a TPDO goes
every n-th SYNC, 0 = on change at SYNC); 254/255 are event-driven (an RPDO
applies at once; a TPDO goes every event timer period, sub 5, in ms).

A TPDO's values come from the node's attributes (its ``_LIVE`` map) through
one attrgetter; an RPDO's values go to setters the node chooses
(``node._pdo_setter``). Both are built once per mapping change, not per frame.
"""

from __future__ import annotations

import math
import struct
from operator import attrgetter

from hicdev.emulators.canopen.store import (ABORT_DEVICE_STATE, ABORT_INCOMPATIBLE, ABORT_NO_OBJECT,
                                            ABORT_NOT_MAPPABLE, ABORT_PDO_LENGTH, ABORT_RANGE, ABORT_TOO_HIGH,
                                            Abort, Obj, ObjectStore)

PDO_INVALID = 0x80000000  # COB-ID bit 31: the PDO does not exist


class Rpdo:
    __slots__ = ("cob", "size", "unpack", "setters", "synchronous", "pending")

    def __init__(self, cob, size, unpack, setters, synchronous):
        self.cob, self.size, self.unpack, self.setters = cob, size, unpack, setters
        self.synchronous = synchronous
        self.pending: bytes | None = None


class Tpdo:
    __slots__ = ("cob", "pack", "values", "every", "count", "last", "event_ms", "next_event")

    def __init__(self, cob, pack, values, every, event_ms):
        self.cob, self.pack, self.values, self.every = cob, pack, values, every
        self.count = 0
        self.last: bytes | None = None
        self.event_ms = event_ms
        self.next_event = 0.0


class PdoEngine:
    """The PDOs the EDS of ``node`` defines; ``node._rebuild_pdos()`` is called on every mapping change."""

    def __init__(self, store: ObjectStore, node):
        self.store, self.node = store, node
        self.cob_cache: dict[int, int] = {}
        self.rpdos: list[Rpdo] = []
        self.sync_tpdos: list[Tpdo] = []
        self.event_tpdos: list[Tpdo] = []
        for index, sub in store.objects:
            if 0x1400 <= index < 0x1600 or 0x1800 <= index < 0x1A00:
                store.hooks[(index, sub)] = self._comm_hook(index, sub)
            elif 0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00:
                store.hooks[(index, sub)] = self._map_hook(index, sub)

    # ------------------------------------------------------------------ parameter writes
    def _comm_hook(self, index: int, sub: int):
        def hook(value) -> None:
            if sub == 1:
                old = self.cob_cache.get(index, PDO_INVALID)  # the COB-ID before this write
                if value & 0x20000000:
                    raise Abort(ABORT_RANGE)  # no 29-bit PDOs
                if not old & PDO_INVALID and not value & PDO_INVALID and (old ^ value) & 0x7FF:
                    raise Abort(ABORT_RANGE)  # a valid PDO's COB-ID changes only while disabled
            elif sub == 2 and not (value <= 240 or value in (254, 255)):
                raise Abort(ABORT_RANGE)
            self.node._rebuild_pdos()

        return hook

    def _map_hook(self, index: int, sub: int):
        tx = index >= 0x1A00
        comm = index - 0x200
        value_of = self.store.value

        def hook(value) -> None:
            if not self.cob_cache.get(comm, PDO_INVALID) & PDO_INVALID:
                raise Abort(ABORT_DEVICE_STATE)  # disable the PDO (COB-ID bit 31) first
            if sub == 0:
                if (index, value) not in self.store:
                    raise Abort(ABORT_TOO_HIGH)
                bits = sum(self._check_entry(value_of(index, k), tx) for k in range(1, value + 1))
                if bits > 64:
                    raise Abort(ABORT_PDO_LENGTH)
                self.node._rebuild_pdos()
            else:
                if value_of(index, 0) != 0:
                    raise Abort(ABORT_DEVICE_STATE)  # set sub0 = 0 before changing entries
                self._check_entry(value, tx)

        return hook

    def _check_entry(self, entry: int, tx: bool) -> int:
        obj = self.store.objects.get((entry >> 16, (entry >> 8) & 0xFF))
        if obj is None:
            raise Abort(ABORT_NO_OBJECT)
        if not obj.mappable or not (obj.readable if tx else obj.writable):
            raise Abort(ABORT_NOT_MAPPABLE)
        if obj.size is None or entry & 0xFF != obj.size * 8:
            raise Abort(ABORT_INCOMPATIBLE)
        return entry & 0xFF

    # ------------------------------------------------------------------ encoders
    def _mapped(self, map_index: int) -> list[Obj]:
        value_of = self.store.value
        out = []
        for k in range(1, value_of(map_index, 0) + 1):
            e = value_of(map_index, k)
            out.append(self.store.objects[(e >> 16, (e >> 8) & 0xFF)])
        return out

    def rebuild(self, now: float) -> None:
        """The PDOs from the communication and mapping parameters as they stand."""
        store, node = self.store, self.node
        indices, value_of = store.indices, store.value
        self.cob_cache = {}
        rpdos, sync_t, event_t = [], [], []
        for n in range(512):
            rc, tc = 0x1400 + n, 0x1800 + n
            if rc not in indices and tc not in indices:
                break
            if rc in indices:
                cob = value_of(rc, 1)
                self.cob_cache[rc] = cob
                if not cob & PDO_INVALID:
                    objs = self._mapped(0x1600 + n)
                    fmt = struct.Struct("<" + "".join(o.codec.format.lstrip("<") for o in objs))
                    setters = [node._pdo_setter(o) for o in objs]
                    rpdos.append(Rpdo(cob & 0x7FF, fmt.size, fmt.unpack_from, setters, value_of(rc, 2) <= 240))
            if tc in indices:
                cob = value_of(tc, 1)
                self.cob_cache[tc] = cob
                if not cob & PDO_INVALID:
                    objs = self._mapped(0x1A00 + n)
                    fmt = struct.Struct("<" + "".join(o.codec.format.lstrip("<") for o in objs))
                    attrs = [store.live[(o.index, o.sub)] for o in objs]
                    if len(attrs) == 1:
                        one = attrgetter(attrs[0])
                        values = (lambda s, one=one: (one(s),))
                    elif attrs:
                        values = attrgetter(*attrs)
                    else:
                        values = (lambda s: ())
                    ttype = value_of(tc, 2)
                    event_ms = value_of(tc, 5) if (tc, 5) in store else 0
                    tp = Tpdo(cob & 0x7FF, fmt.pack, values, ttype, event_ms)
                    (sync_t if ttype <= 240 else event_t).append(tp)
        self.rpdos, self.sync_tpdos, self.event_tpdos = rpdos, sync_t, event_t
        for tp in event_t:
            tp.next_event = now + tp.event_ms * 1e-3 if tp.event_ms else math.inf

    # ------------------------------------------------------------------ cycle
    def publish_events(self, now: float) -> None:
        """Send the event-driven TPDOs whose event timer has run out."""
        node = self.node
        for tp in self.event_tpdos:
            if now >= tp.next_event:
                tp.next_event = now + tp.event_ms * 1e-3
                node.send(tp.cob, tp.pack(*tp.values(node)))
