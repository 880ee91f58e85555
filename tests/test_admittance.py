"""Admittance control over the wire, against the emulated rig, in lockstep."""

from __future__ import annotations

import numpy as np

from hicdev.models.hand import PassiveHand
from hicdev.session import Session
from rigtools import Probe, rig_config


def run_with_hand(hand, seconds, cfg=None, out=None):
    cfg = cfg or rig_config()
    sess = Session(cfg, lockstep=True, seed=3, participant=hand, out=out)
    try:
        sess.bring_up()
        app = sess.admittance_app()
        app.start()
        sess.make_loop(app)
        probe = Probe(sess)
        sess.loop.run(seconds)
        probe.t_grip = sess.rig.emulator.sim.holding_since
    finally:
        sess.close()
    return sess, probe


def since_grip(sess, probe):
    """Times of the probe's rows from when the emulated hand took the handle (after the JR3 tare)."""
    t_grip = probe.t_grip
    assert t_grip is not None and 0.0 < t_grip < 0.05  # 10 time constants of the 125 Hz filter, and the tare
    return np.array([r[0] for r in probe.rows]) - t_grip


def test_velocity_follows_first_order_response_to_constant_force():
    """10 N along x1: v(t) = F/D (1 - exp(-D t / M)) within 2 % RMS over 3 s (issue 2)."""
    F, M, D = 10.0, 5.0, 20.0
    # 10 N for 3 s carries the cart 1.4 m: the emulated rails are long enough, the
    # default +-0.20 m workspace is not, so this test widens the supervised workspace.
    cfg = rig_config(limits={"workspace": ((-2.0, 2.0), (-2.0, 2.0))})
    sess, probe = run_with_hand(PassiveHand(mass=0.0, push=(F, 0.0)), 3.0, cfg=cfg)
    assert not sess.safety.stopped
    t = since_grip(sess, probe)
    v = np.array([r[2][0] for r in probe.rows])
    expected = F / D * (1.0 - np.exp(-D * np.clip(t, 0.0, None) / M))
    rms = np.sqrt(np.mean((v - expected) ** 2)) / (F / D)
    assert rms < 0.02, f"RMS velocity error {100 * rms:.2f} % of F/D"
    # The other axis stays put: no force along x2.
    v2 = np.array([r[2][1] for r in probe.rows])
    assert np.max(np.abs(v2)) < 0.01


def test_handle_inertia_is_compensated():
    """Without the eq. 4.12 term the rendered mass would be M + M_handle; the response shows M."""
    cfg = rig_config(admittance={"handle_mass": (2.0, 2.0)})
    sess, probe = run_with_hand(PassiveHand(mass=0.0, push=(10.0, 0.0)), 0.5, cfg=cfg)
    t = since_grip(sess, probe)
    v = np.array([r[2][0] for r in probe.rows])
    # The emulated sensor reads hand force minus 2 kg x acceleration; compensated, v(0.25 s) is that of M = 5 kg.
    k = int(np.searchsorted(t, 0.25))
    with_m = 0.5 * (1 - np.exp(-20 * t[k] / 5.0))
    without = 0.5 * (1 - np.exp(-20 * t[k] / 7.0))
    assert abs(v[k] - with_m) < abs(v[k] - without) / 5


def test_lockstep_runs_are_bit_identical_per_seed(tmp_path):
    from hicdev.config import load_rig
    from hicdev.session import run_admittance
    from rigtools import RIG

    cfg = load_rig(RIG)
    paths = []
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        d = tmp_path / name
        d.mkdir()
        out = d / "run.mcap"
        run_admittance(cfg, 1.0, lockstep=True, seed=seed, out=out, command="test run.mcap")
        paths.append(out.read_bytes())
    assert paths[0] == paths[1]
    assert paths[0] != paths[2]


def test_real_time_clock_runs_the_same_session(tmp_path):
    """Real time on python-can's virtual bus with the emulator on its own thread (no timing asserted)."""
    from hicdev.recording import read_recording
    from hicdev.session import run_admittance
    from rigtools import RIG
    from hicdev.config import load_rig

    out = tmp_path / "rt.mcap"
    sess = run_admittance(load_rig(RIG), 0.5, lockstep=False, seed=1, out=out)
    st = sess.loop.stats
    assert st.cycles == 500
    assert "p99_error_us" in st.clock
    rec = read_recording(out)
    assert set(np.unique(rec.frames.id)) >= {0x080, 0x185, 0x186, 0x205, 0x206, 0x601, 0x681}
    assert len(rec.channels["/axes"]["t"]) == 500
