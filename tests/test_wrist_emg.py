"""EMG in the wrist-rig session (issue 12): the [emg] table, samples on control time, raw and processed
channels, and bad serial input (corrupt bytes, a stalled port, a closed pty, a wrong baud rate), each
resynchronised or ending the session safely with the reason recorded and nothing recorded before lost.

Everything runs the real Cyton driver against the Cyton emulator over a pseudo-terminal, inside a
lockstep session of the emulated wrist rig; faults are the emulator's own (its wire faults, closing the
pty) or the line settings of the driver's port changed mid-run, switched on at a chosen control time.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hicdev.config import ConfigError, load_wrist_rig, parse_wrist_rig
from hicdev.coupling_session import run_coupling
from hicdev.devices import DeviceError
from hicdev.drivers.cyton import uv_per_count
from hicdev.recording import read_recording
from hicdev.wrist_emg import EXCHANGE_STEPS, STEP_S

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "rigs" / "wrist-dyad.toml"


def _cfg(bus: str):
    return load_wrist_rig(RIG).with_bus(bus)


def test_rig_files_name_the_emg_port_and_bad_emg_tables_get_one_line():
    cfg = load_wrist_rig(RIG)
    assert cfg.emg.port == "pty" and cfg.emg.fcr == (1, 3) and cfg.emg.ecrl == (2, 4)
    real = load_wrist_rig(ROOT / "rigs" / "wrist-dyad-real.example.toml")
    assert real.emg.port == "serial:/dev/ttyUSB0"
    text = RIG.read_text()
    for old, new, msg in (('fcr = [1, 3]', 'fcr = [1, 2]', "four different board channels"),
                          ('port = "pty"', 'port = "/dev/ttyUSB0"', "expected serial:PATH"),
                          ('gains = [24, 24, 24, 24, 24, 24, 24, 24]', 'gains = [24, 3, 24, 24, 24, 24, 24, 24]',
                           "emg.gains"),
                          ('emulated = true', 'emulated = false', '"pty" (the Cyton emulator) needs an emulated')):
        assert old in text
        with pytest.raises(ConfigError) as err:
            parse_wrist_rig(text.replace(old, new, 1), "w.toml")
        assert msg in str(err.value) and "\n" not in str(err.value), str(err.value)


def test_emg_samples_are_on_control_time_exactly_and_equal_what_the_emulator_generated(tmp_path):
    out = tmp_path / "e.mcap"
    emus = []

    def keep(sess):
        sess.rig.emg.emulator.record = True
        emus.append(sess.rig.emg.emulator)

    run_coupling(_cfg("virtual:emg-exact"), 1.0, lockstep=True, out=out, on_session=keep)
    # emg.wiring = "bipolar" (the default): the muscles' channels 1-4 with SRB2 open, the others as shipped
    assert emus[0].srb2.tolist() == [False] * 4 + [True] * 4
    rec = read_recording(out)
    raw, hist = rec.channels["/emg/raw"], emus[0].history()
    n = len(raw["t"])
    assert n == 249  # samples 0..248 are due by t = 0.999 s (sample k at (k + 1) / 250 s)
    assert np.array_equal(raw["index"], np.arange(n))
    assert np.allclose(raw["t"], (np.arange(n) + 1) / 250.0, rtol=0, atol=1e-9)
    assert np.allclose(hist["time"][:n], raw["t"], rtol=0, atol=1e-12)
    for ch in range(8):
        want = hist["counts"][:n, ch] * uv_per_count(24)
        assert np.allclose(raw[f"ch{ch + 1}"], want, rtol=1e-9, atol=1e-9), ch
    env = rec.channels["/emg/envelope"]
    assert set(env) >= {"t", "fcr1", "ecrl1", "fcr2", "ecrl2"} and rec.units["/emg/envelope"]["fcr1"] == "uV"
    assert np.allclose(np.diff(env["t"]), 0.01)
    assert rec.metadata["emg"]["emulated"] == "true" and "fcr1" in rec.metadata["emg"]["true_gain_nm_per_uv"]


def _fault_at(t_fault: float, fault):
    """on_session hook: ``fault(sess)`` once control time reaches t_fault (from the emulator's advance)."""
    def hook(sess):
        emu = sess.rig.emg.emulator
        real_advance = emu.advance
        fired = []

        def advance(t):
            if t >= t_fault and not fired:
                fired.append(t)
                fault(sess)
            return real_advance(t)

        emu.advance = advance
    return hook


def _sent_before(t_fault: float) -> int:
    """Samples the lockstep emulator wrote before a fault at the first exchange at or after t_fault (the
    session starts at 0; an exchange every EXCHANGE_STEPS steps; sample k is due at (k + 1) / 250 s)."""
    x = EXCHANGE_STEPS * STEP_S
    return round(250 * (math.ceil(t_fault / x - 1e-9) - 1) * x)


def _stopped_safely(rec, kind: str):
    stops = [e for e in rec.events if e["kind"] == "safety.stop"]
    assert len(stops) == 1 and f"emg: {kind}" in stops[0]["message"], stops
    dev = [e for e in rec.events if e["kind"] == f"device.{kind}"]
    assert dev and dev[0]["critical"] and dev[0]["device"] == "emg"
    amps, cmd = rec.channels["/wrist/amplifiers"], rec.channels["/wrist/command"]
    after = amps["t"] > stops[0]["t"] + 0.002
    assert after.any() and np.all(amps["enable1"][after] == 0) and np.all(amps["enable2"][after] == 0)
    assert np.all(cmd["current1"][cmd["t"] > stops[0]["t"] + 0.002] == 0)
    assert rec.events[-1]["kind"] == "rig.disabled"
    return stops[0]["t"]


def test_a_stalled_port_stops_the_session_safely_and_keeps_what_came_before(tmp_path):
    out = tmp_path / "stall.mcap"

    def stall(sess):
        sess.rig.emg.emulator.faults.stall = True

    sess = run_coupling(_cfg("virtual:emg-stall"), 3.0, lockstep=True, out=out, on_session=_fault_at(0.6, stall))
    rec = read_recording(out)
    t_stop = _stopped_safely(rec, "stalled")
    # Lockstep: the emulator writes at every EXCHANGE_STEPS-th step; the last write before the stall (at the
    # first exchange at or after 0.6 s) carried the samples up to its time, the last byte's time.
    exchange = EXCHANGE_STEPS * STEP_S
    raw = rec.channels["/emg/raw"]
    t_last = raw["t"][-1]
    assert 0.6 - exchange - 1e-9 < t_last < 0.6
    assert np.array_equal(raw["index"], np.arange(len(raw["t"])))  # every sample sent before the stall
    assert len(raw["t"]) == round(t_last * 250) == _sent_before(0.6)
    # stall_timeout_s (0.5 s) of control time after the last byte, found at the next exchange
    assert t_last + 0.5 <= t_stop <= t_last + 0.5 + exchange + 0.004
    env = rec.channels["/emg/envelope"]
    assert env["t"][-1] >= t_last - 0.01  # the envelope to the last 100 Hz point inside the samples
    assert sess.safety.stopped


def test_a_closed_pty_stops_the_session_safely_and_keeps_what_came_before(tmp_path):
    out = tmp_path / "closed.mcap"
    sess = run_coupling(_cfg("virtual:emg-closed"), 3.0, lockstep=True, out=out,
                        on_session=_fault_at(0.6, lambda s: s.rig.emg.emulator.close()))
    rec = read_recording(out)
    t_stop = _stopped_safely(rec, "port_closed")
    assert t_stop <= 0.65
    raw = rec.channels["/emg/raw"]
    assert len(raw["t"]) >= _sent_before(0.6) and np.array_equal(raw["index"], np.arange(len(raw["t"])))
    assert "/emg/envelope" in rec.channels and sess.safety.stopped


def test_a_wrong_baud_rate_mid_session_is_garbled_bytes_and_stops_the_session_safely(tmp_path):
    out = tmp_path / "baud.mcap"

    def rebaud(sess):
        sess.rig.emg.board._ser.baudrate = 57600  # the client's termios change; the board stays at 115200

    run_coupling(_cfg("virtual:emg-baud"), 3.0, lockstep=True, out=out, on_session=_fault_at(0.6, rebaud))
    rec = read_recording(out)
    t_stop = _stopped_safely(rec, "garbled")
    assert t_stop <= 0.6 + 0.5 + 0.05
    raw = rec.channels["/emg/raw"]
    n = _sent_before(0.6)
    assert np.all(np.diff(raw["index"]) >= 1) and np.allclose(raw["t"][:n], (np.arange(n) + 1) / 250)


def test_a_wrong_baud_rate_at_bring_up_is_one_line_and_nothing_is_enabled(tmp_path):
    text = RIG.read_text().replace("stall_timeout_s = 0.5", "stall_timeout_s = 0.5\nbaud = 57600", 1)
    cfg = parse_wrist_rig(text, "w.toml").with_bus("virtual:emg-baud0")
    out = tmp_path / "b0.mcap"
    with pytest.raises(DeviceError) as err:
        run_coupling(cfg, 1.0, lockstep=True, out=out)
    assert "emg: no reply ending in '$$$'" in str(err.value) and "115200 8-N-1" in str(err.value)
    assert not out.exists()  # no cycle ran: no recording, the amplifiers never enabled


def test_corrupt_bytes_resynchronise_and_the_session_goes_on(tmp_path):
    out = tmp_path / "corrupt.mcap"

    def corrupt(sess):
        sess.rig.emg.emulator.faults.corrupt = 2e-3

    sess = run_coupling(_cfg("virtual:emg-corrupt"), 2.0, lockstep=True, out=out,
                        on_session=_fault_at(0.4, corrupt))
    rec = read_recording(out)
    assert not sess.safety.stopped
    assert not [e for e in rec.events if e["kind"] == "safety.stop"]
    resyncs = [e for e in rec.events if e["kind"] == "device.resync"]
    assert resyncs and not resyncs[0]["critical"]
    raw = rec.channels["/emg/raw"]
    assert raw["t"][-1] >= 1.98 and np.all(np.diff(raw["index"]) >= 1)
    # every sample's time is its index's, gaps included
    assert np.allclose(raw["t"], (raw["index"] + 1) / 250.0, rtol=0, atol=1e-9)
    assert len(raw["t"]) >= 0.9 * 499


def test_lockstep_exchanges_every_few_steps_give_the_samples_of_an_exchange_every_step(tmp_path, monkeypatch):
    """EXCHANGE_STEPS only batches the pty exchange: with wrist-model participants (activations that
    change every step) the recorded samples are those of an exchange at every step, bit for bit."""
    import hicdev.wrist_emg as wrist_emg
    from hicdev.models.passive_wrist import PassiveWrist

    class Contracting(PassiveWrist):
        """A passive hand whose FCR and ECRL activations (N m) change with every cycle."""

        def step(self, t, dt, angle, velocity, coupling_torque, target):
            self.t = t
            return super().step(t, dt, angle, velocity, coupling_torque, target)

        def ground_truth(self):
            t = getattr(self, "t", 0.0)
            return {**super().ground_truth(), "a_fcr": 4.0 + 3.0 * math.sin(7.0 * t), "a_ecrl": 2.0 + t}

    def samples(steps: int, name: str):
        monkeypatch.setattr(wrist_emg, "EXCHANGE_STEPS", steps)
        cfg, out, acts = _cfg(f"virtual:emg-x{steps}"), tmp_path / f"{name}.mcap", []
        run_coupling(cfg, 1.5, lockstep=True, out=out, participants=[Contracting(), Contracting(push=0.5)],
                     on_session=lambda sess: acts.append(sess.rig.emg.activations))
        rows = np.array(acts[0]._rows)
        return read_recording(out).channels["/emg/raw"], rows

    every, rows1 = samples(1, "every")
    batched, rows4 = samples(EXCHANGE_STEPS, "batched")
    assert EXCHANGE_STEPS > 1 and np.ptp(rows1[:, 0]) > 0  # the activations changed during the run
    assert np.array_equal(rows1, rows4)
    assert len(every["t"]) == len(batched["t"]) == 374  # samples 0..373 are due by t = 1.499 s
    for key in every:
        assert np.array_equal(every[key], batched[key]), key
