"""The Copley EDS: loads with canopen, holds what the rig needs, and both sides agree with it."""

from __future__ import annotations

import canopen
import pytest
from canopen.objectdictionary import ODVariable, datatypes

from hicdev.drivers.canopen import SdoAbort, SdoClient
from hicdev.drivers.cia402 import CiA402Drive, eds_path
from hicdev.emulators import copley
from hicdev.emulators.copley import CopleyDriveNode
from hicdev.emulators.node import LockstepHost, NodeGroup
from hicdev.models.cart import CartAxis
from hicdev.specs import spec_path
from hicdev.wire.bus import open_bus
from hicdev.wire.port import CanPort

NODE = 5


@pytest.fixture(scope="module")
def od():
    return canopen.import_od(eds_path(), NODE)


def var(od, index, sub=0) -> ODVariable:
    entry = od[index]
    return entry if isinstance(entry, ODVariable) else entry[sub]


def test_eds_is_package_data_found_both_ways():
    assert str(spec_path("copley_thrusttube.eds")) == eds_path() == copley.eds_path()


EXPECTED = {  # index, sub: (data type, access)
    (0x1000, 0): (datatypes.UNSIGNED32, "ro"), (0x1001, 0): (datatypes.UNSIGNED8, "ro"),
    (0x1005, 0): (datatypes.UNSIGNED32, "rw"), (0x1006, 0): (datatypes.UNSIGNED32, "rw"),
    (0x1008, 0): (datatypes.VISIBLE_STRING, "const"), (0x1017, 0): (datatypes.UNSIGNED16, "rw"),
    (0x1018, 1): (datatypes.UNSIGNED32, "ro"), (0x1018, 4): (datatypes.UNSIGNED32, "ro"),
    (0x2183, 0): (datatypes.UNSIGNED32, "ro"), (0x221C, 0): (datatypes.INTEGER16, "ro"),
    (0x2300, 0): (datatypes.INTEGER16, "rw"), (0x6040, 0): (datatypes.UNSIGNED16, "rw"),
    (0x6041, 0): (datatypes.UNSIGNED16, "ro"), (0x605A, 0): (datatypes.INTEGER16, "rw"),
    (0x6060, 0): (datatypes.INTEGER8, "rw"), (0x6061, 0): (datatypes.INTEGER8, "ro"),
    (0x6062, 0): (datatypes.INTEGER32, "ro"), (0x6064, 0): (datatypes.INTEGER32, "ro"),
    (0x6065, 0): (datatypes.UNSIGNED32, "rw"), (0x606C, 0): (datatypes.INTEGER32, "ro"),
    (0x607A, 0): (datatypes.INTEGER32, "rw"), (0x607D, 1): (datatypes.INTEGER32, "rw"),
    (0x607D, 2): (datatypes.INTEGER32, "rw"), (0x6085, 0): (datatypes.UNSIGNED32, "rw"),
    (0x60F4, 0): (datatypes.INTEGER32, "ro"), (0x6502, 0): (datatypes.UNSIGNED32, "ro"),
}


@pytest.mark.parametrize("key", sorted(EXPECTED), ids=lambda k: f"{k[0]:04X}sub{k[1]}")
def test_objects_types_and_access(od, key):
    v = var(od, *key)
    assert (v.data_type, v.access_type) == EXPECTED[key], v.name


def test_identity_and_defaults(od):
    assert var(od, 0x1000).default == 0x00020192
    assert var(od, 0x1018, 1).default == 0x000000AB
    assert len(var(od, 0x1008).default) > 4  # needs a segmented upload
    assert var(od, 0x1006).default == 1000
    for comm in (0x1400, 0x1401, 0x1800, 0x1801):
        assert var(od, comm, 1).access_type == "rw" and var(od, comm, 2).access_type == "rw"
    for mapping in (0x1600, 0x1601, 0x1A00, 0x1A01):
        assert all(var(od, mapping, k).access_type == "rw" for k in range(9))
    assert var(od, 0x1400, 1).default == 0x205 and var(od, 0x1800, 1).default == 0x185


def test_driver_object_use_matches_the_eds(od):
    problems = []
    for (index, sub), how in CiA402Drive.USES.items():
        try:
            v = var(od, index, sub)
        except KeyError:
            problems.append(f"0x{index:04X}:{sub:02X} missing")
            continue
        if "r" in how and not v.readable:
            problems.append(f"0x{index:04X}:{sub:02X} read but {v.access_type}")
        if "w" in how and not v.writable:
            problems.append(f"0x{index:04X}:{sub:02X} written but {v.access_type}")
    for (index, sub), how in CiA402Drive.PDO_USES.items():
        v = var(od, index, sub)
        if not v.pdo_mappable or not (v.writable if how == "rpdo" else v.readable):
            problems.append(f"0x{index:04X}:{sub:02X} {how} but mappable={v.pdo_mappable} {v.access_type}")
    for entries, how in ((CiA402Drive.RPDO1_MAP, "rpdo"), (CiA402Drive.TPDO1_MAP, "tpdo")):
        for e in entries:
            key = (e >> 16, (e >> 8) & 0xFF)
            if CiA402Drive.PDO_USES.get(key) != how or len(var(od, *key)) != e & 0xFF:
                problems.append(f"map entry 0x{e:08X}: not declared as {how} or wrong bit length")
    assert not problems, "\n".join(problems)


def test_driver_touches_only_declared_objects():
    """Bring a drive up and down over the wire; every SDO request names an object in USES."""
    channel = "eds-use"
    drive = CopleyDriveNode(NODE, CartAxis(8.0, 5.0, 300.0))
    sim = NodeGroup([drive], period=lambda: drive.cycle_period_s)
    host = LockstepHost(open_bus(f"virtual:{channel}", lockstep=True), sim)
    port = CanPort(open_bus(f"virtual:{channel}", lockstep=True), clock=sim.time)
    requests = set()
    port.taps.append(lambda t, arb, d, rx: requests.add((d[1] | d[2] << 8, d[3]))
                     if arb == 0x605 and not rx and d[0] >> 5 in (1, 2) else None)
    try:
        drv = CiA402Drive(port, NODE, "x1")
        drive.power_on()
        drv.find(1.0)
        drv.configure()
        drv.enable()
        drive.inject_fault(0x8611)
        drv.fault_reset()
        drv.enable()
        drv.disable()
        drv.close()
    finally:
        host.close()
        port.close()
    assert requests and requests <= set(CiA402Drive.USES), sorted(requests - set(CiA402Drive.USES))


def test_emulator_answers_every_eds_object_as_the_eds_says(od):
    """Each object over SDO: readable ones upload with their type's size, read-only ones refuse writes."""
    channel = "eds-agree"
    drive = CopleyDriveNode(NODE, CartAxis(8.0, 5.0, 300.0))
    sim = NodeGroup([drive])
    host = LockstepHost(open_bus(f"virtual:{channel}", lockstep=True), sim)
    port = CanPort(open_bus(f"virtual:{channel}", lockstep=True))
    sdo = SdoClient(port, NODE, timeout=0.5, od=od)
    try:
        drive.power_on()
        checked = 0
        for index in od:
            entry = od[index]
            for v in (entry.values() if not isinstance(entry, ODVariable) else [entry]):
                data = sdo.upload(v.index, v.subindex)
                if v.fixed_size:
                    assert len(data) == len(v) // 8, v.qualname
                    if (v.index, v.subindex) not in CopleyDriveNode._LIVE:  # live: state, physics
                        assert v.decode_raw(data) == v.default, v.qualname  # fresh from boot: EDS defaults
                if not v.writable:
                    with pytest.raises(SdoAbort) as info:
                        sdo.download(v.index, v.subindex, data)
                    assert info.value.code == 0x06010002, v.qualname
                checked += 1
        assert checked >= 60
    finally:
        host.close()
        port.close()
