"""``hicdev scan``: the nodes on a bus against the emulated rig, reads only, clashes with a rig file."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import threading

import pytest
from click.testing import CliRunner

from conftest import VCAN, vcan_available

from hicdev.cli import main
from hicdev.config import load_rig
from hicdev.rig import EmulatedRig
from hicdev.tools.scan import scan
from hicdev.wire.bus import open_bus
from hicdev.wire.port import CanPort
from rigtools import RIG

_NO_VCAN = vcan_available()


def _only_reads(sent):
    """Every frame the scan sent is an SDO upload request (initiate 0x40, segment 0x60/0x70) or the abort
    (0x80) that ends an upload nobody answered."""
    return all(0x601 <= arb <= 0x67F and data[0] & 0xE0 in (0x40, 0x60, 0x80) for arb, data in sent)


def test_scan_reads_the_identity_of_the_rigs_nodes_and_nothing_else():
    cfg = load_rig(RIG).with_bus("virtual:scan-identity")
    emu = EmulatedRig(cfg)
    try:
        port = CanPort(open_bus(cfg.rig.bus))
        rep = scan(port, cfg.rig.bus, rig=cfg, listen_s=0.2)
        port.close()
    finally:
        emu.close()
    assert sorted(rep.nodes) == [5, 6] and not rep.clashes
    for n, role in ((5, "x1"), (6, "x2")):
        node = rep.nodes[n]
        assert node.device_type == 0x00020192 and node.role == role
        assert node.strings["name"].startswith("Copley Controls") and set(node.identity) == {
            "vendor", "product", "revision", "serial"}
    assert rep.sent and _only_reads(rep.sent)
    assert not any(arb == 0x000 for arb, _ in rep.sent)  # no NMT


def test_scan_hears_boot_ups_recognises_the_jr3_and_flags_a_clash():
    cfg = load_rig(RIG).with_bus("virtual:scan-boot")
    # the scan's rig file puts the JR3 on node 5, where the emulated rig has a drive, and x1 on node 7
    other = cfg.model_copy(update={"jr3": cfg.jr3.model_copy(update={"node_id": 9}),
                                   "axes": {**cfg.axes, "x1": cfg.axes["x1"].model_copy(update={"node_id": 7})}})
    port = CanPort(open_bus(cfg.rig.bus))
    emus = []
    power_on = threading.Timer(0.2, lambda: emus.append(EmulatedRig(cfg)))  # the rig is switched on mid-scan
    power_on.start()
    try:
        rep = scan(port, cfg.rig.bus, rig=other, listen_s=0.8)
    finally:
        power_on.join()
        for e in emus:
            e.close()
        port.close()
    assert rep.nodes[5].nmt_state == "boot-up" and rep.nodes[6].nmt_state == "boot-up"
    assert rep.nodes[1].jr3 and "boot-up on 0x701" in rep.nodes[1].jr3
    text = "\n".join(rep.clashes)
    assert "x1: node 7 of the rig file did not answer" in text
    assert "the JR3 board is on node 1, the rig file says 9" in text
    assert _only_reads(rep.sent)


def test_scan_command_asks_the_jr3_only_when_told_and_exits_1_on_a_clash(tmp_path):
    res = CliRunner().invoke(main, ["scan", "--rig", str(RIG), "--listen", "0.2", "--ask-jr3"])
    assert res.exit_code == 0, res.output
    assert "node   1: JR3 board (answers firmware e6a79d3's queries: ready, full scales 200, 200, 400 N" in res.output
    assert "CiA 402 drive" in res.output and "sent 3 JR3 query" in res.output
    bad = tmp_path / "bad.toml"
    bad.write_text(RIG.read_text().replace("node_id = 6", "node_id = 8"))
    emu = EmulatedRig(load_rig(RIG), bus_url="virtual:scan-cli")  # the rig as it is: x2 on node 6
    try:
        res = CliRunner().invoke(main, ["scan", "--bus", "virtual:scan-cli", "--rig", str(bad), "--listen", "0.2"])
    finally:
        emu.close()
    assert res.exit_code == 1 and "CLASH: x2: node 8 of the rig file did not answer" in res.output


def _scan_emulated_bus(bus: str):
    cfg = load_rig(RIG).with_bus(bus)
    emu = EmulatedRig(cfg)  # the emulated rig serving that bus, as `hicdev emulate` does
    try:
        port = CanPort(open_bus(bus))
        try:
            return scan(port, bus, rig=cfg, listen_s=0.3, sdo_timeout=1.0, ask_jr3=True)
        finally:
            port.close()
    finally:
        emu.close()


@pytest.mark.skipif(importlib.util.find_spec("can_remote") is None,
                    reason="python-can-remote is not installed (pip install python-can-remote)")
def test_scan_over_a_remote_bus():
    from test_cross_process import free_port, wait_for_port

    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "can_remote", "--interface=virtual", "--channel=0",
                               f"--port={port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_port(port, server, 15)
        rep = _scan_emulated_bus(f"remote:ws://127.0.0.1:{port}/")
    finally:
        server.kill()
        server.wait(5)
    assert rep.nodes[5].device_type == rep.nodes[6].device_type == 0x00020192 and not rep.clashes
    assert rep.nodes[1].jr3 and "ready" in rep.nodes[1].jr3


@pytest.mark.vcan
@pytest.mark.skipif(_NO_VCAN is not None, reason=_NO_VCAN or "")
def test_scan_over_socketcan_vcan0():
    rep = _scan_emulated_bus(f"socketcan:{VCAN}")
    assert rep.nodes[5].device_type == rep.nodes[6].device_type == 0x00020192 and not rep.clashes
    assert rep.nodes[1].jr3 and "ready" in rep.nodes[1].jr3
