"""Running protocols: the trial state machine on its own, then short protocols end to end in lockstep
on rigs/linear-axes.toml (drivers against the emulated rig over the lockstep bus), Ctrl-C and resume."""

from __future__ import annotations

import math
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from hicdev.config import ConfigError, load_rig
from hicdev.experiment.engine import perturbation_profiles, run_protocol
from hicdev.experiment.plan import Trial, expand
from hicdev.experiment.schema import parse_protocol
from hicdev.experiment.trial import TrialMachine
from hicdev.recording.reader import read_recording

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "rigs" / "linear-axes.toml"
ORIGIN = (0.0, 0.45)
DT = 1e-3

DYNAMIC_SHORT = """
[protocol]
name = "dynamic_short"
[task]
kind = "dynamic"
start = [0.0, 0.30]
goal = [0.0, 0.55]
blocks = 1
trials_per_block = 3
perturbed_per_block = 1
movement_duration = 1.0
beep_at = 1.0
wait = [0.2, 0.3]
movement_timeout = 2.0
hold_at_goal = 0.1
goal_tolerance = 0.01
goal_speed = 0.05
[perturbation]
kind = "force"
amplitude = 20.0
T_rho1 = 0.070
T_pert = 0.175
onset_x2 = 0.40
angles_deg = [60]
[moves]
speed = 0.3
min_duration = 0.3
settle = 0.1
"""

STATIC_SHORT = """
[protocol]
name = "static_short"
[task]
kind = "static"
positions = [[0.0, 0.45], [0.05, 0.45]]
wait = [0.2, 0.4]
after = 0.1
[perturbation]
kind = "position"
amplitude = 0.008
T_rho1 = 0.160
T_pert = 0.400
angles_deg = [30, 225]
[moves]
speed = 0.2
min_duration = 0.3
settle = 0.1
"""

# the beep keeps its time (go + beep_at) whichever phase that falls in, so it is checked on its own
DYNAMIC_PHASES = ["trial.start", "phase.move_to_start", "admittance.on", "phase.wait", "cue.go",
                  "phase.movement", "trial.goal_reached", "admittance.off", "phase.hold",
                  "phase.return", "trial.end"]
STATIC_PHASES = ["trial.start", "phase.move_to_start", "phase.wait", "perturbation.onset", "feedback.visual",
                 "phase.perturbation", "perturbation.end", "feedback.visual", "phase.hold", "trial.end"]


def min_jerk(p0, p1, t0, d, t):
    s = min(max((t - t0) / d, 0.0), 1.0)
    f = s ** 3 * (10 - 15 * s + 6 * s * s)
    return (p0[0] + (p1[0] - p0[0]) * f, p0[1] + (p1[1] - p0[1]) * f)


class Reacher:
    """A scripted participant (the Participant model interface): a stiff hand that does what it is told.

    It tracks a minimum-jerk reach when told to reach, holds a target when told to hold, and goes limp
    when told to relax; positions in instructions are arm coordinates. ``interrupt_on_go`` sends this
    process SIGINT (Ctrl-C) when it hears that many go cues.
    """

    def __init__(self, origin=ORIGIN, stiffness=800.0, damping=60.0, interrupt_on_go: int = 0):
        self.o = origin
        self.k, self.b = stiffness, damping
        self.interrupt_on_go = interrupt_on_go
        self.heard: list[tuple[float, dict]] = []
        self.t = 0.0
        self.plan = None
        self.target = None
        self.gos = 0

    def _rig(self, p):
        return (p[0] - self.o[0], p[1] - self.o[1])

    def reset(self, t, handle_pos):
        self.target = tuple(handle_pos)

    def instruct(self, instruction):
        self.heard.append((self.t, dict(instruction)))
        task = instruction.get("task")
        if task == "reach":
            self.plan = (self.t, self._rig(instruction["start"]), self._rig(instruction["goal"]),
                         instruction["duration"])
        elif task == "hold" and "move_time" in instruction:
            self.plan = (self.t, self._desired(), self._rig(instruction["target"]), instruction["move_time"])
        elif task == "hold":
            self.plan = None
            self.target = self._rig(instruction["target"]) if "target" in instruction else self._desired()
        elif task == "relax":
            self.plan = self.target = None
        if instruction.get("cue") == "go":
            self.gos += 1
            if self.gos == self.interrupt_on_go:
                os.kill(os.getpid(), signal.SIGINT)

    def _desired(self):
        if self.plan is not None:
            t0, p0, p1, d = self.plan
            return min_jerk(p0, p1, t0, d, self.t)
        return self.target

    def step(self, t, dt, handle_pos, handle_vel):
        self.t = t + dt
        xd = self._desired()
        if xd is None:
            return (0.0, 0.0)
        return (self.k * (xd[0] - handle_pos[0]) - self.b * handle_vel[0],
                self.k * (xd[1] - handle_pos[1]) - self.b * handle_vel[1])

    def ground_truth(self):
        return {}


# -- the state machine alone, on a kinematic cart ----------------------------------
class KinematicCart:
    """Position mode: the cart is at the set-point. Admittance: it follows a 1 s reach from the go cue."""

    def __init__(self):
        self.on = False
        self.x = (0.0, 0.0)

    def admittance_on(self, t):
        self.on = True

    def admittance_off(self, t):
        self.on = False
        return self.x


def run_machine(proto_text: str, trials: list[Trial], until_abort: float | None = None):
    proto = parse_protocol(proto_text, "test.toml")
    cfg = load_rig(RIG)
    profiles = perturbation_profiles(proto, cfg, [t.angle_deg for t in trials if t.angle_deg is not None])
    events, heard = [], []
    cart = KinematicCart()
    m = TrialMachine(proto, ORIGIN, profiles, DT, lambda t, k, f: events.append((t, k, f)),
                     lambda d: heard.append((t_now[0], d)), cart)
    t_now = [0.0]
    go = None
    log = []  # (t, sp, u, admittance)
    k = 0
    prev = cart.x
    for trial in trials:
        m.begin(trial, k * DT, cart.x)
        while not m.done:
            t = k * DT
            t_now[0] = t
            if until_abort is not None and t >= until_abort:
                m.abort(t, "test abort")
                break
            if cart.on and go is not None:
                s0, g0 = m.to_rig(trial.start), m.to_rig(trial.goal)
                x = min_jerk(s0, g0, go, 1.0, t)
                cart.x = x
                v = ((x[0] - prev[0]) / DT, (x[1] - prev[1]) / DT)
            else:
                v = (0.0, 0.0)
            prev = cart.x
            m.step(t, cart.x[0], cart.x[1], v[0], v[1])
            if go is None and "cue.go" in kinds(events, trial.trial):
                go = at(events, "cue.go", trial.trial)[0]
            if not m.admittance:
                cart.x = (m.sp1, m.sp2)
            log.append((t, (m.sp1, m.sp2), (m.u1, m.u2), m.admittance))
            k += 1
        go = None
    return m, events, heard, log, profiles


def kinds(events, trial=None):
    return [k for _, k, f in events if trial is None or f.get("trial") == trial]


def at(events, kind, trial=None):
    return [t for t, k, f in events if k == kind and (trial is None or f.get("trial") == trial)]


def test_dynamic_trial_phases_cues_and_onset():
    proto = parse_protocol(DYNAMIC_SHORT, "test.toml")
    plan = expand(proto, 0)
    perturbed = next(t for t in plan.trials if t.perturbed)
    m, events, heard, log, profiles = run_machine(DYNAMIC_SHORT, [perturbed])
    ks = kinds(events)
    assert [k for k in ks if k in DYNAMIC_PHASES] == DYNAMIC_PHASES
    assert ks.index("perturbation.onset") < ks.index("perturbation.end") < ks.index("trial.goal_reached")
    go, = at(events, "cue.go")
    beep, = at(events, "cue.beep")
    assert beep - go == pytest.approx(1.0, abs=DT / 2)
    wait_start, = at(events, "phase.wait")
    assert go - wait_start == pytest.approx(perturbed.wait, abs=DT)
    # the onset is the first cycle with the cart's x2 (arm) at or beyond 0.40 m
    onset, = at(events, "perturbation.onset")
    pos = next(f["position"] for _, k, f in events if k == "perturbation.onset")
    assert 0.40 <= pos[1] < 0.40 + 0.002
    end, = at(events, "perturbation.end")
    assert end - onset == pytest.approx(0.175 + DT, abs=DT / 2)
    forces = [u for t, _, u, adm in log if onset <= t < end]
    assert forces == profiles[60.0]
    peak = max(forces, key=lambda u: math.hypot(*u))
    assert math.hypot(*peak) == pytest.approx(20.0, rel=0.01)
    assert math.degrees(math.atan2(peak[1], peak[0])) == pytest.approx(60.0, abs=0.5)
    assert all(u == (0.0, 0.0) for t, _, u, _ in log if t < onset or t >= end)
    # the participant hears, in order, what a person would
    said = [d.get("task") or d.get("cue") for _, d in heard]
    assert said == ["hold", "go", "reach", "hold", "beep", "hold"]  # goal reached at ~0.93 s
    assert heard[1][0] == go and heard[4][0] == beep
    # it ends back at the start, admittance off
    assert (m.sp1, m.sp2) == pytest.approx(m.to_rig(perturbed.start))
    assert not m.admittance and m.done


def test_static_trial_is_an_open_loop_set_point_perturbation():
    proto = parse_protocol(STATIC_SHORT, "test.toml")
    trial = expand(proto, 4).trials[2]  # the first of the second position: a move first
    m, events, heard, log, profiles = run_machine(STATIC_SHORT, [trial])
    assert kinds(events) == STATIC_PHASES
    assert [f["on"] for _, k, f in events if k == "feedback.visual"] == [False, True]
    onset, = at(events, "perturbation.onset")
    end, = at(events, "perturbation.end")
    assert end - onset == pytest.approx(0.400 + DT, abs=DT / 2)
    base = m.to_rig(trial.start)
    offsets = [(sp[0] - base[0], sp[1] - base[1]) for t, sp, _, _ in log if onset <= t < end]
    np.testing.assert_allclose(np.array(offsets), np.array(profiles[trial.angle_deg]), rtol=0, atol=1e-12)
    peak = max(offsets, key=lambda d: math.hypot(*d))
    assert math.hypot(*peak) == pytest.approx(0.008, rel=1e-6)
    assert not any(adm for *_, adm in log)
    assert heard == [(0.0, {"task": "hold", "target": [0.05, 0.45], "move_time": 0.3})]


def test_abort_marks_the_trial_incomplete():
    proto = parse_protocol(DYNAMIC_SHORT, "test.toml")
    trial = expand(proto, 0).trials[0]
    m, events, *_ = run_machine(DYNAMIC_SHORT, [trial], until_abort=1.0)
    t, kind, fields = events[-1]
    assert kind == "trial.end" and fields["outcome"] == "incomplete" and fields["reason"] == "test abort"
    assert m.done


# -- end to end on the emulated rig, in lockstep ------------------------------------
def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def trial_kinds(rec, trial):
    return [e["kind"] for e in rec.events if e.get("trial") == trial]


def test_dynamic_protocol_interrupted_by_ctrl_c_and_resumed(tmp_path):
    cfg = load_rig(RIG)
    proto_path = write(tmp_path, "dynamic_short.toml", DYNAMIC_SHORT)
    first = tmp_path / "part1.mcap"
    reacher = Reacher(interrupt_on_go=3)
    run1 = run_protocol(proto_path, cfg, lockstep=True, seed=5, out=first, participant=reacher)
    assert run1.session.safety.stop.cause == "estop"
    rec = read_recording(first)
    assert not rec.truncated, rec.problems
    md = rec.metadata["protocol"]
    plan = expand(parse_protocol(DYNAMIC_SHORT, str(proto_path)), 5)
    assert md["plan"] == plan.to_json() and md["part"] == "1" and md["seed"] == "5"
    for n in (1, 2):
        ks = [k for k in trial_kinds(rec, n) if k in DYNAMIC_PHASES]
        assert ks == DYNAMIC_PHASES, n
        end = next(e for e in rec.events if e["kind"] == "trial.end" and e["trial"] == n)
        assert end["outcome"] == "completed" and end["goal_reached"] is True
        start = next(e for e in rec.events if e["kind"] == "trial.start" and e["trial"] == n)
        assert (start["block"], start["condition"], start["angle_deg"]) == (
            1, plan.trials[n - 1].condition, plan.trials[n - 1].angle_deg)
        go, = [e["t"] for e in rec.events if e["kind"] == "cue.go" and e["trial"] == n]
        beep, = [e["t"] for e in rec.events if e["kind"] == "cue.beep" and e["trial"] == n]
        assert beep - go == pytest.approx(1.0, abs=1e-6)
    onsets = [e for e in rec.events if e["kind"] == "perturbation.onset"]
    assert [t.trial for t in plan.trials if t.perturbed] == [2]  # seed 5: trial 2 is the perturbed one
    assert [e["trial"] for e in onsets] == [2] and 0.40 <= onsets[0]["position"][1] < 0.402
    thresholds = [e["trial"] for e in rec.events if e["kind"] == "trial.threshold"]
    assert thresholds == [1]
    # the force perturbation reached the admittance input only between onset and end
    adm = rec.channels["/admittance"]
    t_on = onsets[0]["t"]
    t_end = next(e["t"] for e in rec.events if e["kind"] == "perturbation.end")
    inside = (adm["t"] >= t_on - 1e-9) & (adm["t"] < t_end - 1e-9)
    assert np.hypot(adm["upert1"][inside], adm["upert2"][inside]).max() == pytest.approx(20.0, rel=0.01)
    assert not np.any(adm["upert1"][~inside]) and not np.any(adm["upert2"][~inside])
    # trial 3 was cut short by the E-stop (SIGINT on its go cue) and recorded as incomplete
    end3 = [e for e in rec.events if e["kind"] == "trial.end" and e["trial"] == 3]
    assert [e["outcome"] for e in end3] == ["incomplete"] and "estop" in end3[0]["reason"]
    kinds_all = [e["kind"] for e in rec.events]
    assert "safety.stop" in kinds_all and "protocol.stopped" in kinds_all and kinds_all[-1] == "rig.disabled"
    assert rec.metadata["protocol_summary"]["completed"] == "2"
    # the participant heard the go cue in the cycle of the cue event
    go_events = [e["t"] for e in rec.events if e["kind"] == "cue.go"]
    go_heard = [t for t, d in reacher.heard if d.get("cue") == "go"]
    assert go_heard == pytest.approx(go_events, abs=1.5e-3)

    second = tmp_path / "part2.mcap"
    run2 = run_protocol(proto_path, cfg, lockstep=True, resume=first, out=second, participant=Reacher())
    assert run2.completed and run2.session.safety.stop is None
    rec2 = read_recording(second)
    md2 = rec2.metadata["protocol"]
    assert md2["session_id"] == md["session_id"] and md2["part"] == "2" and md2["first_trial"] == "3"
    assert md2["previous"] == str(first) and md2["plan"] == md["plan"] and md2["seed"] == "5"
    starts = [e["trial"] for e in rec2.events if e["kind"] == "trial.start"]
    assert starts == [3]
    assert [k for k in trial_kinds(rec2, 3) if k in DYNAMIC_PHASES] == DYNAMIC_PHASES
    # nothing is left to resume
    with pytest.raises(ConfigError, match="nothing to resume: all 3 trials"):
        run_protocol(proto_path, cfg, lockstep=True, resume=second, out=tmp_path / "part3.mcap")
    # a different protocol file cannot continue this session
    other = write(tmp_path, "other.toml", DYNAMIC_SHORT.replace("hold_at_goal = 0.1", "hold_at_goal = 0.2"))
    with pytest.raises(ConfigError, match="not the protocol of the session"):
        run_protocol(other, cfg, lockstep=True, resume=first, out=tmp_path / "x.mcap")


def test_static_protocol_end_to_end_on_the_default_rig(tmp_path):
    cfg = load_rig(RIG)
    out = tmp_path / "static.mcap"
    run = run_protocol(write(tmp_path, "static_short.toml", STATIC_SHORT), cfg, lockstep=True, seed=2, out=out)
    assert run.completed and run.session.safety.stop is None
    rec = read_recording(out)
    plan = expand(parse_protocol(STATIC_SHORT), 2)
    assert [e["angle_deg"] for e in rec.events if e["kind"] == "perturbation.onset"] == [
        t.angle_deg for t in plan.trials]
    for n in range(1, 5):
        assert trial_kinds(rec, n) == STATIC_PHASES
    assert "admittance.on" not in [e["kind"] for e in rec.events]
    # the recorded set-points carry the 8 mm perturbation along the planned angle
    axes = rec.channels["/axes"]
    onset = next(e for e in rec.events if e["kind"] == "perturbation.onset" and e["trial"] == 1)
    end = next(e for e in rec.events if e["kind"] == "perturbation.end" and e["trial"] == 1)
    sel = (axes["t"] >= onset["t"] - 1e-9) & (axes["t"] < end["t"] - 1e-9)
    base = (onset["position"][0] - ORIGIN[0], onset["position"][1] - ORIGIN[1])
    d1, d2 = axes["target1"][sel] - base[0], axes["target2"][sel] - base[1]
    k = (d1 ** 2 + d2 ** 2).argmax()
    assert math.hypot(d1[k], d2[k]) == pytest.approx(0.008, rel=1e-3)
    assert math.degrees(math.atan2(d2[k], d1[k])) % 360 == pytest.approx(plan.trials[0].angle_deg, abs=0.1)


def test_invalid_protocol_is_refused_before_the_rig_is_touched(tmp_path):
    # a bus that cannot be opened: reaching the rig would raise something else than ConfigError
    cfg = load_rig(RIG).with_bus("socketcan:hicdev-no-such-if0")
    bad = write(tmp_path, "bad.toml", DYNAMIC_SHORT.replace("amplitude = 20.0", "amplitude = 400.0"))
    with pytest.raises(ConfigError, match=r"bad.toml: perturbation.amplitude: 400.0 N exceeds the rig's "
                                          r"limits.max_force 150.0 N"):
        run_protocol(bad, cfg, lockstep=True, out=tmp_path / "never.mcap")
    assert not (tmp_path / "never.mcap").exists()
    unknown = write(tmp_path, "unknown.toml", DYNAMIC_SHORT.replace("[moves]", "[moves]\nsped = 1"))
    with pytest.raises(ConfigError, match=r"unknown.toml: moves.sped: Extra inputs are not permitted"):
        run_protocol(unknown, cfg, lockstep=True)


def test_cli_refuses_an_invalid_protocol_naming_file_field_and_reason(tmp_path):
    from click.testing import CliRunner

    from hicdev.cli import main

    bad = write(tmp_path, "empty_angles.toml", DYNAMIC_SHORT.replace("angles_deg = [60]", "angles_deg = []"))
    res = CliRunner().invoke(main, ["run", str(bad), "--rig", str(RIG), "--lockstep",
                                    "--out", str(tmp_path / "never.mcap")])
    assert res.exit_code != 0
    assert f"{bad}: perturbation.angles_deg: the angle set is empty" in res.output
    assert not (tmp_path / "never.mcap").exists()


def test_resume_point_of_a_killed_part_continues_at_its_first_unfinished_trial():
    from hicdev.experiment.engine import protocol_metadata, resume_point
    from hicdev.experiment.schema import load_protocol

    proto = load_protocol(ROOT / "protocols" / "dynamic_reaching.toml")
    plan = expand(proto, 9)

    def part(n, first, done, started):
        md = {"protocol": protocol_metadata(proto, plan, 9, n, "abc", first, "", ORIGIN)}
        events = [{"t": 0.0, "kind": "trial.end", "trial": k, "outcome": "completed"} for k in done]
        events.append({"t": 1.0, "kind": "trial.start", "trial": started})  # killed: no trial.end
        return md, events

    rp = resume_point(*part(1, 1, range(1, 38), 38), "s1.mcap")
    assert (rp.next_trial, rp.part, rp.session_id, rp.seed, rp.previous) == (38, 2, "abc", 9, "s1.mcap")
    assert rp.plan.from_trial(rp.next_trial) == expand(proto, 9).trials[37:]
    rp = resume_point(*part(2, 38, range(38, 51), 51), "s2.mcap")
    assert (rp.next_trial, rp.part) == (51, 3)
    with pytest.raises(ConfigError, match="not a protocol session"):
        resume_point({"run": {}}, [], "x.mcap")
