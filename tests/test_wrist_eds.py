"""The EDS files of the wrist rig's encoder and I/O modules: canopen loads them, every entry names its
source, the profile objects have CiA 406 / CiA 401 types, and the drivers use only what they declare."""

from __future__ import annotations

import configparser

import canopen
import pytest
from canopen.objectdictionary import ODVariable, datatypes as dt

from hicdev.drivers.cia401 import Cia401IoModule
from hicdev.drivers.cia406 import Cia406Encoder
from hicdev.emulators.cia401 import IoModule
from hicdev.emulators.cia406 import EncoderModule
from hicdev.specs import list_specs, spec_path

FILES = {"cia406_encoder.eds": (Cia406Encoder, EncoderModule), "cia401_io.eds": (Cia401IoModule, IoModule)}
TYPES = {  # (index, sub): (data type, access), as the profiles define them
    "cia406_encoder.eds": {
        (0x6000, 0): (dt.UNSIGNED16, "rw"), (0x6001, 0): (dt.UNSIGNED32, "rw"), (0x6002, 0): (dt.UNSIGNED32, "rw"),
        (0x6003, 0): (dt.UNSIGNED32, "rw"), (0x6004, 0): (dt.UNSIGNED32, "ro"), (0x6500, 0): (dt.UNSIGNED16, "ro"),
        (0x6501, 0): (dt.UNSIGNED32, "ro"), (0x6503, 0): (dt.UNSIGNED16, "ro"), (0x6504, 0): (dt.UNSIGNED16, "ro"),
    },
    "cia401_io.eds": {
        (0x6000, 1): (dt.UNSIGNED8, "ro"), (0x6200, 1): (dt.UNSIGNED8, "rw"), (0x6206, 1): (dt.UNSIGNED8, "rw"),
        (0x6207, 1): (dt.UNSIGNED8, "rw"), (0x6401, 1): (dt.INTEGER16, "ro"), (0x6411, 1): (dt.INTEGER16, "rw"),
        (0x6443, 1): (dt.UNSIGNED8, "rw"), (0x6444, 1): (dt.INTEGER32, "rw"),
        (0x1016, 1): (dt.UNSIGNED32, "rw"), (0x1029, 1): (dt.UNSIGNED8, "rw"),
    },
}


def variables(od):
    for index in od:
        entry = od[index]
        yield from ([entry] if isinstance(entry, ODVariable) else entry.values())


@pytest.mark.parametrize("name", sorted(FILES))
def test_eds_loads_and_every_entry_names_its_source(name):
    assert name in list_specs()
    od = canopen.import_od(str(spec_path(name)), 9)
    assert od[0x1014].default == 0x80 + 9 and od[0x1018][0].default == 4
    raw = configparser.ConfigParser()
    raw.optionxform = str
    raw.read(spec_path(name))
    objects = [s for s in raw.sections() if s[:4].isalnum() and s[:1] in "123456789" and "ObjectType" in raw[s]]
    leaves = [s for s in objects if raw[s]["ObjectType"] == "0x7"]
    assert len(leaves) > 30
    for section in leaves:
        assert raw[section].get("Description", "").strip(), f"[{section}] names no source"


@pytest.mark.parametrize("name", sorted(FILES))
def test_profile_objects_have_their_types(name):
    od = canopen.import_od(str(spec_path(name)), 9)
    for (index, sub), expected in TYPES[name].items():
        entry = od[index]
        v = entry if isinstance(entry, ODVariable) else entry[sub]
        assert (v.data_type, v.access_type) == expected, v.name


@pytest.mark.parametrize("name", sorted(FILES))
def test_drivers_use_only_objects_the_eds_allows(name):
    driver, emulator = FILES[name]
    od = canopen.import_od(str(spec_path(name)), 9)
    for (index, sub), how in driver.USES.items():
        entry = od[index]
        v = entry if isinstance(entry, ODVariable) else entry[sub]
        assert ("r" not in how or v.readable) and ("w" not in how or v.writable), (hex(index), sub, how)
    for (index, sub), how in driver.PDO_USES.items():
        entry = od[index]
        v = entry if isinstance(entry, ODVariable) else entry[sub]
        assert v.pdo_mappable and (v.readable if how == "tpdo" else v.writable), (hex(index), sub)
        assert (index, sub) in emulator._LIVE  # the emulator keeps its value live for the PDO
    assert od[0x1000].default & 0xFFFF == driver.DEVICE_PROFILE
