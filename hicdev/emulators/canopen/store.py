"""The object store of an emulated CANopen slave, built from its EDS (canopen.import_od).

Types, access, limits and defaults come from the EDS, so the EDS and the
emulator cannot disagree. Values a PDO maps live in attributes of the node
(its ``_LIVE`` map); the store reads them lazily through getters. Writes are
range-checked and passed to the hook registered for the object, which may
refuse them with an :class:`Abort` (the value is then restored).
"""

from __future__ import annotations

import struct
from operator import attrgetter
from typing import Callable

import canopen
from canopen.objectdictionary import ODArray, ODRecord, ODVariable, datatypes

# SDO abort codes (CiA 301).
ABORT_TOGGLE = 0x05030000
ABORT_TIMEOUT = 0x05040000
ABORT_COMMAND = 0x05040001
ABORT_UNSUPPORTED = 0x06010000
ABORT_WRITE_ONLY = 0x06010001
ABORT_READ_ONLY = 0x06010002
ABORT_NO_OBJECT = 0x06020000
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_PDO_LENGTH = 0x06040042
ABORT_INCOMPATIBLE = 0x06040043
ABORT_LENGTH = 0x06070010
ABORT_NO_SUBINDEX = 0x06090011
ABORT_RANGE = 0x06090030
ABORT_TOO_HIGH = 0x06090031
ABORT_TOO_LOW = 0x06090032
ABORT_DEVICE_STATE = 0x08000022


class Abort(Exception):
    """An access the object dictionary refuses, with its CiA 301 SDO abort code."""

    def __init__(self, code: int):
        super().__init__(f"SDO abort 0x{code:08X}")
        self.code = code


class Obj:
    """One object dictionary entry of the store."""

    __slots__ = ("index", "sub", "name", "data_type", "codec", "size", "readable", "writable",
                 "minimum", "maximum", "default", "value", "mappable")

    def __init__(self, var: ODVariable):
        self.index, self.sub, self.name = var.index, var.subindex, var.qualname
        self.data_type = var.data_type
        self.codec = ODVariable.STRUCT_TYPES.get(var.data_type)
        if self.codec is not None and not isinstance(self.codec, struct.Struct):
            raise ValueError(f"EDS object 0x{var.index:04X}:{var.subindex:02X}: type 0x{var.data_type:X} "
                             "is not supported by the emulator")
        self.size = self.codec.size if self.codec else None
        self.readable = var.readable
        self.writable = var.writable
        self.minimum, self.maximum = var.min, var.max
        self.default = var.default if var.default is not None else (0 if self.codec else "")
        self.value = self.default
        self.mappable = var.pdo_mappable

    def encode(self, value) -> bytes:
        if self.codec is not None:
            return self.codec.pack(value)
        if isinstance(value, (bytes, bytearray)):
            return bytes(value)
        return str(value).encode("ascii")

    def decode(self, data: bytes):
        if self.codec is not None:
            if len(data) != self.size:
                raise Abort(ABORT_LENGTH)
            return self.codec.unpack(data)[0]
        if self.data_type == datatypes.VISIBLE_STRING:
            try:
                return data.decode("ascii")
            except UnicodeDecodeError:
                raise Abort(ABORT_RANGE) from None
        return bytes(data)


class ObjectStore:
    """Every entry of an EDS; ``live`` maps PDO-mappable entries to attribute names of ``owner``."""

    def __init__(self, path: str, node_id: int, owner, live: dict[tuple[int, int], str]):
        od = canopen.import_od(path, node_id)
        self.objects: dict[tuple[int, int], Obj] = {}
        self.indices: set[int] = set()
        for index in od:
            entry = od[index]
            self.indices.add(index)
            variables = entry.values() if isinstance(entry, (ODRecord, ODArray)) else [entry]
            for var in variables:
                self.objects[(var.index, var.subindex)] = Obj(var)
        for key, obj in self.objects.items():
            if obj.mappable and key not in live:
                raise ValueError(f"EDS marks 0x{key[0]:04X}:{key[1]:02X} {obj.name} PDO-mappable, "
                                 "but the emulator has no live value for it")
        self.live = live
        self.getters: dict[tuple[int, int], Callable[[], object]] = {
            key: (lambda get=attrgetter(attr): get(owner)) for key, attr in live.items()}
        self.hooks: dict[tuple[int, int], Callable[[object], None]] = {}

    def __contains__(self, key: tuple[int, int]) -> bool:
        return key in self.objects

    def value(self, index: int, sub: int = 0):
        return self.objects[(index, sub)].value

    def load_defaults(self, lo: int, hi: int) -> None:
        for (index, _), obj in self.objects.items():
            if lo <= index <= hi:
                obj.value = obj.default

    def lookup(self, index: int, sub: int) -> Obj:
        obj = self.objects.get((index, sub))
        if obj is None:
            raise Abort(ABORT_NO_SUBINDEX if index in self.indices else ABORT_NO_OBJECT)
        return obj

    def read(self, obj: Obj) -> bytes:
        """The object's current value as wire bytes (live values through their getters)."""
        getter = self.getters.get((obj.index, obj.sub))
        return obj.encode(getter() if getter is not None else obj.value)

    def write(self, obj: Obj, payload: bytes) -> None:
        """Decode, range-check and apply a value; raises Abort with the CiA 301 code."""
        value = obj.decode(payload)
        if obj.minimum is not None and value < obj.minimum:
            raise Abort(ABORT_TOO_LOW)
        if obj.maximum is not None and value > obj.maximum:
            raise Abort(ABORT_TOO_HIGH)
        old = obj.value
        obj.value = value
        hook = self.hooks.get((obj.index, obj.sub))
        if hook is not None:
            try:
                hook(value)
            except Abort:
                obj.value = old
                raise
