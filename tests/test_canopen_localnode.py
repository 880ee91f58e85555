"""The CiA 402 driver's CANopen layer against an independent slave: canopen's LocalNode.

The slave's object dictionary is built here from the CiA 301 / CiA 402 object
definitions and their standard data types, not from our EDS, so the driver's
SDO, NMT, heartbeat and PDO mapping are checked against an SDO server, NMT
slave and heartbeat producer we did not write. canopen quirks minded
(devices.md): Network.connect makes the bus's one Notifier (our port has its
own bus on the same virtual channel); LocalNode sends no TPDO on SYNC by
itself and a received RPDO does not update its data store, so the test sends
the TPDO and reads RPDOs through LocalNode's own PDO decoder.
"""

from __future__ import annotations

import time
import uuid

import canopen
import pytest
from canopen.objectdictionary import ODRecord, ODVariable, ObjectDictionary, datatypes as dt

from hicdev.drivers.canopen import HeartbeatConsumer, SdoAbort, SdoClient, nmt_command
from hicdev.drivers.cia402 import CiA402Drive
from hicdev.wire.bus import open_bus
from hicdev.wire.port import CanPort

NODE = 5
NAME = "independent CiA 402 slave"


def _var(name, index, sub, data_type, access, default=None, mappable=False) -> ODVariable:
    v = ODVariable(name, index, sub)
    v.data_type, v.access_type, v.default, v.pdo_mappable = data_type, access, default, mappable
    return v


def _record(name, index, members):
    rec = ODRecord(name, index)
    for v in members:
        rec.add_member(v)
    return rec


def standard_od() -> ObjectDictionary:
    """CiA 301 communication objects and the CiA 402 objects the driver uses, with their standard types."""
    od = ObjectDictionary()
    od.node_id = NODE
    for v in (
        _var("Device type", 0x1000, 0, dt.UNSIGNED32, "ro", 0x00020192),  # CiA 402, servo drive
        _var("Error register", 0x1001, 0, dt.UNSIGNED8, "ro", 0),
        _var("Communication cycle period", 0x1006, 0, dt.UNSIGNED32, "rw", 0),
        _var("Manufacturer device name", 0x1008, 0, dt.VISIBLE_STRING, "const", NAME),
        _var("Producer heartbeat time", 0x1017, 0, dt.UNSIGNED16, "rw", 50),
        _var("Velocity loop emergency stop deceleration (Copley, CML)", 0x2102, 0, dt.UNSIGNED32, "rw", 0),
        _var("Position error window (Copley, CML)", 0x2120, 0, dt.UNSIGNED32, "rw", 0),  # manufacturer object
        _var("Desired state (Copley, CML)", 0x2300, 0, dt.INTEGER16, "rw", 0),  # manufacturer object
        _var("Controlword", 0x6040, 0, dt.UNSIGNED16, "rw", 0, True),
        _var("Statusword", 0x6041, 0, dt.UNSIGNED16, "ro", 0x0250, True),
        _var("Quick stop option code", 0x605A, 0, dt.INTEGER16, "rw", 2),
        _var("Modes of operation", 0x6060, 0, dt.INTEGER8, "rw", 0, True),
        _var("Modes of operation display", 0x6061, 0, dt.INTEGER8, "ro", 0, True),
        _var("Position actual value", 0x6064, 0, dt.INTEGER32, "ro", 0, True),
        _var("Position tracking warning window", 0x6065, 0, dt.UNSIGNED32, "rw", 0),
        _var("Target position", 0x607A, 0, dt.INTEGER32, "rw", 0, True),
        _var("Quick stop deceleration", 0x6085, 0, dt.UNSIGNED32, "rw", 0),
    ):
        od.add_object(v)
    for n in (0, 1):
        for comm, mapping, cob, kind in ((0x1400, 0x1600, 0x200 + 0x100 * n, "RPDO"),
                                         (0x1800, 0x1A00, 0x180 + 0x100 * n, "TPDO")):
            od.add_object(_record(f"{kind}{n + 1} communication", comm + n, [
                _var("Highest sub-index supported", comm + n, 0, dt.UNSIGNED8, "ro", 2),
                _var("COB-ID", comm + n, 1, dt.UNSIGNED32, "rw", 0x80000000 | (cob + NODE)),
                _var("Transmission type", comm + n, 2, dt.UNSIGNED8, "rw", 255),
            ]))
            od.add_object(_record(f"{kind}{n + 1} mapping", mapping + n, [
                _var("Number of mapped objects", mapping + n, 0, dt.UNSIGNED8, "rw", 0),
                *(_var(f"Mapped object {k}", mapping + n, k, dt.UNSIGNED32, "rw", 0) for k in range(1, 9)),
            ]))
    return od


@pytest.fixture
def slave():
    channel = f"localnode-{uuid.uuid4().hex[:8]}"
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.02  # its Notifier's receive timeout: a quick disconnect
    network.connect(interface="virtual", channel=channel)
    local = canopen.LocalNode(NODE, standard_od())

    def mode_display(index, subindex, od, data):  # a drive shows the mode it runs (CiA 402)
        if index == 0x6060:
            local.data_store.setdefault(0x6061, {})[0] = bytes(data)

    local.add_write_callback(mode_display)
    network.add_node(local)
    port = CanPort(open_bus(f"virtual:{channel}"))
    try:
        yield network, local, port
    finally:
        local.nmt.stop_heartbeat()
        port.close()
        network.disconnect()


def power_on(local) -> None:
    local.nmt.state = "INITIALISING"      # boot-up frame 0x705 [0]
    local.nmt.state = "PRE-OPERATIONAL"   # heartbeat producer starts with 0x1017


def test_sdo_expedited_segmented_and_aborts(slave):
    _, local, port = slave
    sdo = SdoClient(port, NODE, timeout=0.5, od=standard_od())
    assert sdo.read(0x1000) == 0x00020192
    assert sdo.upload(0x1008) == NAME.encode()  # 26 bytes: segmented
    sdo.write(0x6085, 0, 2_000_000)
    assert local.get_data(0x6085, 0) == (2_000_000).to_bytes(4, "little")
    sdo.download(0x6065, 0, (12345).to_bytes(4, "little"), segmented=True)
    assert local.get_data(0x6065, 0) == (12345).to_bytes(4, "little")
    with pytest.raises(SdoAbort) as info:
        sdo.upload(0x1234)
    assert info.value.code == 0x06020000 and "node 5" in str(info.value)
    with pytest.raises(SdoAbort) as info:
        sdo.write(0x1000, 0, 1)
    assert info.value.code == 0x06010002
    with pytest.raises(SdoAbort) as info:
        sdo.download(0x6065, 0, b"\x01\x02")  # 2 bytes into UNSIGNED32
    assert info.value.code == 0x06070010


def test_bootup_heartbeat_and_nmt(slave):
    _, local, port = slave
    frames = []
    hb = HeartbeatConsumer(port, NODE, lambda state, now: frames.append(state))
    power_on(local)
    assert port.wait_until(lambda: len(frames) >= 3, 2.0), frames
    assert frames[0] == 0x00 and set(frames[1:]) == {0x7F}  # boot-up, then pre-operational
    assert hb.bootups == 1
    nmt_command(port, "start", NODE)
    frames.clear()
    assert port.wait_until(lambda: 0x05 in frames, 2.0), frames
    assert local.nmt.state == "OPERATIONAL"
    nmt_command(port, "stop", 0)  # all nodes
    frames.clear()
    assert port.wait_until(lambda: 0x04 in frames, 2.0), frames
    assert local.nmt.state == "STOPPED"
    hb.close()


def test_driver_configures_an_independent_slave_and_maps_its_pdos(slave):
    network, local, port = slave
    power_on(local)
    drv = CiA402Drive(port, NODE, "x1", cycle_period_us=1000, heartbeat_ms=20, sdo_timeout=0.5)
    drv.find(2.0)
    drv.configure()
    # What the driver wrote, read from the slave's own store, decoded with the standard types.
    def raw(index, sub=0):
        entry = local.sdo[index]
        return entry.raw if isinstance(local.object_dictionary[index], ODVariable) else entry[sub].raw

    assert (raw(0x2300), raw(0x6060), raw(0x6061), raw(0x1006), raw(0x1017)) == (30, 8, 8, 1000, 20)
    assert (raw(0x605A), raw(0x2120), raw(0x6065), raw(0x6085)) == (2, 10_000, 5_000, 2_000_000)  # counts; 10 counts/s^2
    assert raw(0x2102) == 20_000  # the same 20 m/s^2 in the velocity loop's 1000 counts/s^2 (CML AmpParam.cpp)
    # The CiA 301 mapping procedure, read back from the slave's dictionary.
    assert [raw(0x1600, k) for k in range(3)] == [2, 0x60400010, 0x607A0020]
    assert [raw(0x1A00, k) for k in range(3)] == [2, 0x60410010, 0x60640020]
    assert (raw(0x1400, 1), raw(0x1400, 2), raw(0x1800, 1), raw(0x1800, 2)) == (0x205, 255, 0x185, 1)
    assert raw(0x1401, 1) & 0x80000000 and raw(0x1801, 1) & 0x80000000  # the second PDOs disabled
    deadline = time.monotonic() + 2.0
    while drv.nmt_state != "OPERATIONAL" and time.monotonic() < deadline:
        port.poll(0.01)  # the heartbeat producer reports the state the driver set
    assert drv.nmt_state == "OPERATIONAL" and drv.check_heartbeat()
    assert local.nmt.state == "OPERATIONAL"

    # PDOs: LocalNode's own PDO code, configured from the mapping the driver wrote, decodes RPDO1 ...
    local.rpdo.read()  # through its SDO server: the data store, what the driver wrote
    local.tpdo.read()
    got = []
    local.rpdo[1].add_callback(lambda pdo: got.append((pdo[0x6040].raw, pdo[0x607A].raw)))
    drv.set_target(-0.000321)
    drv.write()
    deadline = time.monotonic() + 2.0
    while not got and time.monotonic() < deadline:
        time.sleep(0.005)
    assert got == [(0x0000, -321)]
    # ... and encodes TPDO1 (sent by hand: LocalNode sends none on SYNC by itself), which the driver reads.
    local.tpdo[1][0x6041].raw = 0x1237
    local.tpdo[1][0x6064].raw = 12_300
    local.tpdo[1].transmit()
    assert port.wait_until(lambda: drv.pending, 2.0)
    drv.read()
    assert drv.statusword == 0x1237 and drv.state == "OPERATION ENABLED"
    assert drv.position == pytest.approx(0.0123)
    drv.sdo.timeout = drv.state_timeout = 0.05
    drv.close()
