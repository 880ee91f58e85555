"""Live view: a Foxglove WebSocket client and LSL inlets during lockstep runs.

foxglove-sdk 0.30 speaks the Foxglove WebSocket protocol under the subprotocol name
``foxglove.sdk.v1`` (it refuses the older ``foxglove.websocket.v1`` with HTTP 400): JSON
``serverInfo`` and ``advertise``, a JSON ``subscribe``, binary message data (opcode 1,
subscription id u32, log time u64 ns, payload).
"""

from __future__ import annotations

import json
import os
import struct
import threading
import time
from pathlib import Path

import pytest
from websockets.sync.client import connect

from hicdev.config import load_rig
from hicdev.live import LiveOptions, LiveTee
from hicdev.live.foxglove import LAYOUT
from hicdev.live.layout import build_layout
from hicdev.recording import read_recording
from hicdev.session import Session

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "rigs" / "linear-axes.toml"
SUBPROTOCOL = "foxglove.sdk.v1"


class FoxgloveClient:
    """The client side of the Foxglove WebSocket protocol v1: advertise, subscribe, binary message data."""

    def __init__(self, ws):
        self.ws = ws
        self.channels: dict[int, dict] = {}
        self.subs: dict[int, dict] = {}
        self.messages: list[tuple[str, int, dict]] = []
        self.stop = threading.Event()

    def wait_for_topics(self, topics: set[str], timeout: float = 10.0) -> None:
        end = time.monotonic() + timeout
        while not topics <= {c["topic"] for c in self.channels.values()}:
            self._handle(self.ws.recv(timeout=max(0.01, end - time.monotonic())))

    def _handle(self, msg) -> None:
        if isinstance(msg, str):
            m = json.loads(msg)
            if m["op"] == "advertise":
                for ch in m["channels"]:
                    self.channels[ch["id"]] = ch
            return
        if msg[0] == 0x01:  # message data: op, subscription id u32, log time u64, payload
            sub, t_ns = struct.unpack_from("<IQ", msg, 1)
            self.messages.append((self.subs[sub]["topic"], t_ns, json.loads(msg[13:])))

    def subscribe_all(self) -> None:
        subs = []
        for i, ch in enumerate(self.channels.values()):
            self.subs[i + 1] = ch
            subs.append({"id": i + 1, "channelId": ch["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def receive_until_stopped(self) -> None:
        while not self.stop.is_set():
            try:
                self._handle(self.ws.recv(timeout=0.1))
            except TimeoutError:
                continue
            except Exception:
                return


def test_a_foxglove_client_receives_the_recordings_topics_and_messages_live(tmp_path):
    out = tmp_path / "live.mcap"
    sess = Session(load_rig(RIG), lockstep=True, seed=2, out=out, live=LiveOptions("127.0.0.1", 0))
    client_thread = None
    try:
        pub = sess.live.publishers[0]
        assert pub.port > 0 and pub.url.startswith("ws://127.0.0.1:")
        sess.bring_up()
        app = sess.admittance_app()
        app.start()
        loop = sess.make_loop(app)
        ws = connect(pub.url, subprotocols=[SUBPROTOCOL], max_size=None).__enter__()
        client = FoxgloveClient(ws)
        client.wait_for_topics({"/axes", "/force", "/admittance", "/events", "/can/frames"})
        # the same schemas as the recording: jsonschema, with units per field
        by_topic = {c["topic"]: c for c in client.channels.values()}
        force_schema = json.loads(by_topic["/force"]["schema"])
        assert by_topic["/force"]["encoding"] == "json" and by_topic["/force"]["schemaEncoding"] == "jsonschema"
        assert force_schema["properties"]["fx"]["unit"] == "N"
        client.subscribe_all()
        client_thread = threading.Thread(target=client.receive_until_stopped, daemon=True)
        client_thread.start()
        # The server takes the subscription in its own time: run until the messages come (or 10 s).
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            sess.event("test.mark", n=1)
            loop.run(0.2)
            time.sleep(0.05)
            if {"/force", "/axes", "/events"} <= {m[0] for m in client.messages} and loop.t >= 1.0:
                break
    finally:
        sess.close()
        if client_thread is not None:
            client.stop.set()
            client_thread.join(2)
            client.ws.close()
    got = {}
    for topic, t_ns, body in client.messages:
        got.setdefault(topic, []).append((t_ns, body))
    assert {"/force", "/axes", "/admittance", "/events", "/can/frames"} <= set(got)
    assert any(b == {"kind": "test.mark", "n": 1} for _, b in got["/events"])
    # decoded messages equal the recording's samples at the same control time
    rec = read_recording(out)
    force = rec.channels["/force"]
    index = {round(t * 1e9): i for i, t in enumerate(force["t"])}
    t0 = pub.t0_ns
    matched = 0
    for t_ns, body in got["/force"]:
        i = index[t_ns - t0]
        assert set(body) == {"fx", "fy", "fz", "mx", "my", "mz"}
        assert body["fx"] == pytest.approx(force["fx"][i], rel=1e-11, abs=1e-12)
        matched += 1
    assert matched > 100
    frames = got["/can/frames"][0][1]
    assert set(frames) == {"t_ns", "id", "data", "rx"} and len(frames["id"]) == len(frames["data"]) > 0
    assert sess.live.dropped_batches == 0 and not sess.live.errors


def test_the_live_tee_drops_and_counts_when_its_publisher_is_behind():
    release = threading.Event()

    class Stuck:
        def add_channel(self, *a):
            pass

        def publish(self, batch):
            release.wait(10)

        def close(self):
            pass

    tee = LiveTee(None, [Stuck()], interval=0.0005, max_queue=2)
    ch = tee.define_channel("/x", {"a": "m"})
    t0 = time.perf_counter()
    for k in range(50):
        ch.write(k * 1e-3, (float(k),))
        tee.tick(k * 1e-3)
    assert time.perf_counter() - t0 < 1.0  # never waited for the stuck publisher
    assert tee.dropped_batches >= 45 and tee.dropped_messages == tee.dropped_batches
    release.set()
    tee.close()


def test_the_shipped_foxglove_layout_is_the_built_one_and_names_recorded_topics(tmp_path):
    shipped = LAYOUT.read_text()
    assert json.loads(shipped) == json.loads(build_layout())
    values = []

    def walk(node):
        if isinstance(node, dict):
            if "value" in node and isinstance(node["value"], str):
                values.append(node["value"])
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(json.loads(shipped))
    rec_path = tmp_path / "r.mcap"
    from hicdev.session import run_admittance

    run_admittance(load_rig(RIG), 0.05, lockstep=True, seed=1, out=rec_path)
    rec = read_recording(rec_path)
    for v in values:
        topic, field = v.rsplit(".", 1)
        if topic == "/events":
            assert field in ("kind", "trial")
        else:
            assert field in rec.units[topic], v
    assert {"/force.fx", "/axes.x1", "/axes.target1", "/events.kind", "/events.trial"} <= set(values)


def test_lsl_inlets_receive_samples_with_channel_metadata_and_events_as_markers(tmp_path):
    import pylsl

    from hicdev.live.lsl import EVENTS_STREAM

    out = tmp_path / "lsl.mcap"
    sess = Session(load_rig(RIG), lockstep=True, seed=4, out=out, lsl=True)
    try:
        pub = sess.live.publishers[0]
        sess.bring_up()
        app = sess.admittance_app()
        app.start()
        loop = sess.make_loop(app)
        inlets = {}
        for name, outlet in [("hicdev.force", pub._outlets["/force"][0]), ("hicdev.axes", pub._outlets["/axes"][0]),
                             (EVENTS_STREAM, pub._events)]:
            uid = outlet.get_info().uid()
            found = [i for i in pylsl.resolve_byprop("name", name, minimum=1, timeout=5.0) if i.uid() == uid]
            assert found, f"no LSL stream {name} with uid {uid}"
            inlets[name] = pylsl.StreamInlet(found[0], max_chunklen=0, recover=False)
            inlets[name].open_stream(timeout=5.0)
        time.sleep(0.2)
        sess.event("test.mark", n=2)
        loop.run(0.5)
        force, force_t = _drain(inlets["hicdev.force"])
        axes, _ = _drain(inlets["hicdev.axes"])
        markers, _ = _drain(inlets[EVENTS_STREAM])
        force_info = inlets["hicdev.force"].info(timeout=5.0)
        axes_info = inlets["hicdev.axes"].info(timeout=5.0)
    finally:
        sess.close()
    assert len(force) >= 400 and len(force[0]) == 6
    assert len(axes[0]) == 6  # x1, x2, v1, v2, target1, target2 (statuswords are states, not samples)
    rec = read_recording(out)
    fx = list(rec.channels["/force"]["fx"])
    # the inlet's samples are the recorded ones, in order (a contiguous run of them)
    i = fx.index(force[0][0])
    assert [s[0] for s in force] == pytest.approx(fx[i:i + len(force)], rel=1e-12)
    assert force_t[1] - force_t[0] == pytest.approx(1e-3, abs=1e-6)  # stamped with control time
    assert force_info.type() == "Force" and force_info.nominal_srate() == 1000.0

    def channels(info):
        ch = info.desc().child("channels").child("channel")
        out = []
        while not ch.empty():
            out.append((ch.child_value("label"), ch.child_value("unit"), ch.child_value("type")))
            ch = ch.next_sibling()
        return out

    assert channels(force_info) == [("fx", "N", "Force"), ("fy", "N", "Force"), ("fz", "N", "Force"),
                                    ("mx", "N m", "Torque"), ("my", "N m", "Torque"), ("mz", "N m", "Torque")]
    assert channels(axes_info)[0] == ("x1", "m", "Position") and channels(axes_info)[2] == ("v1", "m/s", "Velocity")
    kinds = [json.loads(m[0])["kind"] for m in markers]
    assert "test.mark" in kinds and json.loads(markers[kinds.index("test.mark")][0]) == {"kind": "test.mark", "n": 2}


def _drain(inlet):
    """Pull until nothing more arrives for a while (the outlets push on the live thread)."""
    samples, stamps = [], []
    quiet_since = time.monotonic()
    while time.monotonic() - quiet_since < 0.3:
        got, ts = inlet.pull_chunk(timeout=0.0)
        if got:
            samples += got
            stamps += ts
            quiet_since = time.monotonic()
        time.sleep(0.02)
    return samples, stamps


def test_run_live_on_the_command_line_says_where_to_connect_and_refuses_a_bad_address(tmp_path):
    from click.testing import CliRunner

    from hicdev.cli import main

    out = tmp_path / "cli.mcap"
    res = CliRunner().invoke(main, ["run", "admittance", "--rig", str(RIG), "--lockstep", "--duration", "0.1",
                                    "--out", str(out), "--live", "127.0.0.1:0", "--lsl"])
    assert res.exit_code == 0, res.output
    assert "live view: open Foxglove, connect to ws://127.0.0.1:" in res.output
    assert "foxglove-layout.json" in res.output and out.stat().st_size > 0
    bad = CliRunner().invoke(main, ["run", "admittance", "--rig", str(RIG), "--lockstep", "--live", "host:port"])
    assert bad.exit_code == 1 and "give [HOST:]PORT" in bad.output  # usage errors exit 1 (README)


def test_a_protocol_session_streams_its_trial_and_phase_events(tmp_path, monkeypatch):
    from hicdev.experiment.engine import run_protocol
    from hicdev.experiment.schema import parse_protocol
    from test_analyze_cli import ARM_RIG, DYNAMIC

    seen = []

    class Watch:  # a publisher beside Foxglove: what the live thread hands out
        def add_channel(self, topic, fields, description):
            seen.append(("channel", topic))

        def publish(self, batch):
            seen.extend(("event", kind, fields.get("trial")) for _, kind, fields in batch.events)

        def close(self):
            pass

    real = Session._live_publishers

    def with_watch(self, live, lsl):  # the Foxglove server as usual, and a watching publisher beside it
        return [*real(self, live, lsl), Watch()]

    monkeypatch.setattr(Session, "_live_publishers", with_watch)
    run = run_protocol(parse_protocol(DYNAMIC, "d.toml"), load_rig(ARM_RIG), lockstep=True, seed=3,
                       out=tmp_path / "p.mcap", max_trials=1, live=LiveOptions("127.0.0.1", 0))
    assert run.session.live.errors == [] and run.session.live.published_batches > 0
    assert ("channel", "/axes") in seen
    kinds = [(k, trial) for tag, k, trial in (e for e in seen if e[0] == "event")]
    assert ("trial.start", 1) in kinds and any(k.startswith("phase.") and t == 1 for k, t in kinds)


def test_a_live_port_in_use_is_one_line_and_leaves_no_recording(tmp_path):
    from click.testing import CliRunner

    from hicdev.cli import main

    sess = Session(load_rig(RIG), lockstep=True, out=None, live=LiveOptions("127.0.0.1", 0))
    try:
        port = sess.live.publishers[0].port
        out = tmp_path / "never.mcap"
        res = CliRunner().invoke(main, ["run", "admittance", "--rig", str(RIG), "--lockstep", "--duration", "0.1",
                                        "--out", str(out), "--live", f"127.0.0.1:{port}"])
    finally:
        sess.close()
    assert res.exit_code == 1 and "cannot start the Foxglove WebSocket server on 127.0.0.1:" in res.output
    assert "Traceback" not in res.output and not out.exists()


def test_the_live_views_process_serves_outside_the_controller_and_exits_when_the_controller_is_killed():
    import signal
    import subprocess
    import sys

    from test_emulator_process import gone

    sess = Session(load_rig(RIG), lockstep=True, out=None, live=LiveOptions("127.0.0.1", 0))
    try:
        pub = sess.live.publishers[0]
        assert pub.direct and pub._proc.pid != os.getpid()  # the Foxglove server is not in this process
        assert sess.live._thread is None  # and no publishing thread here either
    finally:
        sess.close()
    assert gone(pub._proc.pid, 5)
    code = ("import time\n"
            "from hicdev.live.process import FoxgloveProcess\n"
            "from hicdev.live import LiveOptions\n"
            "p = FoxgloveProcess(LiveOptions('127.0.0.1', 0))\n"
            "print(p._proc.pid, flush=True)\n"
            "time.sleep(60)\n")
    ctl = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        child = int(ctl.stdout.readline())
        ctl.send_signal(signal.SIGKILL)
        ctl.wait(10)
        assert gone(child, 10), f"live view process {child} outlived its killed controller"
    finally:
        if ctl.poll() is None:
            ctl.kill()
            ctl.wait()
