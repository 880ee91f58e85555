"""The wrist-dyad rig from its rig files: schema errors, `hicdev run coupling` and `hicdev emulate wrist-dyad`,
the recording's channels, and issue 10's TRT-100 acceptance (the torque decoded from the raw CAN of a
recording matches the emulator's recorded ground truth within the sensor's noise, and saturates at its
capacity).
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from hicdev.cli import main
from hicdev.config import ConfigError, load_any_rig, load_rig, load_wrist_rig, parse_wrist_rig
from hicdev.coupling_session import run_coupling
from hicdev.recording import read_recording

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "rigs" / "wrist-dyad.toml"
CAPACITY, NOISE = 11.29, 0.01      # N m: TRT-100 100 lb-in (thesis 5.4.1); noise (assumed)
LSB = CAPACITY / 32767             # N m per analog input code


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_rig_files_of_the_wrist_rig_load_and_the_kinds_do_not_mix():
    for name in ("wrist-dyad", "wrist-dyad-real.example", "wrist-dyad-client"):
        cfg = load_any_rig(ROOT / "rigs" / f"{name}.toml")
        assert cfg.rig.kind == "wrist-dyad" and cfg.coupling.stiffness == 17.2
        assert cfg.handles["h1"].io_node_id == 21 and cfg.handles["h2"].encoder_node_id == 24
    assert load_wrist_rig(ROOT / "rigs" / "wrist-dyad-real.example.toml").rig.bus == "socketcan:can0"
    with pytest.raises(ConfigError, match="a wrist-dyad rig, not a linear-axes one"):
        load_rig(RIG)
    with pytest.raises(ConfigError, match="a linear-axes rig, not a wrist-dyad one"):
        load_wrist_rig(ROOT / "rigs" / "linear-axes.toml")


@pytest.mark.parametrize("edit, message", [
    (("torque_limit = 5.0", "torque_limit = 16.0"), "limits.torque_limit: 16.0 N m is beyond the peak current's 15 N m"),
    (("angle_range = [-1.0, 1.0]", "angle_range = [0.5, 1.0]"), "limits.angle_range: the angle range must be"),
    (("encoder_node_id = 24", "encoder_node_id = 21"), "handles: node ids must differ"),
    (("max_measured_torque = 10.0", "max_measured_torque = 11.29"), "must be below the sensor's capacity"),
    (("push_duration = 2.0", "push_duraton = 2.0"), "push_duraton: Extra inputs are not permitted (did you mean "
                                                    "push_duration?)"),
])
def test_bad_wrist_rig_files_get_one_line_naming_the_field(edit, message):
    text = RIG.read_text()
    assert edit[0] in text
    with pytest.raises(ConfigError) as err:
        parse_wrist_rig(text.replace(*edit), "wd.toml")
    assert message in str(err.value) and str(err.value).startswith("wd.toml: ")
    assert len(str(err.value).splitlines()) == 1


def test_run_coupling_records_its_channels_and_events(tmp_path):
    out = tmp_path / "c.mcap"
    res = invoke("run", "coupling", "--rig", RIG, "--duration", "1", "--lockstep", "--stiffness", "34.4",
                 "--out", out)
    assert res.exit_code == 0, res.output
    assert "coupling at 34.4 N m/rad" in res.output and "ran 1000 cycles" in res.output
    rec = read_recording(out)
    for topic in ("/wrist/encoders", "/wrist/torque", "/wrist/command", "/wrist/coupling", "/wrist/amplifiers",
                  "/wrist/truth"):
        assert len(rec.channels[topic]["t"]) == 1000, topic
    assert rec.units["/wrist/command"]["current1"] == "A"
    assert np.all(rec.channels["/wrist/coupling"]["stiffness"] == 34.4)
    assert np.all(rec.channels["/wrist/amplifiers"]["enable1"] == 1)
    # the commanded current times the torque constant is the commanded torque
    cmd = rec.channels["/wrist/command"]
    assert np.allclose(cmd["current1"] * 0.75, cmd["torque1"], atol=1e-6)
    assert [e["kind"] for e in rec.events] == ["rig.enabled", "rig.disabled"]
    assert invoke("run", "coupling", "--rig", RIG, "--duration", "1", "--lockstep", "--out", out).exit_code == 1


def test_run_coupling_bad_input_is_one_line_and_loses_nothing(tmp_path):
    out = tmp_path / "keep.mcap"
    out.write_bytes(b"precious")
    for args, msg in ((("--stiffness", "nan"), "--stiffness: must be a finite number"),
                      (("--duration", "-1"), "--duration: must be a finite number"),
                      (("--rig", ROOT / "rigs" / "linear-axes.toml"), "not a wrist-dyad one")):
        res = invoke("run", "coupling", "--lockstep", "--out", out, "--overwrite", *args)
        assert res.exit_code == 1 and msg in res.output, res.output
    assert out.read_bytes() == b"precious"


def test_emulate_wrist_dyad_serves_and_says_so():
    res = invoke("emulate", "wrist-dyad", "--duration", "0.2", "--bus", "virtual:emulate-wd")
    assert res.exit_code == 0, res.output
    assert "h1=io 21/encoder 22, h2=io 23/encoder 24" in res.output and "duration elapsed" in res.output


def _decoded_vs_truth(rec, io_id: int, handle: int):
    f = rec.frames.of_id(0x180 + io_id)
    codes = np.array([struct.unpack("<Bh", f.payload(i))[1] for i in range(len(f))])
    truth = rec.channels["/wrist/truth"]
    at = {round(t * 1e6): i for i, t in enumerate(truth["t"])}
    rows = [at[round(t * 1e6)] for t in f.t if round(t * 1e6) in at]  # the cycles both were recorded in
    keep = [round(t * 1e6) in at for t in f.t]
    return codes[keep] * LSB, truth[f"sensor{handle}"][rows]


def test_trt100_torque_from_the_raw_can_is_the_emulators_within_its_noise_and_saturates(tmp_path):
    cfg = load_wrist_rig(RIG).with_bus("virtual:trt100")
    parts = dict(cfg.emulator.participants)
    # h2 pushes back beyond the sensor's capacity from 1.5 s on: saturation (and the safety stop it causes)
    parts["h2"] = parts["h2"].model_copy(update={"push": -14.0, "push_start": 1.5, "push_duration": 1.0})
    cfg = cfg.model_copy(update={"emulator": cfg.emulator.model_copy(update={"participants": parts})})
    out = tmp_path / "trt.mcap"
    sess = run_coupling(cfg, 2.0, lockstep=True, out=out)
    assert sess.safety.stop is not None and sess.safety.stop.cause == "torque"
    rec = read_recording(out)
    for handle, io_id in ((1, 21), (2, 23)):
        measured, truth = _decoded_vs_truth(rec, io_id, handle)
        assert len(measured) >= 1500
        inside = np.abs(truth) < CAPACITY - 6 * NOISE
        err = measured[inside] - truth[inside]
        assert np.abs(err).max() <= 5 * NOISE + LSB
        assert np.std(err) == pytest.approx(NOISE, rel=0.15)  # the noise is the sensor's, not more or less
        assert abs(np.mean(err)) < 4 * NOISE / math.sqrt(len(err))  # unbiased
        beyond = truth < -CAPACITY - 6 * NOISE
        if handle == 2:
            assert beyond.sum() > 10
            assert np.all(measured[beyond] == -32767 * LSB)  # the capacity, exactly: the converter's end
        assert not np.any(np.abs(measured) > CAPACITY + 1e-12)


def test_lockstep_runs_are_bit_identical_for_a_seed_and_differ_for_another(tmp_path):
    cfg = load_wrist_rig(RIG)
    runs = []
    for k, seed in enumerate((3, 3, 4)):
        out = tmp_path / f"r{k}.mcap"
        run_coupling(cfg.with_bus(f"virtual:det-{k}"), 0.8, lockstep=True, seed=seed, out=out)
        f = read_recording(out).frames
        runs.append([(round(float(t) * 1e9), int(i), bytes(d[:n]), bool(r))
                     for t, i, d, n, r in zip(f.t, f.id, f.data, f.dlc, f.rx)])
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]  # the torque sensors' noise follows the seed


def test_lockstep_against_an_emulator_on_the_wall_clock_is_refused_before_anything_is_enabled(tmp_path):
    from hicdev.wrist_rig import EmulatedWristDyad

    cfg = load_wrist_rig(ROOT / "rigs" / "wrist-dyad-client.toml").with_bus("virtual:wall-clock-peer")
    emu = EmulatedWristDyad(cfg, lockstep=False)  # `hicdev emulate wrist-dyad` without --lockstep
    try:
        res = invoke("run", "coupling", "--rig", ROOT / "rigs" / "wrist-dyad-client.toml", "--bus",
                     "virtual:wall-clock-peer", "--lockstep", "--duration", "1", "--out", tmp_path / "x.mcap")
        assert res.exit_code == 1 and "runs in real time" in res.output, res.output
        assert all(h.io.digital_out == 0 for h in emu.handles)  # never enabled
        assert not (tmp_path / "x.mcap").exists()
    finally:
        emu.close()
