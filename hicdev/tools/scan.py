"""``hicdev scan --bus BUS``: which nodes are on a bus, what they are, and whether they fit a rig file.

By default the scan only listens and reads: it hears boot-ups, heartbeats, EMCYs
and PDOs for ``listen_s``, then SDO-reads the identity objects (0x1000 device
type, 0x1008 name, 0x1009 hardware and 0x100A software version, 0x1018 identity)
of every node it heard or the rig file names. It sends no NMT command and no
SDO write (an upload that times out ends with the SDO abort of CiA 301, 0x05040000). Asked for, it does more:

- ``probe``: SDO-read 0x1000 of every node ID 1..127 (drives send no heartbeat
  until a controller sets 0x1017, which is 0 after power-up);
- ``ask_jr3``: the JR3 board's own queries (get state, full scales), which change
  nothing on the board (hicdev/specs/jr3.py);
- ``nmt_reset``: NMT reset communication to all nodes, so each announces itself
  with its boot-up (this one does change the nodes' state: they leave operational).

The JR3 board is no CANopen node: it is recognised by its boot-up (no data, on its
firmware's boot-up base), by forces and moments frames with one counter, or by
its answer to ``ask_jr3``; the scan never SDO-reads the rig file's JR3 node (its
IDs overlap the CANopen IDs of that node number).
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

from hicdev.devices import DeviceError
from hicdev.drivers.canopen import SdoAbort, SdoClient, SdoTimeout, nmt_command
from hicdev.drivers.jr3 import Jr3Sensor
from hicdev.specs.jr3 import FIRMWARES, firmware_named
from hicdev.wire.port import CanPort

NMT_STATES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}
PROFILES = {401: "CiA 401 I/O module", 402: "CiA 402 drive", 404: "CiA 404 measuring device",
            406: "CiA 406 encoder"}
STRINGS = ((0x1008, "name"), (0x1009, "hardware"), (0x100A, "software"))
PROBE_REQUEST = bytes((0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0))  # SDO initiate upload of 0x1000:00
IDENTITY = ((1, "vendor"), (2, "product"), (3, "revision"), (4, "serial"))


@dataclass
class Node:
    node_id: int
    heard: Counter = field(default_factory=Counter)   # what was heard from it: heartbeat, EMCY, TPDO, SDO
    nmt_state: str | None = None
    device_type: int | None = None
    strings: dict[str, str] = field(default_factory=dict)
    identity: dict[str, int] = field(default_factory=dict)
    sdo_error: str | None = None
    jr3: str | None = None                            # how it was recognised as the JR3 board
    role: str | None = None                           # the rig file's name for it (x1, x2, jr3)

    @property
    def profile(self) -> int | None:
        return None if self.device_type is None else self.device_type & 0xFFFF

    def describe(self) -> str:
        parts = []
        if self.jr3:
            parts.append(f"JR3 board ({self.jr3})")
        if self.nmt_state:
            beats = self.heard["heartbeat"]
            parts.append("boot-up heard" if self.nmt_state == "boot-up" else
                         f"heartbeat: {self.nmt_state} (x{beats})")
        heard = ", ".join(f"{k} x{n}" for k, n in sorted(self.heard.items())
                          if k not in ("heartbeat", "boot-up", "SDO answer"))
        if heard:
            parts.append(f"heard {heard}")
        if self.device_type is not None:
            kind = PROFILES.get(self.profile, f"profile {self.profile}")
            parts.append(f"device type 0x{self.device_type:08X} ({kind})")
        for key, value in self.strings.items():
            parts.append(f"{key} {value!r}")
        if self.identity:
            parts.append("identity " + ", ".join(f"{k} 0x{v:08X}" for k, v in self.identity.items()))
        if self.sdo_error:
            parts.append(self.sdo_error)
        role = f"  [rig: {self.role}]" if self.role else ""
        return f"node {self.node_id:3d}: " + "; ".join(parts) + role


@dataclass
class ScanReport:
    bus: str
    listened_s: float
    frames: int
    nodes: dict[int, Node]
    sent: list[tuple[int, bytes]]                     # every frame the scan sent (reads only, unless asked)
    clashes: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def format(self) -> str:
        reads = Counter("NMT" if i == 0 else "SDO read" if 0x600 <= i < 0x680 else "JR3 query" for i, _ in self.sent)
        sent = ", ".join(f"{n} {k}" for k, n in sorted(reads.items())) or "nothing"
        lines = [f"scan of {self.bus}: listened {self.listened_s:g} s, heard {self.frames} frames; sent {sent}"]
        lines += [n.describe() for _, n in sorted(self.nodes.items())] or ["no node found"]
        lines += [f"CLASH: {c}" for c in self.clashes]
        lines += [f"note: {c}" for c in self.notes]
        return "\n".join(lines)


class _Listener:
    """Classifies what is heard by CiA 301 function code and the known JR3 firmware maps."""

    def __init__(self, nodes: dict[int, Node], jr3_bases: dict[str, tuple[int, int, int]]):
        self.nodes = nodes
        self.frames = 0
        self.jr3_bases = jr3_bases                     # firmware -> (boot-up, forces, moments) bases
        self._last_forces: dict[int, bytes] = {}

    def node(self, n: int) -> Node:
        return self.nodes.setdefault(n, Node(n))

    def __call__(self, msg) -> None:
        self.frames += 1
        arb, data = msg.arbitration_id, bytes(msg.data)
        fn, n = arb & 0x780, arb & 0x7F
        if n == 0:
            return  # NMT, SYNC: the controller's, not a node's
        for fw, (boot, forces, moments) in self.jr3_bases.items():
            if arb == boot + n and not data:
                self.node(n).jr3 = f"boot-up on 0x{arb:03X}, firmware {fw} or a later one with its map"
                return
            if len(data) == 8 and arb in (forces + n, moments + n):
                other = self._last_forces.get(moments + n if arb == forces + n else forces + n)
                self._last_forces[arb] = data
                if other is not None and other[6:8] == data[6:8]:
                    self.node(n).jr3 = f"forces 0x{forces + n:03X} and moments 0x{moments + n:03X}, firmware {fw}"
                    return
        if fn == 0x700 and len(data) == 1:
            node = self.node(n)
            node.nmt_state = NMT_STATES.get(data[0], f"state 0x{data[0]:02X}")
            node.heard["boot-up" if data[0] == 0 else "heartbeat"] += 1
        elif fn == 0x080:
            self.node(n).heard["EMCY"] += 1
        elif fn in (0x180, 0x280, 0x380, 0x480):
            self.node(n).heard["TPDO"] += 1
        elif fn == 0x580:
            self.node(n).heard["SDO answer"] += 1


def _read_identity(port: CanPort, node: Node, timeout: float) -> None:
    sdo = SdoClient(port, node.node_id, timeout=timeout)
    try:
        try:
            node.device_type = int.from_bytes(sdo.upload(0x1000, 0)[:4], "little")
        except SdoTimeout:
            node.sdo_error = "no SDO answer (0x1000)"
            return
        except SdoAbort as exc:
            node.sdo_error = f"0x1000: {exc}"
            return
        for index, key in STRINGS:
            try:
                node.strings[key] = sdo.upload(index, 0).rstrip(b"\0").decode("latin-1")
            except SdoAbort:
                pass  # optional objects (CiA 301): a node without them aborts
            except SdoTimeout:
                break
        for sub, key in IDENTITY:
            try:
                node.identity[key] = int.from_bytes(sdo.upload(0x1018, sub)[:4], "little")
            except (SdoAbort, SdoTimeout):
                break
    finally:
        sdo.close()


def _ask_jr3(port: CanPort, node: Node, firmware: str, cutoff_hz: float, timeout: float) -> None:
    fw = firmware_named(firmware)
    # (the oldest firmware has no get-state: the driver's ping sets the rig's cutoff instead)
    j = Jr3Sensor(port, node.node_id, "jr3", id_map=fw, cutoff_hz=cutoff_hz, ack_timeout=timeout)
    try:
        j.ping()
        fs = j.read_full_scales()
        node.jr3 = (f"answers firmware {fw.name}'s queries: ready, full scales {fs[0]}, {fs[1]}, {fs[2]} N, "
                    f"{fs[3] / 10:g}, {fs[4] / 10:g}, {fs[5] / 10:g} N m")
    except DeviceError as exc:
        node.sdo_error = f"JR3 query: {exc}"
    finally:
        j.close()


def _rig_checks(report: ScanReport, rig) -> None:
    nodes = report.nodes
    for name, axis in rig.axes.items():
        n = nodes.get(axis.node_id)
        if n is None or (n.device_type is None and not n.heard):
            report.clashes.append(f"{name}: node {axis.node_id} of the rig file did not answer (no heartbeat, "
                                  "no SDO answer): is it powered, is its node ID set to that, is the bus terminated?")
        elif n.jr3:
            report.clashes.append(f"{name}: node {axis.node_id} of the rig file is the JR3 board")
        elif n.profile is not None and n.profile != 402:
            report.clashes.append(f"{name}: node {axis.node_id} is a {PROFILES.get(n.profile, n.profile)}, "
                                  "not a CiA 402 drive")
    j = rig.jr3.node_id
    jn = nodes.get(j)
    if jn is not None and (jn.nmt_state or jn.device_type is not None):
        report.clashes.append(f"jr3: node {j} of the rig file is also a CANopen node ({jn.describe()}): the JR3's "
                              "CAN IDs overlap that node's PDO, SDO and heartbeat IDs; give them different numbers")
    for n, node in nodes.items():
        if node.jr3 and n != j:
            report.clashes.append(f"the JR3 board is on node {n}, the rig file says {j}")
        if n == rig.rig.master_node_id:
            report.clashes.append(f"node {n} is the controller's own heartbeat ID (rig.master_node_id)")
    if rig.jr3.node_id not in nodes or not nodes[rig.jr3.node_id].jr3:
        report.notes.append(f"jr3: node {j} not recognised (it sends nothing until started; "
                            "--ask-jr3 sends its get-state query)")


def scan(port: CanPort, bus: str, *, rig=None, listen_s: float = 1.0, sdo_timeout: float = 0.2,
         probe: bool = False, ask_jr3: bool = False, nmt_reset: bool = False) -> ScanReport:
    """Scan the bus behind ``port``; see the module docstring for what is sent when."""
    sent: list[tuple[int, bytes]] = []
    port.taps.append(lambda t, arb, data, rx: None if rx else sent.append((arb, data)))
    nodes: dict[int, Node] = {}
    bases = {fw.name: (fw.boot_up, fw.forces, fw.moments) for fw in FIRMWARES.values()}
    if rig is not None:  # the rig's firmware first: its map decides an ambiguous frame
        fw = firmware_named(rig.jr3.firmware)
        bases = {fw.name: (fw.boot_up, fw.forces, fw.moments), **bases}
    listener = _Listener(nodes, bases)
    port.subscribe(None, listener)
    if nmt_reset:
        nmt_command(port, "reset communication", 0)
    t0 = time.monotonic()
    port.wait_until(lambda: False, listen_s)
    listened = time.monotonic() - t0
    jr3_node = rig.jr3.node_id if rig is not None else None
    skip = {jr3_node, rig.rig.master_node_id if rig is not None else None}
    if probe:  # one SDO read of 0x1000 to every node ID at once; who answers is read in full below
        for n in range(1, 128):
            if n not in skip and n not in nodes:
                port.send(0x600 + n, PROBE_REQUEST)
        port.wait_until(lambda: False, max(sdo_timeout, 0.1))
    wanted = {n for n, node in nodes.items() if not node.jr3}
    if rig is not None:
        wanted |= {a.node_id for a in rig.axes.values()}
    for n in sorted(wanted - skip):
        node = nodes.setdefault(n, Node(n))
        _read_identity(port, node, sdo_timeout)
    if ask_jr3 and jr3_node is not None:
        _ask_jr3(port, nodes.setdefault(jr3_node, Node(jr3_node)), rig.jr3.firmware, rig.jr3.cutoff_hz,
                 max(sdo_timeout, 0.2))
    port.unsubscribe(None, listener)
    if rig is not None:
        for name, axis in rig.axes.items():
            if axis.node_id in nodes:
                nodes[axis.node_id].role = name
        if jr3_node in nodes:
            nodes[jr3_node].role = "jr3"
    report = ScanReport(bus, round(listened, 2), listener.frames, nodes, sent)
    if rig is not None:
        _rig_checks(report, rig)
    if not any(n.nmt_state for n in nodes.values()):
        report.notes.append("no heartbeat heard: drives send none until a controller sets 0x1017 (0 after "
                            "power-up); " + ("--probe SDO-reads every node ID" if not probe else "nodes found by SDO"))
    return report


def run_scan(cfg, bus: str, serve: bool = False, **kwargs) -> ScanReport:
    """Open ``bus`` and scan it; ``serve``: an emulated rig file's emulators serve it, here."""
    from hicdev.rig import EmulatedRig
    from hicdev.wire.bus import open_bus

    emu = EmulatedRig(cfg, bus_url=bus) if serve and cfg is not None and cfg.rig.emulated else None
    try:
        port = CanPort(open_bus(bus))
        try:
            return scan(port, bus, rig=cfg, **kwargs)
        finally:
            port.close()
    finally:
        if emu is not None:
            emu.close()
