"""An independent master: the canopen package's Network + BaseNode402, same EDS, against the emulated drive.

python-can virtual bus, the emulator on a ThreadedHost. canopen quirks minded
(devices.md): Network.connect makes the bus's one Notifier; BaseNode402's
op_mode setter logs instead of raising (so the mode is checked by SDO); its
state setters busy-wait on TPDOs, so SYNC runs periodically meanwhile.
"""

from __future__ import annotations

import time
import uuid

import can
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from hicdev.drivers.cia402 import eds_path
from hicdev.emulators.copley import CopleyDriveNode
from hicdev.emulators.node import NodeGroup, ThreadedHost
from hicdev.models.cart import CartAxis

NODE = 5


@pytest.fixture
def master():
    channel = f"master-{uuid.uuid4().hex[:8]}"
    drive = CopleyDriveNode(NODE, CartAxis(8.0, 5.0, 300.0))
    sim = NodeGroup([drive], period=lambda: drive.cycle_period_s)
    host = ThreadedHost(can.Bus(interface="virtual", channel=channel), sim).start()
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    node = BaseNode402(NODE, eds_path())
    network.add_node(node)
    try:
        yield network, node, drive
    finally:
        network.sync.stop()
        network.disconnect()
        host.close()
        if host.error is not None:
            raise host.error


def test_canopen_master_enables_the_drive_and_reads_position(master):
    network, node, drive = master
    drive.cart.position = 0.0123  # somewhere on the rail
    drive.power_on()
    node.nmt.wait_for_bootup(2.0)
    assert node.sdo[0x1000].raw == 0x00020192
    assert node.sdo[0x1018][1].raw == 0x000000AB
    assert node.sdo[0x1008].raw == canopen.import_od(eds_path())[0x1008].default  # segmented
    node.sdo[0x2300].raw = 30
    node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
    assert node.sdo[0x6061].raw == 8
    node.setup_402_state_machine()  # reads the EDS-default PDO maps back over SDO
    assert 0x6041 in node.tpdo_values and 0x6040 in node.rpdo_pointers
    node.nmt.state = "OPERATIONAL"
    # BaseNode402's RPDO carries the target too: start it where the cart is.
    node.rpdo[1]["Target position"].raw = node.sdo[0x6064].raw
    network.sync.start(0.002)
    node.state = "OPERATION ENABLED"
    assert drive.state == "OPERATION ENABLED"
    node.tpdo[1].wait_for_reception(1.0)
    assert abs(node.tpdo[1]["Position actual value"].raw - 12300) <= 2
    # Move 1 mm through the RPDO, as a CSP master does.
    node.rpdo[1]["Target position"].raw = 13300
    node.rpdo[1].transmit()
    deadline = time.monotonic() + 3.0
    while abs(node.tpdo_values[0x6064] - 13300) > 5 and time.monotonic() < deadline:
        node.tpdo[1].wait_for_reception(0.5)
    assert abs(node.tpdo_values[0x6064] - 13300) <= 5
    assert node.sdo[0x6064].raw == pytest.approx(13300, abs=5)
    node.state = "SWITCH ON DISABLED"
    assert drive.state == "SWITCH ON DISABLED"
