"""The neuromechanical arm as the participant of the emulated rig, over the wire, in lockstep (issue 3)."""

from __future__ import annotations

import numpy as np

from hicdev.config import ArmConfig
from hicdev.session import Session
from rigtools import rig_config


def arm_rig(**arm):
    fields = {"model": "arm", "delay": 0.115, "alpha_k": 3868.0, **arm}
    return rig_config(emulator={"participant": ArmConfig(**fields)})


def run(cfg, schedule, seconds, seed=4):
    """Admittance on; ``schedule`` = [(t, instruction)] given to the participant at those times."""
    sess = Session(cfg, lockstep=True, seed=seed)
    rows = []
    try:
        sess.bring_up()
        app = sess.admittance_app()
        app.start()
        loop = sess.make_loop(app)
        participant = sess.rig.participant
        pending = sorted(schedule, key=lambda p: p[0])

        def hook(t):
            while pending and pending[0][0] <= t:
                participant.instruct(pending.pop(0)[1])
            a, b = sess.rig.axes
            rows.append((t, a.position, b.position, a.velocity, b.velocity))

        loop.on_cycle_end = hook
        loop.run(seconds)
        assert not sess.safety.stopped, sess.safety.stop
    finally:
        sess.close()
    return np.array(rows)


def to_arm(rows, origin=(0.0, 0.45)):
    return rows[:, 1] + origin[0], rows[:, 2] + origin[1]


def test_minimum_jerk_reach_in_the_rig():
    start, goal = [0.0, 0.35], [0.0, 0.55]
    rows = run(arm_rig(), [(0.0, {"task": "hold", "target": start, "move_time": 1.0}),
                           (2.0, {"task": "reach", "start": start, "goal": goal, "duration": 2.0})], 5.5)
    t = rows[:, 0]
    x, y = to_arm(rows)
    speed = np.hypot(rows[:, 3], rows[:, 4])
    move = t >= 2.0
    assert np.hypot(x[-1] - goal[0], y[-1] - goal[1]) < 0.01
    # Duration: fit a minimum-jerk profile (onset t0, duration T) to the position along the reach.
    from scipy.optimize import least_squares

    y0, y1 = y[t < 2.0][-1], goal[1]

    def resid(p):
        tau = np.clip((t[move] - p[0]) / p[1], 0.0, 1.0)
        return y0 + (y1 - y0) * (10 * tau**3 - 15 * tau**4 + 6 * tau**5) - y[move]

    t0, T = least_squares(resid, [2.0, 2.0], bounds=([1.5, 0.5], [3.0, 4.0])).x
    assert 1.8 <= T <= 2.2, T
    # Single-peaked: the speed (smoothed over 25 ms: 1 um encoder steps) has one maximum while moving.
    s = np.convolve(speed[move], np.ones(25) / 25, mode="same")
    inside = s > 0.2 * s.max()
    idx = np.nonzero(inside)[0]
    seg = s[idx[0]: idx[-1] + 1]
    assert inside[idx[0]: idx[-1] + 1].all(), "the speed dips below 20 % of its peak mid-movement"
    from scipy.signal import find_peaks

    peaks, _ = find_peaks(seg, prominence=0.1 * seg.max())  # wiggles of the quantised speed are not peaks
    assert len(peaks) == 1, peaks


def test_posture_holding_stays_within_5_mm():
    for target in ([0.0, 0.45], [0.10, 0.45], [-0.10, 0.45]):
        rows = run(arm_rig(), [(0.0, {"task": "hold", "target": target, "move_time": 1.0}),
                               (0.0, {"voluntary_feedback": False})], 4.0)
        t = rows[:, 0]
        x, y = to_arm(rows)
        late = t >= 1.5
        err = np.hypot(x[late] - target[0], y[late] - target[1])
        assert err.max() < 0.005, (target, err.max())


def test_same_seed_same_run_different_seed_differs():
    sched = [(0.0, {"task": "hold", "target": [0.0, 0.45]})]
    a = run(arm_rig(), sched, 1.0, seed=5)
    b = run(arm_rig(), sched, 1.0, seed=5)
    c = run(arm_rig(), sched, 1.0, seed=6)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
