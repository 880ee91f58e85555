"""Feedback jerk isolation (section 4.3.1): kinematics, external force, ESD cut-offs, isolation."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
from scipy import optimize

import hicdev.analysis as analysis_pkg
from hicdev.analysis import metrics
from hicdev.analysis.baselines import erd_unperturbed, gom_unperturbed
from hicdev.analysis.fji import (
    ArmGeometry,
    Interaction,
    Trial,
    energy_spectral_density,
    esd_cutoffs,
    fji_unperturbed,
    forward_kinematics,
    inverse_kinematics,
    jacobian,
    jacobian_dot,
    jerk_esd,
    joint_kinematics,
    joint_torques,
    sample_rate,
    segment,
    sg_lead,
    trial_signals,
    variational_from_highpass,
    variational_dynamics,
)

FS = 1000.0
ARM = ArmGeometry(0.30, 0.33)


def test_analysis_imports_no_driver_emulator_controller_or_experiment():
    forbidden = ("hicdev.drivers", "hicdev.emulators", "hicdev.controllers", "hicdev.experiment")
    for path in Path(analysis_pkg.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [("." * node.level) + (node.module or "")]
            for name in names:
                assert not name.startswith(forbidden), f"{path.name} imports {name}"
                assert not name.startswith(("..drivers", "..emulators", "..controllers", "..experiment")), path.name


def test_inverse_kinematics_inverts_forward_kinematics():
    rng = np.random.default_rng(0)
    q = np.stack([rng.uniform(0.0, 1.5, 200), rng.uniform(0.2, 2.6, 200)], axis=1)
    arm = ArmGeometry(0.30, 0.33, shoulder=(0.05, -0.4))
    assert np.allclose(inverse_kinematics(forward_kinematics(q, arm), arm), q, atol=1e-10)
    with pytest.raises(ValueError, match="out of reach"):
        inverse_kinematics(np.array([0.0, 0.70]), ARM)


def test_jacobian_and_its_derivative_match_finite_differences():
    q, qd = np.array([0.4, 1.1]), np.array([0.7, -1.3])
    eps = 1e-6
    numeric = np.stack(
        [(forward_kinematics(q + eps * e, ARM) - forward_kinematics(q - eps * e, ARM)) / (2 * eps) for e in np.eye(2)],
        axis=1,
    )
    assert np.allclose(jacobian(q, ARM), numeric, atol=1e-8)
    jd_numeric = (jacobian(q + eps * qd, ARM) - jacobian(q - eps * qd, ARM)) / (2 * eps)
    assert np.allclose(jacobian_dot(q, qd, ARM), jd_numeric, atol=1e-8)


def test_joint_kinematics_match_differentiated_inverse_kinematics():
    t = np.linspace(0, 1, 2001)
    x = np.stack([0.05 * np.sin(2 * t), 0.35 + 0.1 * t**2], axis=1)
    xd = np.stack([0.1 * np.cos(2 * t), 0.2 * t], axis=1)
    xdd = np.stack([-0.2 * np.sin(2 * t), 0.2 + 0 * t], axis=1)
    q, qd, qdd = joint_kinematics(x, xd, xdd, ARM)
    dt = t[1] - t[0]
    assert np.allclose(qd[1:-1], (q[2:] - q[:-2]) / (2 * dt), atol=1e-5)
    assert np.allclose(qdd[1:-1], (qd[2:] - qd[:-2]) / (2 * dt), atol=1e-4)


def test_joint_torques_do_the_same_virtual_work_as_the_force():
    q, qd, u = np.array([0.3, 1.4]), np.array([0.5, -0.2]), np.array([3.0, -7.0])
    tau = joint_torques(q, u, ARM)
    assert tau @ qd == pytest.approx(u @ (jacobian(q, ARM) @ qd), rel=1e-12)


def test_external_force_follows_eq_4_12_and_the_sensor():
    xd, xdd = np.array([[0.1, -0.2]]), np.array([[1.0, 2.0]])
    u_pert, u_int = np.array([[4.0, -3.0]]), np.array([[0.5, 0.25]])
    adm = Interaction(M_handle=0.3, M_adm=5.0, D_adm=[20.0, 15.0])
    expected = u_pert - (5.0 * xdd + np.array([20.0, 15.0]) * xd) - 0.3 * xdd
    assert np.allclose(adm.external_force(xd, xdd, u_pert, None), expected)
    sensor = Interaction(M_handle=0.3, source="measured")
    assert np.allclose(sensor.external_force(xd, xdd, u_pert, u_int), -u_int - 0.3 * xdd)
    with pytest.raises(ValueError, match="needs M_adm and D_adm"):
        Interaction(M_handle=0.3)
    with pytest.raises(ValueError, match="u_int"):
        sensor.external_force(xd, xdd, None, None)


def test_trial_validation_names_the_problem():
    t = np.arange(100) / FS
    with pytest.raises(ValueError, match="needs the onset"):
        Trial(t, np.zeros((100, 2)), perturbed=True)
    with pytest.raises(ValueError, match=r"x must have shape \(100, 2\)"):
        Trial(t, np.zeros((99, 2)), perturbed=False, name="T7")
    with pytest.raises(ValueError, match="T7: onset 150"):
        Trial(t, np.zeros((100, 2)), perturbed=True, onset=150, name="T7")
    jittered = t.copy()
    jittered[50] += 0.0004
    with pytest.raises(ValueError, match="not uniformly spaced"):
        sample_rate([Trial(jittered, np.zeros((100, 2)), perturbed=False)])
    assert sample_rate([Trial(t, np.zeros((100, 2)), perturbed=False)]) == pytest.approx(FS)


def test_energy_spectral_density_of_a_gaussian_matches_its_fourier_transform():
    sigma, t = 0.05, np.arange(-1000, 1000) / FS
    pulse = np.exp(-0.5 * (t / sigma) ** 2)
    n_fft = 8192
    psi = energy_spectral_density(np.stack([pulse, 2 * pulse], axis=1), FS, n_fft)
    f = np.fft.rfftfreq(n_fft, 1 / FS)
    exact = (sigma * np.sqrt(2 * np.pi) * np.exp(-2 * (np.pi * f * sigma) ** 2)) ** 2  # |FT|^2, shift-invariant
    assert np.allclose(psi[:, 0], exact, atol=1e-9 * exact.max())
    assert np.allclose(psi[:, 1], 4 * exact, atol=4e-9 * exact.max())


def _gauss_esd(f: np.ndarray, amp: float, sigma: float, f0: float = 0.0) -> np.ndarray:
    """ESD of amp * exp(-t^2/2 sigma^2) cos(2 pi f0 t) for f > 0 (f0 >> 1/sigma)."""
    g = lambda nu: amp * sigma * np.sqrt(2 * np.pi) * np.exp(-2 * (np.pi * nu * sigma) ** 2)  # noqa: E731
    return (g(f) if f0 == 0 else 0.5 * (g(f - f0) + g(f + f0))) ** 2


def test_esd_cutoff_lands_where_the_spectra_cross():
    """Slow 'movement' jerks plus fast 'feedback' bursts of either sign: psi_FB = |FB|^2 exactly."""
    t = np.arange(-2000, 2000) / FS
    slow = [(1.0, 0.25), (0.3, 0.18)]  # (amplitude, sigma) per axis
    fast = [(4.0, 0.03, 9.0), (6.0, 0.025, 11.0)]  # (amplitude, sigma, centre frequency)
    move = np.stack([a * np.exp(-0.5 * (t / s) ** 2) for a, s in slow], axis=1)
    burst = np.stack([a * np.exp(-0.5 * (t / s) ** 2) * np.cos(2 * np.pi * f0 * t) for a, s, f0 in fast], axis=1)
    esd = jerk_esd([move, move], [move + burst, move - burst], FS, df_hz=0.01)
    cutoffs = esd_cutoffs(esd)
    for axis in range(2):
        crossing = optimize.brentq(
            lambda f: _gauss_esd(f, *fast[axis]) - _gauss_esd(f, *slow[axis]), 0.5, fast[axis][2]
        )
        assert cutoffs[axis] == pytest.approx(crossing, abs=0.02)
    assert cutoffs[0] != pytest.approx(cutoffs[1], abs=0.1)  # per axis


def test_esd_cutoff_ignores_low_frequency_noise_below_the_band_of_the_feedback_peak():
    f = np.linspace(0, 50, 5001)
    psi_up = np.stack([np.exp(-f)] * 2, axis=1)
    fb = np.exp(-0.5 * ((f - 10) / 3) ** 2)
    fb[20:25] = 0.9  # a spurious excess over psi_UP at 0.2-0.25 Hz, far below the feedback band
    from hicdev.analysis.fji import JerkESD

    esd = JerkESD(f, psi_up, psi_up + np.stack([fb, fb], axis=1))
    crossing = optimize.brentq(lambda v: np.exp(-0.5 * ((v - 10) / 3) ** 2) - np.exp(-v), 1, 10)
    assert esd_cutoffs(esd) == pytest.approx([crossing, crossing], abs=0.01)
    with pytest.raises(ValueError, match="never exceeds"):
        esd_cutoffs(JerkESD(f, psi_up + 1.0, psi_up))


def _min_jerk(t: np.ndarray, t0: float, duration: float, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
    s = np.clip((t - t0) / duration, 0, 1)[:, None]
    return start + (goal - start) * (10 * s**3 - 15 * s**4 + 6 * s**5)


def _bump(tau: np.ndarray, width: float) -> np.ndarray:
    """A deviation that leaves at the onset and comes back: smooth, zero outside [0, width]."""
    s = np.clip(tau / width, 0, 1)
    return np.where((tau > 0) & (tau < width), np.sin(np.pi * s) ** 4 * (1 - 0.6 * s), 0.0)


def _synthetic_pair(t_mov: float, phi: float, rng: np.random.Generator):
    t = np.arange(3300) / FS
    goal = np.array([rng.normal(0, 0.01), 0.55])
    x_star = _min_jerk(t, 0.3, t_mov, np.array([0.0, 0.30]), goal)
    onset = int(np.argmax(x_star[:, 1] >= 0.40))
    dx = 0.003 * _bump(t - t[onset], 0.20)[:, None] * np.array([np.cos(phi), np.sin(phi)])
    return t, x_star, x_star + dx, onset


def test_fji_recovers_the_variational_kinematics_of_a_reach_and_beats_gom_and_erd():
    rng = np.random.default_rng(5)
    interaction = Interaction(M_handle=0.3, M_adm=5.0, D_adm=20.0)
    angles = np.pi / 12 * np.array([k for k in range(1, 25) if k % 6])
    measured, fji, truth = [], [], []
    h = 116
    for phi in angles:
        t, x_star, x, onset = _synthetic_pair(rng.uniform(1.8, 2.2), phi, rng)
        pert = Trial(t, x, True, onset, twin=Trial(t, x_star, False))
        sig = trial_signals(pert, FS, interaction)
        twin_sig = trial_signals(pert.twin, FS, interaction)
        meas = segment(sig, onset, h)
        measured.append(meas)
        fji.append(fji_unperturbed(sig, onset, h, [2.0, 2.0], FS, interaction))
        truth.append(segment(twin_sig, onset, h))
    gom = gom_unperturbed(measured)
    erd = [erd_unperturbed(m) for m in measured]

    def score(stars: list, attr: str) -> float:
        return np.mean([
            metrics.mean_nrmse(getattr(m.minus(tr), attr), getattr(m.minus(s), attr))
            for m, s, tr in zip(measured, stars, truth)
        ])

    for attr in ("x", "xd", "xdd", "u_ext"):
        assert score(fji, attr) < 0.02, attr
    assert score(fji, "x") < score(gom, "x") < score(erd, "x")
    assert score(erd, "xd") > 1.0  # ERD takes the whole movement velocity for the deviation
    # Joint space: dtau_ext is the torque of du_ext at the same configuration, to first order.
    var = variational_dynamics(measured[0], fji[0], ARM)
    assert var.dq.shape == (h, 2) and np.allclose(var.dq[0], 0, atol=1e-9)
    assert np.allclose(var.dtau_ext, joint_torques(var.q, var.du_ext, ARM), atol=0.05 * np.abs(var.dtau_ext).max())


def test_variational_kinematics_start_half_an_sg_window_before_the_onset():
    """The centred SG windows part perturbed and unperturbed trials before the onset.

    Zero initial conditions hold half a window earlier: with that lead the isolated
    deviation matches the filtered truth; anchored at the onset itself it misses the
    velocity and acceleration the filter already shows there.
    """
    interaction = Interaction(M_handle=0.3, M_adm=5.0, D_adm=20.0)
    t = np.arange(3300) / FS
    x_star = _min_jerk(t, 0.3, 2.0, np.array([0.0, 0.30]), np.array([0.0, 0.55]))
    onset = int(np.argmax(x_star[:, 1] >= 0.40))
    # a force perturbation through an admittance: the acceleration steps at the onset
    tau = np.clip(t - t[onset], 0.0, None)
    dev = 2.2 * tau**2 * np.exp(-tau / 0.05)
    x = x_star + dev[:, None] * np.array([0.6, 0.8])
    pert = Trial(t, x, True, onset, twin=Trial(t, x_star, False))
    sig, twin = trial_signals(pert, FS, interaction), trial_signals(pert.twin, FS, interaction)
    h = 116
    true = [(getattr(sig, k) - getattr(twin, k))[onset:onset + h] for k in ("xdd", "xd", "x")]
    lead = sg_lead(FS)
    assert lead == 23  # a 47-sample window for 7th order, 50 Hz at 1 kHz
    errors = {}
    for n in (0, lead):
        est = variational_from_highpass(sig, onset, h, [2.0, 2.0], FS, n)
        errors[n] = [metrics.mean_nrmse(tr, e) for tr, e in zip(true, est)]
    assert all(e < 0.06 for e in errors[lead]), errors
    assert all(e0 > 10 * e for e0, e in zip(errors[0], errors[lead])), errors
    full = variational_from_highpass(sig, onset, h, [2.0, 2.0], FS, lead, keep_lead=True)
    assert full[0].shape == (h + lead, 2) and np.allclose([v[0] for v in full], 0.0)
    with pytest.raises(ValueError, match="after the onset"):
        variational_from_highpass(sig, t.size - 50, h, [2.0, 2.0], FS, lead)


def test_trial_context_samples_feed_the_filters_only():
    t = np.arange(600) / FS
    x = np.stack([np.sin(t), np.cos(t)], axis=1)
    trial = Trial(t, x, True, 300, context=50)
    assert trial.core == slice(50, 550)
    assert trial_signals(trial, FS, Interaction(M_handle=0.3, M_adm=5.0, D_adm=20.0)).core == slice(50, 550)
    with pytest.raises(ValueError, match="outside the trial's samples"):
        Trial(t, x, True, 20, context=50)
    with pytest.raises(ValueError, match="context"):
        Trial(t, x, False, context=300)


def test_sensor_force_is_read_later_by_its_lag_and_anchors_the_unperturbed_force():
    t = np.arange(200) / FS
    u = np.stack([t, 2 * t], axis=1)  # a ramp: read 2 ms later it is 2 ms ahead
    inter = Interaction(M_handle=0.3, M_adm=5.0, D_adm=20.0, source="sensor", force_lag_s=0.002)
    np.testing.assert_allclose(inter.aligned_force(t, u)[:-2], u[2:], atol=1e-12)
    xd = np.stack([np.linspace(0, 0.1, 50), np.zeros(50)], axis=1)
    xdd = np.full((50, 2), 0.4)
    star = inter.unperturbed_force(xd, xdd, np.full((50, 2), 3.0))
    # the sensor's value at the start (u_ext = -u_int - M_h x''), then the admittance's increments
    np.testing.assert_allclose(star[0], [-3.0 - 0.3 * 0.4] * 2)
    np.testing.assert_allclose(star[:, 0] - star[0, 0], -20.0 * xd[:, 0])
    with pytest.raises(ValueError, match="needs M_adm and D_adm"):
        Interaction(M_handle=0.3, source="sensor")
    with pytest.raises(ValueError, match="force_lag_s"):
        Interaction(M_handle=0.3, source="measured", force_lag_s=-1e-3)
