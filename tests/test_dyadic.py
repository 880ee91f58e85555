"""The dyadic tracking protocol on the emulated wrist rig (issue 11 items 3-4; docs/dyadic.md).

Quick runs use protocols/dyadic_tracking.toml shortened (2 s trials, one solo trial on
each side, one trial per block, 0.2 s rests) through the same engine, in lockstep.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from hicdev.cli import main
from hicdev.config import ConfigError, load_wrist_rig
from hicdev.display import scene as sc
from hicdev.experiment import dyadic as dyadic_engine
from hicdev.experiment.dyadic import read_resume_point, run_dyadic
from hicdev.experiment.dyadic_protocol import ALL_COMBINATIONS, expand_dyadic, load_dyadic, parse_dyadic
from hicdev.models import wrist
from hicdev.recording.reader import read_recording

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "rigs" / "wrist-dyad.toml"
PROTOCOL = ROOT / "protocols" / "dyadic_tracking.toml"
START_KEYS = {"t", "kind", "trial", "block", "trial_kind", "coupled", "scenario1", "scenario2", "condition1",
              "condition2"}
END_KEYS = {"t", "kind", "trial", "complete", "rmse1_deg", "rmse2_deg"}


def quick_text(**changes) -> str:
    values = {"trial_duration": "2.0", "rest": "0.2", "solo_before": "1", "solo_after": "1",
              "trials_per_block": "1", **changes}
    # without the protocol's own [calibration] (74 s of control time): tests that want one add it
    lines = [line for line in PROTOCOL.read_text().splitlines()
             if line.strip() not in ("[calibration]", 'protocol = "emg_calibration.toml"')]
    for key, value in values.items():
        hits = [i for i, line in enumerate(lines) if line.split("=")[0].strip() == key]
        assert len(hits) == 1, key
        lines[hits[0]] = f"{key} = {value}"
    return "\n".join(lines) + "\n"


def quick_protocol(folder: Path, **changes) -> Path:
    path = folder / "dyadic_quick.toml"
    path.write_text(quick_text(**changes))
    return path


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("dyadic")
    proto = quick_protocol(folder)
    run = run_dyadic(proto, load_wrist_rig(RIG), lockstep=True, seed=3, out=folder / "quick.mcap")
    assert run.completed, run.app.summary()
    return load_dyadic(proto), run, read_recording(folder / "quick.mcap")


# -- plan ------------------------------------------------------------------------
def test_the_plan_is_5_solo_4_blocks_of_10_with_each_combination_once_and_5_solo():
    proto = load_dyadic(PROTOCOL)
    plan = expand_dyadic(proto, 1)
    trials = plan.trials
    assert len(trials) == 50 and [t.trial for t in trials] == list(range(50))
    assert proto.task.trial_duration == 20.0
    for t in trials[:5] + trials[45:]:
        assert (t.kind, t.block, t.coupled, t.scenario1, t.scenario2) == ("solo", None, False, "clean", "clean")
    assert {t.condition1 for t in trials[:5]} == {"S1"} and {t.condition1 for t in trials[45:]} == {"S2"}
    combos = []
    for b in range(4):
        block = trials[5 + 10 * b:15 + 10 * b]
        assert {(t.block, t.kind, t.coupled) for t in block} == {(b, "interaction", True)}
        assert len({(t.scenario1, t.scenario2) for t in block}) == 1
        combos.append((block[0].scenario1, block[0].scenario2))
        letters = {"clean": "C", "noisy": "N"}
        for t in block:  # participant-specific: own scenario, then the partner's
            assert t.condition1 == letters[t.scenario1] + letters[t.scenario2]
            assert t.condition2 == letters[t.scenario2] + letters[t.scenario1]
    assert sorted(combos) == sorted(ALL_COMBINATIONS)
    starts = wrist.target_start_times()
    for t in trials:
        assert 0.0 <= t.t0 <= 20.0 and np.min(np.abs(starts - t.t0)) < 1e-12
        assert abs(float(wrist.multisine_target(t.t0))) < 1e-12  # theta_t(t0) = 0


def test_the_plan_follows_the_seed():
    proto = load_dyadic(PROTOCOL)
    assert expand_dyadic(proto, 5) == expand_dyadic(proto, 5)
    assert expand_dyadic(proto, 5).to_json() != expand_dyadic(proto, 6).to_json()
    orders = Counter(expand_dyadic(proto, s).block_order for s in range(480))
    assert len(orders) == 24  # every order of the four combinations occurs ...
    assert max(orders.values()) < 2.5 * 480 / 24  # ... none far more often than uniform
    firsts = Counter(o[0] for s, o in ((s, expand_dyadic(proto, s).block_order) for s in range(480)))
    assert all(80 <= n <= 160 for n in firsts.values()), firsts  # 120 expected each
    t0s = [t.t0 for s in range(40) for t in expand_dyadic(proto, s).trials]
    assert len(set(t0s)) == len(wrist.target_start_times())  # all 19 start times are drawn


# -- a run: events and channels ---------------------------------------------------
def test_events_follow_the_contract_and_the_plan(quick_run):
    proto, run, rec = quick_run
    plan = run.plan
    starts = [e for e in rec.events if e["kind"] == "trial_start"]
    ends = [e for e in rec.events if e["kind"] == "trial_end"]
    assert [set(e) for e in starts] == [START_KEYS] * len(plan.trials)
    assert [set(e) for e in ends] == [END_KEYS] * len(plan.trials)
    for e, t in zip(starts, plan.trials):
        assert {k: e[k] for k in START_KEYS - {"t", "kind"}} == t.start_fields()
    for s, e in zip(starts, ends):
        assert e["complete"] is True and e["trial"] == s["trial"]
        assert e["t"] - s["t"] == pytest.approx(2.0, abs=1e-6)
    cues = [e for e in rec.events if e["kind"] == "block_cue"]
    assert [c["block"] for c in cues] == [1, 2, 3] and {c["text"] for c in cues} == {proto.task.cue}
    for c in cues:  # before the block's first trial, in the rest
        first = next(s for s in starts if s["block"] == c["block"])
        assert 0 <= first["t"] - c["t"] <= 0.2 + 1e-6
    assert json.loads(rec.metadata["protocol"]["plan"]) == json.loads(plan.to_json())
    assert rec.metadata["protocol"]["interaction_model"] == "3"


def test_target_coupling_and_model_channels(quick_run):
    proto, run, rec = quick_run
    tgt, coup, enc = rec.channels["/wrist/target"], rec.channels["/wrist/coupling"], rec.channels["/wrist/encoders"]
    assert rec.units["/wrist/target"]["theta_t"] == "rad"
    starts = [e for e in rec.events if e["kind"] == "trial_start"]
    for s, t in zip(starts, run.plan.trials):
        sel = (tgt["t"] >= s["t"] - 1e-9) & (tgt["t"] < s["t"] + 2.0 - 1e-9)
        assert sel.sum() == 2000
        tt = tgt["t"][sel] - s["t"]
        np.testing.assert_allclose(tgt["theta_t"][sel], wrist.multisine_target(t.t0 + tt), atol=1e-9)
        cs = (coup["t"] > s["t"] + 0.01) & (coup["t"] < s["t"] + 1.99)
        assert set(coup["coupled"][cs].tolist()) == {1 if t.coupled else 0}
        if not t.coupled:
            assert np.all(coup["tau_vc1"][cs] == 0)
    outside = np.ones(len(coup["t"]), bool)
    for s in starts:
        outside &= ~((coup["t"] >= s["t"]) & (coup["t"] < s["t"] + 2.0))
    assert set(coup["coupled"][outside].tolist()) == {0}  # no spring in the rests
    assert len(tgt["t"]) == 2000 * len(starts)  # no target outside trials
    for i in (1, 2):
        m = rec.channels[f"/wrist/model{i}"]
        assert rec.units[f"/wrist/model{i}"]["k_w"] == "N m/rad"
        assert len(m["t"]) == 400 * len(starts)  # 200 Hz in trials
        assert np.all(m["k_w"] >= 2.0) and np.all(np.isfinite(m["e_sd"])) and np.all(m["e_sd"] > 0)
        # the participants track: RMSE within a few degrees, below the target's own RMS
        err = [e[f"rmse{i}_deg"] for e in rec.events if e["kind"] == "trial_end"]
        assert all(0.1 < x < 6.0 for x in err), err
    assert max(np.max(np.abs(enc["theta1"])), np.max(np.abs(enc["theta2"]))) < 0.6
    # each model heard its own scenario from its display: its estimate's SD is its own, by scenario and coupling
    for i in (1, 2):
        m = rec.channels[f"/wrist/model{i}"]
        sd = {}
        for s in starts:
            sel = (m["t"] >= s["t"]) & (m["t"] < s["t"] + 2.0)
            key = (s[f"scenario{i}"], s[f"scenario{3 - i}"] if s["coupled"] else None)
            sd.setdefault(key, set()).update(np.round(m["e_sd"][sel], 12).tolist())
        assert all(len(v) == 1 for v in sd.values()), sd  # the stationary filter: one SD per situation
        sd = {k: v.pop() for k, v in sd.items()}
        assert sd[("noisy", "clean")] > sd[("clean", "clean")] and sd[("noisy", "noisy")] > sd[("clean", "noisy")]
        assert sd[("clean", "clean")] < sd[("clean", None)]  # coupled: the haptic observation helps (eq. 5.30)


def test_the_rmse_shown_is_eq_5_36_of_the_recorded_error(quick_run):
    proto, run, rec = quick_run
    tgt, enc = rec.channels["/wrist/target"], rec.channels["/wrist/encoders"]
    idx = np.searchsorted(enc["t"], tgt["t"] - 1e-9)
    starts = [e for e in rec.events if e["kind"] == "trial_start"]
    ends = [e for e in rec.events if e["kind"] == "trial_end"]
    for s, e in zip(starts, ends):
        sel = (tgt["t"] >= s["t"] - 1e-9) & (tgt["t"] < e["t"] - 1e-9)
        for i in (1, 2):
            err = tgt["theta_t"][sel] - enc[f"theta{i}"][idx[sel]]
            assert e[f"rmse{i}_deg"] == pytest.approx(math.degrees(np.sqrt(np.mean(err ** 2))), rel=1e-9)


def test_each_display_records_its_own_feedback(quick_run):
    proto, run, rec = quick_run
    cfg = load_wrist_rig(RIG).display
    starts = [e for e in rec.events if e["kind"] == "trial_start"]
    ends = [e for e in rec.events if e["kind"] == "trial_end"]
    cue_t = {c["block"]: c["t"] for c in rec.events if c["kind"] == "block_cue"}
    for i in (1, 2):
        d = rec.channels[f"/wrist/display{i}"]
        assert rec.units[f"/wrist/display{i}"]["cursor_angle"] == "rad"
        for s, e in zip(starts, ends):
            sel = np.flatnonzero((d["t"] >= s["t"] - 1e-9) & (d["t"] < e["t"] - 1e-9))
            assert 119 <= len(sel) <= 121  # 60 Hz over 2 s
            scenario = s[f"scenario{i}"]
            for k in sel:
                assert d["mode"][k] == "trial" and d["scenario"][k] == scenario
                dots = json.loads(d["dots"][k])
                if scenario == "clean":  # one red dot on the arc at the target
                    assert len(dots) == 1
                    np.testing.assert_allclose(dots[0], sc.polar(cfg, cfg.arc_radius_m, d["target_angle"][k]),
                                               atol=1e-9)
                else:  # the cloud of 8 around the target (sigma_eta1 0.015 m radial, 5 SD)
                    assert len(dots) == 8 and len(json.loads(d["dot_ids"][k])) == 8
                    px, py = sc.pivot(cfg)
                    r = np.hypot(np.array(dots)[:, 0] - px, np.array(dots)[:, 1] - py)
                    assert np.all(np.abs(r - cfg.arc_radius_m) < 5 * 0.015)
            tgt = rec.channels["/wrist/target"]
            j = np.searchsorted(tgt["t"], d["t"][sel] - 1e-9)
            np.testing.assert_allclose(d["target_angle"][sel], tgt["theta_t"][j], atol=1e-12)
            after = np.flatnonzero((d["t"] >= e["t"] - 1e-9) & (d["t"] < e["t"] + 0.15))
            assert len(after) >= 1 and d["mode"][after[0]] == "idle"
            assert d["rmse_deg"][after[0]] == pytest.approx(e[f"rmse{i}_deg"], rel=1e-9)
            assert np.all(np.isnan(d["frame_time_s"][sel]))  # lockstep: nothing drawn, no wall times
        for block, t in cue_t.items():
            k = np.flatnonzero(d["t"] >= t - 1e-9)[0]
            assert d["cue"][k] == proto.task.cue


def test_lockstep_runs_are_identical(quick_run, tmp_path):
    proto, run, rec = quick_run
    run2 = run_dyadic(quick_protocol(tmp_path), load_wrist_rig(RIG), lockstep=True, seed=3, out=tmp_path / "b.mcap")
    rec2 = read_recording(run2.out)
    for topic in ("/wrist/encoders", "/wrist/target", "/wrist/model1", "/wrist/display2", "/wrist/command"):
        for f, v in rec.channels[topic].items():
            assert np.array_equal(v, rec2.channels[topic][f]) or (
                v.dtype.kind == "f" and np.array_equal(v, rec2.channels[topic][f], equal_nan=True)), (topic, f)
    assert [e for e in rec.events] == [e for e in rec2.events]


# -- resume ------------------------------------------------------------------------
def test_a_session_killed_in_trial_3_resumes_at_trial_3_in_the_planned_order(tmp_path):
    proto = quick_protocol(tmp_path)
    first, second = tmp_path / "part1.mcap", tmp_path / "part2.mcap"
    child = textwrap.dedent(f"""
        import os, signal
        from hicdev.config import load_wrist_rig
        from hicdev.experiment import dyadic

        class Killing(dyadic.SeeingParticipant):
            def instruct(self, instruction):
                super().instruct(instruction)
                if instruction.get("event") == "trial_start" and self.inner._trials == 4:  # trial 3 (0-based)
                    os.kill(os.getpid(), signal.SIGKILL)

        real = dyadic.SeeingParticipant
        def make(proto, cfg, seed, interaction=None):
            return [Killing(p.inner, p.inertia) for p in real_make(proto, cfg, seed, interaction)]
        real_make = dyadic.emulated_participants
        dyadic.emulated_participants = make
        dyadic.run_dyadic({str(proto)!r}, load_wrist_rig({str(RIG)!r}), lockstep=True, seed=4, out={str(first)!r})
    """)
    proc = subprocess.run([sys.executable, "-c", child], capture_output=True, text=True, timeout=300)
    assert proc.returncode == -9, proc.stderr[-2000:]
    rec1 = read_recording(first)
    done1 = [e["trial"] for e in rec1.events if e["kind"] == "trial_end" and e["complete"]]
    assert done1 == [0, 1, 2]
    rp = read_resume_point(first)
    assert (rp.next_trial, rp.part, rp.seed) == (3, 2, 4)
    from hicdev.experiment.dyadic import resume_command
    run1 = type("Run", (), {"out": str(first), "part": 1, "plan": expand_dyadic(load_dyadic(proto), 4),
                            "session": type("S", (), {"lockstep": True, "config": load_wrist_rig(RIG)})})()
    assert resume_command(run1, str(RIG), str(proto)).endswith(
        f"--lockstep --seed 4 --resume {first} --out {tmp_path / 'part1-part2.mcap'}")

    run2 = run_dyadic(proto, load_wrist_rig(RIG), lockstep=True, resume=first, out=second)
    assert run2.completed
    rec2 = read_recording(second)
    md1, md2 = rec1.metadata["protocol"], rec2.metadata["protocol"]
    assert (md2["first_trial"], md2["part"], md2["seed"]) == ("3", "2", "4")
    assert md2["session_id"] == md1["session_id"] and md2["plan"] == md1["plan"]
    plan = expand_dyadic(load_dyadic(proto), 4)
    recorded = [e for e in rec1.events if e["kind"] == "trial_start" and e["trial"] in done1] + \
               [e for e in rec2.events if e["kind"] == "trial_start"]
    assert [{k: e[k] for k in START_KEYS - {"t", "kind"}} for e in recorded] == [t.start_fields() for t in plan.trials]
    from hicdev.analysis.tracking import analyze_paths
    res = analyze_paths([first, second], steady_from=1.0)
    assert sum(v["trials"] for v in res["conditions"].values()) == 2 * len(plan.trials)  # both parts, all trials
    with pytest.raises(ConfigError, match="nothing to resume"):
        run_dyadic(proto, load_wrist_rig(RIG), lockstep=True, resume=second, out=tmp_path / "part3.mcap")


# -- refusals ------------------------------------------------------------------------
@pytest.mark.parametrize("change, message", [
    ({"trial_duration": "-1"}, "task.trial_duration: Input should be greater than 0"),
    ({"combinations": '[["clean", "clean"], ["clean", "clean"]]'}, "task.combinations: combinations "
                                                                     "repeat"),
    ({"combinations": '[["clean", "fuzzy"]]'}, "task.combinations.0.1: Input should be 'clean' or 'noisy'"),
    ({"interaction": '"4"'}, "emulated.interaction: interaction must be one of 1, 2a, 2b, 3"),
    ({"cue": '""'}, "task.cue: String should have at least 1 character"),
])
def test_bad_protocol_files_are_refused_in_one_line(change, message):
    with pytest.raises(ConfigError) as exc:
        parse_dyadic(quick_text(**change), "x.toml")
    assert str(exc.value).startswith("x.toml: ") and message in str(exc.value) and "\n" not in str(exc.value)


def test_unknown_keys_bad_toml_and_a_missing_calibration_file_are_refused():
    with pytest.raises(ConfigError, match=r"x.toml: task.trials: Extra inputs are not permitted"):
        parse_dyadic(quick_text().replace("[task]\n", "[task]\ntrials = 3\n"), "x.toml")
    with pytest.raises(ConfigError, match="x.toml: not valid TOML"):
        parse_dyadic("[task\n", "x.toml")
    with pytest.raises(ConfigError, match=r"calibration.protocol: .*nope.toml does not exist"):
        parse_dyadic(quick_text() + '[calibration]\nprotocol = "nope.toml"\n', str(PROTOCOL))


def test_resume_refuses_another_protocol_seed_time_base_or_the_same_out(tmp_path):
    cfg = load_wrist_rig(RIG)
    proto = quick_protocol(tmp_path)
    part = run_dyadic(proto, cfg, seed=3, out=tmp_path / "part.mcap", max_trials=1).out
    other = tmp_path / "other.toml"
    other.write_text(quick_text(rest="0.3"))
    for kwargs, message in (({"proto": other}, "this is not the protocol of the session"),
                            ({"seed": 9}, "differs from the session's seed 3"),
                            ({"lockstep": False}, "ran in lockstep; it cannot go on in real time"),
                            ({"out": part}, "is the recording being resumed")):
        args = {"proto": proto, "out": tmp_path / "x.mcap", **kwargs}
        with pytest.raises(ConfigError, match=message):
            run_dyadic(args.pop("proto"), cfg, resume=part, **args)
        assert not (tmp_path / "x.mcap").exists()
    lin = ROOT / "rigs" / "linear-axes.toml"
    res = CliRunner().invoke(main, ["run", "dyadic_tracking", "--rig", str(lin), "--lockstep", "--no-record"])
    assert res.exit_code == 1 and "a dyadic protocol runs on the dual wrist rig" in res.output, res.output
    res = CliRunner().invoke(main, ["run", "static_posture", "--rig", str(RIG), "--lockstep", "--no-record"])
    assert res.exit_code == 1 and "the wrist rig runs dyadic protocols" in res.output, res.output


# -- the calibration hook ----------------------------------------------------------
class HoldPhase:
    """A phase of the contract's interface: holds both handles at zero torque for 0.1 s."""

    def __init__(self, session, proto_path, *, display, emit):
        self.session, self.path, self.displays, self.emit = session, Path(proto_path), display, emit
        self.cycles, self.done = 0, False

    def cycle(self, t, stopped):
        if self.cycles == 0:
            self.emit(t, "calibration.start", {"file": self.path.name})
        for act in self.session.rig.actuators:
            act.set_torque(0.0)
            act.write()
        self.cycles += 1
        self.done = self.cycles >= 100

    def summary(self):
        return {"cycles": self.cycles, "file": self.path.name}


def test_the_calibration_phase_runs_before_the_first_trial(tmp_path, monkeypatch):
    (tmp_path / "cal.toml").write_text("# the phase's own file\n")
    proto = tmp_path / "dyadic_quick.toml"
    proto.write_text(quick_text(solo_after="0", combinations='[["clean", "noisy"]]')
                     + '[calibration]\nprotocol = "cal.toml"\n')
    cfg = load_wrist_rig(RIG)
    monkeypatch.setattr(dyadic_engine, "CALIBRATION_CLASS", "NoSuchPhase")  # a hicdev without the phase
    with pytest.raises(ConfigError, match="no calibration phase"):
        run_dyadic(proto, cfg, out=tmp_path / "refused.mcap")
    assert not (tmp_path / "refused.mcap").exists()  # refused before bring-up: no recording
    run = run_dyadic(proto, cfg, out=tmp_path / "cal.mcap", phase_class=HoldPhase)
    assert run.completed
    rec = read_recording(run.out)
    kinds = [e["kind"] for e in rec.events]
    assert kinds.index("calibration.start") < kinds.index("trial_start")
    first = next(e for e in rec.events if e["kind"] == "trial_start")
    assert first["t"] == pytest.approx(0.099 + 0.2 + 0.001, abs=2e-3)
    assert rec.metadata["calibration"] == {"cycles": "100", "file": "cal.toml"}


def test_the_emg_calibration_runs_first_and_the_emulated_participants_produce_its_torques(tmp_path):
    """The protocol's own phase (issue 12): the rig holds, each participant makes the shown torque, then trial 1."""
    cal = (ROOT / "protocols" / "emg_calibration.toml").read_text()
    for key, value in (("torques_nm", "[2.0]"), ("hold_s", "1.5"), ("rest_s", "0.5"), ("lead_in_s", "0.5"),
                       ("fit_window_s", "[0.5, 1.5]")):
        cal = "\n".join(f"{key} = {value}" if line.split("=")[0].strip() == key else line
                        for line in cal.splitlines())
    (tmp_path / "cal.toml").write_text(cal + "\n")
    proto = tmp_path / "dyadic_quick.toml"
    proto.write_text(quick_text(solo_after="0", combinations='[["clean", "noisy"]]')
                     + '[calibration]\nprotocol = "cal.toml"\n')
    run = run_dyadic(proto, load_wrist_rig(RIG), out=tmp_path / "cal.mcap", seed=2)
    assert run.completed
    rec = read_recording(run.out)
    first = next(e for e in rec.events if e["kind"] == "trial_start")
    assert first["t"] > 0.5 + 2 * (1.5 + 0.5)  # lead-in, a flexion and an extension with their rests
    assert "calibration" in rec.metadata
    torque = rec.channels["/wrist/torque"]
    held = (torque["t"] > 0.5 + 1.0) & (torque["t"] < 0.5 + 1.5)  # the flexion's hold, the torque risen
    assert np.mean(np.abs(torque["measured1"][held])) == pytest.approx(2.0, rel=0.15)
    assert np.mean(np.abs(torque["measured2"][held])) == pytest.approx(2.0, rel=0.15)


# -- the command line ---------------------------------------------------------------
def test_hicdev_run_and_analyze_tracking(tmp_path):
    proto = quick_protocol(tmp_path, combinations='[["noisy", "clean"]]', solo_after="0")
    out = tmp_path / "cli.mcap"
    res = CliRunner().invoke(main, ["run", str(proto), "--rig", str(RIG), "--lockstep", "--seed", "2",
                                    "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "2 trials completed" in res.output and out.exists()
    res = CliRunner().invoke(main, ["analyze", "tracking", str(out), "--json", "--from", "1",
                                    "--report", str(tmp_path / "rep")])
    assert res.exit_code == 0, res.output
    got = json.loads(res.output)
    assert got["interaction_model"] == "3" and set(got["conditions"]) == {"S1", "NC", "CN"}
    assert set(got["conditions"]["NC"]) >= {"abs_error_deg", "k_w_mean", "k_w_max"}
    assert sorted(p.name for p in (tmp_path / "rep").iterdir()) == [
        "abs_error.png", "abs_error_time.png", "abs_error_trials.png", "k_w.png", "k_w_time.png"]
    res = CliRunner().invoke(main, ["analyze", "tracking", str(out)])
    assert res.exit_code == 1 and "no samples after t = 10 s in trials of 2 s" in res.output
