"""EMCY producer of an emulated slave: error register 0x1001, error history 0x1003, COB-ID 0x1014 (CiA 301).

Two kinds of error set bits of the error register. A device profile's faults
latch (``fault_register``) until the profile resets them. Lasting errors
(:data:`LASTING_ERRORS`, CiA 301 communication and software errors) last
while their cause does: one EMCY when the error starts, EMCY 0x0000 with the
remaining register when it ends (CiA 301 emergency object: error free / error
occurred).
"""

from __future__ import annotations

import struct

from hicdev.emulators.canopen.store import ABORT_RANGE, Abort, ObjectStore

# Error register (0x1001) bits, CiA 301: bit 0 generic (set with any other), bit 4 communication.
ERR_GENERIC, ERR_COMMUNICATION = 0x01, 0x10
# Errors that are no faults. EMCY code -> error register bits: 0x8130 heartbeat/life guard, 0x8210 PDO
# length error (0x81xx, 0x82xx: communication); 0x6320 parameter error (device software, no bit of its own).
LASTING_ERRORS = {0x8130: ERR_GENERIC | ERR_COMMUNICATION, 0x8210: ERR_GENERIC | ERR_COMMUNICATION,
                  0x6320: ERR_GENERIC}
COB_INVALID = 0x80000000  # COB-ID bit 31: the EMCY (or a PDO) does not exist
_HEAD = struct.Struct("<HB")  # error code, error register; then 5 manufacturer-specific bytes


class EmcyProducer:
    """Sends EMCY frames for ``node`` (its send(), its NMT state) and keeps 0x1001/0x1003."""

    def __init__(self, store: ObjectStore, node):
        self.store, self.node = store, node
        self.history = [store.objects[(0x1003, k)] for k in range(1, 255) if (0x1003, k) in store]
        self.cob = COB_INVALID
        self.errors: dict[int, int] = {}  # lasting errors now active -> their register bits
        self.fault_register = 0           # register bits of the profile's latched faults
        self.register = 0                 # 0x1001
        store.hooks[(0x1014, 0)] = self._set_cob
        store.hooks[(0x1003, 0)] = self._clear_history

    def reset_application(self) -> None:
        self.errors = {}
        self.fault_register = 0
        self.register = 0

    def reset_communication(self) -> None:
        self.errors.clear()  # communication errors start over with communication
        self.update_register()

    def apply_comm(self) -> None:
        self.cob = self.store.value(0x1014) if (0x1014, 0) in self.store else COB_INVALID

    def update_register(self) -> None:
        reg = self.fault_register
        for bits in self.errors.values():
            reg |= bits
        self.register = reg

    def raise_error(self, code: int) -> None:
        """A lasting error starts: its error register bits, one EMCY (none again while it lasts)."""
        if code in self.errors:
            return
        self.errors[code] = LASTING_ERRORS[code]
        self.update_register()
        self.send(code)

    def clear_error(self, code: int) -> None:
        """A lasting error ends: EMCY 0x0000 with the error register that remains."""
        if self.errors.pop(code, None) is None:
            return
        self.update_register()
        self.send(0x0000)

    def send(self, code: int) -> None:
        """Send an EMCY on 0x1014's COB-ID (none while its bit 31 is set, or outside pre-op/operational)."""
        if code:
            self._log(code)
        cob = self.cob
        node = self.node
        if node.powered and node.nmt_state in (0x7F, 0x05) and not cob & COB_INVALID:
            node.send(cob & 0x7FF, _HEAD.pack(code, self.register) + node._emcy_manufacturer())

    def _log(self, code: int) -> None:
        """0x1003 pre-defined error field: newest at sub 1, the count in sub 0 (CiA 301)."""
        history = self.history
        if not history:
            return
        for k in range(len(history) - 1, 0, -1):
            history[k].value = history[k - 1].value
        history[0].value = code  # bits 16-31, manufacturer-specific information: none
        count = self.store.objects[(0x1003, 0)]
        count.value = min(count.value + 1, len(history))

    def _clear_history(self, value) -> None:
        if value != 0:
            raise Abort(ABORT_RANGE)  # CiA 301: only 0 may be written, and it clears the field
        for obj in self.history:
            obj.value = 0

    def _set_cob(self, value) -> None:
        if value & 0x60000000:
            raise Abort(ABORT_RANGE)  # no 29-bit EMCY; bit 30 is reserved
        old = self.cob
        if not old & COB_INVALID and not value & COB_INVALID and (old ^ value) & 0x7FF:
            raise Abort(ABORT_RANGE)  # CiA 301: the CAN-ID changes only while the EMCY is invalid
        self.cob = value
