"""SDO client against the emulated Copley drive's SDO server, on every transport."""

from __future__ import annotations

import pytest

from hicdev.devices import DeviceError
from hicdev.drivers.canopen import SdoAbort, SdoClient, SdoTimeout, nmt_command
from hicdev.drivers.cia402 import eds_path
from hicdev.emulators.copley import CopleyDriveNode
from hicdev.emulators.node import NodeGroup
from hicdev.models.cart import CartAxis

import canopen

NODE = 5


@pytest.fixture
def bench(wire):
    drive = CopleyDriveNode(NODE, CartAxis(8.0, 5.0, 300.0))
    sim = NodeGroup([drive], period=lambda: drive.cycle_period_s)
    wire.serve(sim)
    port = wire.port(clock=sim.time if wire.lockstep else None)
    drive.power_on()
    od = canopen.import_od(eds_path(), NODE)
    sdo = SdoClient(port, NODE, timeout=0.5 * wire.slack, od=od)
    return drive, port, sdo


def test_expedited_upload_device_type(bench):
    _, _, sdo = bench
    assert sdo.upload(0x1000, 0) == (0x00020192).to_bytes(4, "little")
    assert sdo.read(0x1018, 1) == 0x000000AB


def test_segmented_upload_device_name(bench):
    _, _, sdo = bench
    expected = canopen.import_od(eds_path())[0x1008].default
    assert len(expected) > 4 * 3  # several segments
    assert sdo.upload(0x1008, 0).decode("ascii") == expected
    assert sdo.read(0x1008) == expected


def test_expedited_and_segmented_download(bench):
    drive, _, sdo = bench
    sdo.download(0x6065, 0, (12345).to_bytes(4, "little"))
    assert sdo.read(0x6065) == 12345
    sdo.download(0x6065, 0, (67890).to_bytes(4, "little"), segmented=True)
    assert sdo.read(0x6065) == 67890
    sdo.write(0x607D, 2, -5)  # typed helper, signed
    assert sdo.upload(0x607D, 2) == (-5).to_bytes(4, "little", signed=True)
    assert drive._limit_hi == -5


def test_abort_unknown_object_carries_code_and_meaning(bench):
    _, _, sdo = bench
    with pytest.raises(SdoAbort) as info:
        sdo.upload(0x1234, 0)
    err = info.value
    assert (err.code, err.index, err.subindex) == (0x06020000, 0x1234, 0)
    assert err.meaning == "Object does not exist"
    assert "0x1234:00" in str(err) and "Object does not exist" in str(err)
    assert isinstance(err, DeviceError)


def test_abort_write_read_only(bench):
    _, _, sdo = bench
    with pytest.raises(SdoAbort) as info:
        sdo.write(0x1000, 0, 0x1)
    assert info.value.code == 0x06010002
    assert "read only" in info.value.meaning
    with pytest.raises(SdoAbort) as info:
        sdo.write(0x6041, 0, 0x0)
    assert (info.value.code, info.value.index) == (0x06010002, 0x6041)


@pytest.mark.parametrize("index, sub, data, code", [
    (0x1018, 9, None, 0x06090011),                  # unknown subindex
    (0x6065, 0, b"\x01\x00", 0x06070010),           # 2 bytes into UNSIGNED32
    (0x605A, 0, (9).to_bytes(2, "little"), 0x06090031),  # above the EDS HighLimit
    (0x6060, 0, bytes([2]), 0x06090030),            # velocity mode: not in 0x6502
])
def test_aborts(bench, index, sub, data, code):
    _, _, sdo = bench
    with pytest.raises(SdoAbort) as info:
        if data is None:
            sdo.upload(index, sub)
        else:
            sdo.download(index, sub, data)
    assert info.value.code == code, str(info.value)


def test_segmented_download_length_mismatch(bench):
    _, _, sdo = bench
    with pytest.raises(SdoAbort) as info:
        sdo.download(0x6065, 0, b"\x01\x02\x03\x04\x05")
    assert info.value.code == 0x06070010


def _raw_exchange(port, wire, request: bytes) -> bytes:
    got = []
    port.subscribe(0x580 + NODE, lambda m: got.append(bytes(m.data)))
    port.send(0x600 + NODE, request)
    assert port.wait_until(lambda: got, 1.0 * wire.slack), f"no answer to {request.hex()}"
    return got[-1]


def test_bad_command_specifier_and_toggle(bench, wire):
    _, port, _ = bench
    resp = _raw_exchange(port, wire, bytes([0xE0, 0x00, 0x10, 0x00, 0, 0, 0, 0]))
    assert resp[0] == 0x80 and int.from_bytes(resp[4:8], "little") == 0x05040001
    init = _raw_exchange(port, wire, bytes([0x40, 0x08, 0x10, 0x00, 0, 0, 0, 0]))
    assert init[0] == 0x41  # segmented upload
    bad = _raw_exchange(port, wire, bytes([0x70]) + bytes(7))  # toggle 1 where 0 is due
    assert bad[0] == 0x80 and int.from_bytes(bad[4:8], "little") == 0x05030000
    assert bad[1:4] == bytes([0x08, 0x10, 0x00])


def test_sdo_timeout_names_node_and_object(bench, wire):
    drive, port, _ = bench
    drive.power_off()
    sdo = SdoClient(port, NODE, timeout=0.1)
    with pytest.raises(SdoTimeout) as info:
        sdo.upload(0x6041, 0)
    assert "node 5" in str(info.value) and "0x6041:00" in str(info.value)


def test_no_sdo_when_stopped(bench):
    drive, port, sdo = bench
    nmt_command(port, "stop", NODE)
    sdo.timeout = 0.1
    with pytest.raises(SdoTimeout):
        sdo.upload(0x1000, 0)
    nmt_command(port, "pre-operational", NODE)
    sdo.timeout = 1.0
    assert sdo.read(0x1000) == 0x00020192


def test_nmt_command_golden_frame_and_validation(bench):
    _, port, _ = bench
    sent = []
    port.taps.append(lambda t, arb, data, rx: None if rx else sent.append((arb, data.hex())))
    nmt_command(port, "start", 5)
    nmt_command(port, 0x82, 0)
    assert sent == [(0x000, "0105"), (0x000, "8200")]
    with pytest.raises(ValueError, match="NMT command"):
        nmt_command(port, "launch", 5)
    with pytest.raises(ValueError, match="NMT node"):
        nmt_command(port, "start", 200)
