"""The EMG calibration (thesis 5.4.2) and the coactivation analysis over recordings (5.4.4), issue 12.

The wrist participant's isometric mode; `hicdev run` of a (trimmed) calibration protocol on the emulated
wrist rig in lockstep, the rig holding both handles while the emulated participants produce the shown
torques; `hicdev analyze emg-calibration` recovering the emulator's true gains; and
`hicdev analyze coactivation` on a recording with the dyadic protocol's trial events (written here
through the real rig and recorder: calibration first, then trials in the four conditions).
The full protocol's acceptance (within 5 % on several seeds) is bench/bench_emg_calibration.py.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from hicdev.cli import main
from hicdev.config import ConfigError, load_wrist_rig
from hicdev.experiment.emg_calibration import EmgCalibrationPhase, calibration_participants, load_calibration
from hicdev.models.wrist_participant import WristParticipant
from hicdev.recording import read_recording

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "rigs" / "wrist-dyad.toml"
SHORT = """[calibration]
torques_nm = [1.0, 3.0]
hold_s = 2.0
rest_s = 0.5
lead_in_s = 0.3
fit_window_s = [0.5, 2.0]
"""


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_the_isometric_mode_produces_the_shown_torque_through_fcr_and_ecrl():
    p = WristParticipant(seed=1)
    p.reset(0.0, 0.0)
    p.instruct({"event": "isometric", "torque": -2.0})
    for k in range(1500):
        tau = p.step(k * 1e-3, 1e-3, 0.0, 0.0, 0.0, None)
    gt = p.ground_truth()
    assert tau == pytest.approx(-2.0, abs=1e-3) and gt["isometric"]
    assert gt["a_fcr"] + gt["a_ecrl"] == pytest.approx(tau)  # eq. 5.37: the net torque
    assert gt["a_fcr"] == pytest.approx(0.2) and gt["a_ecrl"] == pytest.approx(tau - 0.2)  # k_w_start x 0.1 coactivation
    p.instruct({"event": "isometric", "torque": None})  # rest
    for k in range(1500):
        tau = p.step(1.5 + k * 1e-3, 1e-3, 0.0, 0.0, 0.0, None)
    assert abs(tau) < 1e-3
    p.instruct({"event": "isometric_end"})
    assert p.step(3.0, 1e-3, 0.0, 0.0, 0.0, None) == 0.0 and "isometric" not in p.ground_truth()
    for bad in ({"event": "isometric", "torque": float("nan")}, {"event": "isometric", "torque": "2"},
                {"event": "isometric", "angle": 1.0}):
        with pytest.raises(ValueError):
            p.instruct(bad)


def test_bad_calibration_protocols_get_one_line_naming_the_field(tmp_path):
    for text, msg in (("[calibration]\ntorques_nm = [1, -2]\n", "each torque must be > 0"),
                      ("[calibration]\ntorques_nm = [1]\nfit_window_s = [1, 9]\n", "fit_window_s"),
                      ("[calibration]\ntorques_nm = [1]\nhold_time = 4\n", "hold_time")):
        f = tmp_path / "c.toml"
        f.write_text(text)
        with pytest.raises(ConfigError) as err:
            load_calibration(f)
        assert msg in str(err.value) and "\n" not in str(err.value).strip(), str(err.value)
    assert load_calibration(ROOT / "protocols" / "emg_calibration.toml").duration == pytest.approx(2 + 8 * 9)
    res = invoke("run", ROOT / "protocols" / "emg_calibration.toml", "--rig", RIG, "--lockstep", "--lsl",
                 "--out", tmp_path / "x.mcap")
    assert res.exit_code == 1 and "--lsl: not for the EMG calibration" in res.output
    res = invoke("run", f, "--rig", RIG, "--lockstep", "--out", tmp_path / "x.mcap")  # the last bad file
    assert res.exit_code == 1 and "hold_time" in res.output and not (tmp_path / "x.mcap").exists()


@pytest.fixture(scope="module")
def calibration(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal")
    proto = d / "cal.toml"
    proto.write_text(SHORT)
    out = d / "cal.mcap"
    res = invoke("run", proto, "--rig", RIG, "--lockstep", "--seed", "2", "--out", out)
    assert res.exit_code == 0, res.output
    assert "calibration: 4 holds" in res.output
    return out


def test_the_calibration_shows_holds_and_the_rig_holds_the_handles(calibration):
    rec = read_recording(calibration)
    kinds = [e["kind"] for e in rec.events]
    assert kinds[:3] == ["rig.enabled", "calibration_start", "calibration_hold"]
    assert kinds.count("calibration_hold") == 4 and kinds.count("calibration_rest") == 4
    assert "calibration_end" in kinds and "safety.stop" not in kinds
    holds = [e for e in rec.events if e["kind"] == "calibration_hold"]
    assert [h["torque_nm"] for h in holds] == [1.0, -1.0, 3.0, -3.0]
    tq, enc = rec.channels["/wrist/torque"], rec.channels["/wrist/encoders"]
    for h in holds:
        sel = (tq["t"] > h["t"] + 1.0) & (tq["t"] < h["t"] + 2.0)
        for i in (1, 2):  # the sensor measures the shown torque; the handle stays near its start angle
            assert np.mean(tq[f"measured{i}"][sel]) == pytest.approx(h["torque_nm"], abs=0.05)
            assert np.max(np.abs(enc[f"theta{i}"][sel])) < abs(h["torque_nm"]) / 40.0 + 0.01


def test_analyze_emg_calibration_recovers_the_true_gains_and_stores_them(calibration):
    res = invoke("analyze", "emg-calibration", calibration, "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.output.splitlines()[-1])
    for who in ("1", "2"):
        for m in ("FCR", "ECRL"):
            f = out["participants"][who]["muscles"][m]
            assert set(f) >= {"gain", "offset", "r2", "true_gain"}
            # a trimmed protocol (2 levels, 1.5 s windows): a looser bound than the full one's 5 %
            assert f["gain"] == pytest.approx(f["true_gain"], rel=0.12), (who, m, f)
    assert out["muscles"] == out["participants"]["1"]["muscles"]
    stored = Path(str(calibration) + ".emg-calibration.json")
    assert stored.exists() and json.loads(stored.read_text())["participants"]["2"]["muscles"]["ECRL"]["gain"] > 0
    text = invoke("analyze", "emg-calibration", calibration, "--no-store")
    assert text.exit_code == 0 and "participant 2 ECRL: gain" in text.output


def test_analyze_emg_calibration_of_a_recording_without_one_is_one_line(tmp_path):
    from hicdev.coupling_session import run_coupling

    out = tmp_path / "c.mcap"
    run_coupling(load_wrist_rig(RIG).with_bus("virtual:cal-none"), 0.3, lockstep=True, out=out)
    res = invoke("analyze", "emg-calibration", out)
    assert res.exit_code == 1 and "no EMG calibration in this recording" in res.output


# -- a recording with the dyadic protocol's events: calibration, then trials --------------------------------

# The contract names the trial kind "kind", which is the event kind of /events itself (Recorder.event(t, kind,
# **fields)): it cannot be a field; "trial_kind" here, and the analysis reads neither.
TRIALS = [  # (condition1, condition2, torque1, torque2): participant i holds torque_i through the trial
    ("CC", "CC", 1.0, 1.5), ("CN", "NC", 2.0, 0.5), ("NC", "CN", 0.5, 2.5), ("NN", "NN", -1.5, -1.0),
]
TRIAL_S, AFTER_S = 2.5, 1.0


def _dyadic_recording(out: Path, proto: Path, seed: int) -> None:
    from hicdev.controllers.coupling_app import CouplingApp
    from hicdev.controllers.virtual_coupling import VirtualCoupling
    from hicdev.coupling_session import bring_up, coupling_session

    cfg = load_wrist_rig(RIG).with_bus(f"virtual:dyadic-{seed}")
    sess = coupling_session(cfg, lockstep=True, out=out, participants=calibration_participants(cfg, seed))
    try:
        bring_up(sess)
        phase = EmgCalibrationPhase(sess, proto, display=None, emit=sess._event)
        target = sess.recorder.define_channel("/wrist/target", {"theta_t": "rad"}, "target angle")
        state = {"trial": -1, "t0": None}

        class App(CouplingApp):
            def cycle(self, t, stopped):
                if not phase.done:
                    phase.cycle(t, stopped)
                else:
                    trial_cycle(t)
                    if not stopped:
                        phase._hold()
                target.write(t, (0.0,))
                self._record(t, *self.encoders, *self.actuators)

        def trial_cycle(t):
            if state["t0"] is not None and t - state["t0"] < TRIAL_S:
                return
            k = state["trial"]
            if k >= 0:
                sess._event(t, "trial_end", {"trial": k, "complete": True, "rmse1_deg": None, "rmse2_deg": None})
            if k + 1 >= len(TRIALS):
                state["t0"] = float("inf")
                return
            c1, c2, tau1, tau2 = TRIALS[k + 1]
            sess._event(t, "trial_start", {"trial": k + 1, "block": 0, "trial_kind": "interaction", "coupled": True,
                                           "scenario1": "noisy" if c1[0] == "N" else "clean",
                                           "scenario2": "noisy" if c2[0] == "N" else "clean",
                                           "condition1": c1, "condition2": c2})
            for p, tau in zip(sess.rig.participant, (tau1, tau2)):
                p.instruct({"event": "isometric", "torque": tau})
            state["trial"], state["t0"] = k + 1, t

        app = App(sess.rig.encoders, sess.rig.actuators, VirtualCoupling(0.0, 5.0, coupled=False, period=1e-3),
                  sess.recorder)
        app.start()
        loop = sess.make_loop(app)
        loop.run(load_calibration(proto).duration + len(TRIALS) * TRIAL_S + 0.1, until=lambda: state["t0"] == float("inf"))
    finally:
        sess.close()


@pytest.fixture(scope="module")
def dyadic(tmp_path_factory):
    d = tmp_path_factory.mktemp("dyadic")
    proto = d / "cal.toml"
    proto.write_text(SHORT)
    out = d / "s1.mcap"
    _dyadic_recording(out, proto, seed=3)
    return out


def test_coactivation_trials_from_a_recording_are_torque_calibrated_activations(dyadic):
    from hicdev.analysis.coactivation import recording_trials

    df = recording_trials(dyadic, after=AFTER_S)
    assert len(df) == 2 * len(TRIALS)
    for k, (c1, c2, tau1, tau2) in enumerate(TRIALS):
        for who, cond, tau in (("1", c1, tau1), ("2", c2, tau2)):
            row = df[(df["trial"] == k) & (df["participant"] == f"s1:{who}")].iloc[0]
            assert row["condition"] == cond
            # |a_RA| = |a_FCR + a_ECRL| is the held torque (eq. 5.37), through the calibration's gains
            assert row["abs_a_ra"] == pytest.approx(abs(tau), rel=0.12), (k, who, row.to_dict())
            assert 0.0 < row["a_ca"] < 0.6 and row["abs_error_deg"] < 6.0


def test_analyze_coactivation_reads_recordings_into_the_anova(dyadic, tmp_path):
    twin = tmp_path / "s2.mcap"
    shutil.copy(dyadic, twin)
    res = invoke("analyze", "coactivation", dyadic, twin, "--json", "--after", AFTER_S, "--report", tmp_path / "r")
    assert res.exit_code == 0, res.output
    out = json.loads(res.output.splitlines()[-1])
    assert out["participants"] == 4 and set(out["conditions"]) == {"CC", "CN", "NC", "NN"}
    assert set(out["anova"]["a_ca"]) >= {"sphericity", "subject", "partner", "interaction"}
    assert (tmp_path / "r" / "a_ca.png").exists()
    # the normalised |a_RA| follows the held torques: CN (2.0, 2.5) above NC (0.5, 0.5)
    assert out["conditions"]["CN"]["a_ra"] > 2 * out["conditions"]["NC"]["a_ra"]
    # a stored calibration serves a recording without one; a wrong count of them is one line
    bad = invoke("analyze", "coactivation", dyadic, twin, "--calibration", "x.json")
    assert bad.exit_code == 1 and "give one per session" in bad.output
