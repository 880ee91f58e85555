"""Chapter 3 model: SE time derivatives against finite differences, the exact limit, the GP algebra."""

from __future__ import annotations

import numpy as np
import pytest

from hicdev.analysis.bayesian import kernels, metrics
from hicdev.analysis.bayesian.kernels import SE, time_derivatives
from hicdev.analysis.bayesian.model import BayesianImpedanceModel, Priors, impedance_kernel, inputs


def curve(t, phase=0.0):
    """A smooth 2-D input path gamma(t) with exact first and second time derivatives."""
    t = np.asarray(t, float)
    g = np.stack([0.05 * np.sin(2.1 * t + phase), 0.04 * np.cos(3.3 * t) + 0.01 * t], -1)
    v = np.stack([0.105 * np.cos(2.1 * t + phase), -0.132 * np.sin(3.3 * t) + 0.01], -1)
    w = np.stack([-0.2205 * np.sin(2.1 * t + phase), -0.4356 * np.cos(3.3 * t)], -1)
    return g, v, w


KERN = SE(0.7, (0.06, 0.05))


def derivs(t, tp):
    ga, va, wa = curve(t)
    gb, vb, wb = curve(tp, 0.4)
    return time_derivatives(ga, va, wa, gb, vb, wb, KERN)


def fd(f, x, h):
    """Fourth-order central difference of f at x."""
    return (-f(x + 2 * h) + 8 * f(x + h) - 8 * f(x - h) + f(x - 2 * h)) / (12 * h)


# (derivative, the one of order below, in t (True) or in t' (False))
PAIRS = [("D", "k", True), ("Dp", "k", False), ("DD", "D", True), ("DpDp", "Dp", False),
         ("DDp", "Dp", True), ("DDp", "D", False), ("DDDp", "DDp", True), ("DDDp", "DD", False),
         ("DDpDp", "DpDp", True), ("DDpDp", "DDp", False), ("DDDpDp", "DDpDp", True), ("DDDpDp", "DDDp", False)]


@pytest.mark.parametrize("name,below,in_t", PAIRS)
def test_time_derivatives_match_central_differences_of_the_order_below(name, below, in_t):
    rng = np.random.default_rng(7)
    t, tp = rng.uniform(0, 3, 40), rng.uniform(0, 3, 40)
    tp[:10] = t[:10] + rng.uniform(-0.02, 0.02, 10)  # near coincident samples, where values cross zero
    exact = getattr(derivs(t, tp), name)
    h = 1e-4
    if in_t:
        num = fd(lambda s: getattr(derivs(s, tp), below), t, h)
    else:
        num = fd(lambda s: getattr(derivs(t, s), below), tp, h)
    scale = np.max(np.abs(exact))
    err = np.abs(num - exact)
    ok = (err <= 1e-6 * np.abs(exact)) | (err <= 1e-9 * scale)
    assert ok.all(), f"{name}: worst relative error {np.max(err / np.abs(exact))}"


def test_time_input_reduces_to_scalar_se_derivatives():
    """gamma = t: D kappa = -r/l^2 kappa and D D' kappa = (1/l^2 - r^2/l^4) kappa."""
    k = SE(2.0, (0.3,))
    t, tp = np.array([[0.1], [0.5]]), np.array([[0.4], [0.25]])
    one, zero = np.ones_like(t), np.zeros_like(t)
    T = time_derivatives(t, one, zero, tp, one, zero, k)
    r, l2 = (t - tp)[:, 0], 0.09
    kap = 2.0 * np.exp(-r * r / (2 * l2))
    np.testing.assert_allclose(T.D, -r / l2 * kap, rtol=1e-12)
    np.testing.assert_allclose(T.DDp, (1 / l2 - r * r / l2**2) * kap, rtol=1e-12)
    np.testing.assert_allclose(T.DDDpDp, (3 / l2**2 - 6 * r**2 / l2**3 + r**4 / l2**4) * kap, rtol=1e-12)


def synthetic(n=120, seed=0):
    """A trajectory x(t) around a known desired trajectory x_d(t) (2-D), exact derivatives."""
    t = np.linspace(0, 6, n)
    xd, dxd, ddxd = curve(t)
    x, dx, ddx = curve(t - 0.05)  # the hand lags the intention
    x = x + 0.003
    return t, xd, dxd, ddxd, x, dx, ddx


@pytest.mark.parametrize("gamma", ["t", "x", "xv"])
def test_exact_limit_gives_the_linear_impedance_force(gamma):
    """EMV of x_d at the truth with zero variance, deterministic impedance at the truth, u_eps off."""
    t, xd, dxd, ddxd, x, dx, ddx = synthetic()
    m, d, k = 1.7, 23.0, 410.0
    n_g = {"t": 1, "x": 2, "xv": 4}[gamma]
    for axis in (0, 1):
        u = m * (ddxd[:, axis] - ddx[:, axis]) + d * (dxd[:, axis] - dx[:, axis]) + k * (xd[:, axis] - x[:, axis])
        emv = (xd[:, axis], dxd[:, axis], ddxd[:, axis])
        inp = inputs(t, x, dx, ddx, axis, gamma, mu_xd=emv)
        pri = Priors(m, d, k, SE(0.0, (0.2,) * n_g), noise=1e-4)
        train, test = inp.subset(slice(0, None, 3)), inp.subset(slice(1, None, 3))
        model = BayesianImpedanceModel(pri).fit(train, u[::3])
        mean, var = model.predict_force(test)
        np.testing.assert_allclose(mean, u[1::3], rtol=1e-6, atol=1e-6 * np.max(np.abs(u)))
        xd_mean, xd_var = model.infer_desired(test)
        np.testing.assert_allclose(xd_mean, xd[1::3, axis], rtol=1e-6)
        assert np.all(xd_var == 0.0)


def test_impedance_kernel_is_a_valid_covariance():
    """Proposition 3.1: the kernel matrix is symmetric positive semi-definite (gamma = x, random d, k)."""
    t, *_, x, dx, ddx = synthetic(80)
    pri = Priors(2.0, 20.0, 300.0, SE(1e-4, (0.05, 0.05)), noise=0.0, sigma_m2=0.1,
                 d=SE(4.0, (0.05, 0.05, 0.1, 0.1)), k=SE(100.0, (0.05, 0.05, 0.1, 0.1)))
    inp = inputs(t, x, dx, ddx, 0, "x", mu_xd=(x[:, 0] + 0.002, dx[:, 0], ddx[:, 0]))
    K = impedance_kernel(pri, inp, inp)
    np.testing.assert_allclose(K, K.T, rtol=1e-12, atol=1e-15)
    eig = np.linalg.eigvalsh(K)
    assert eig.min() > -1e-9 * eig.max()
    np.testing.assert_allclose(impedance_kernel(pri, inp, inp, diag=True), np.diag(K), rtol=1e-12)


def test_model_recovers_the_desired_trajectory_from_forces():
    """Forces of a known impedance about x_d: the inferred x_d is closer to x_d than x is."""
    t, xd, dxd, ddxd, x, dx, ddx = synthetic(200)
    m, d, k = 2.0, 30.0, 500.0
    axis = 0
    u = m * (ddxd[:, axis] - ddx[:, axis]) + d * (dxd[:, axis] - dx[:, axis]) + k * (xd[:, axis] - x[:, axis])
    inp = inputs(t, x, dx, ddx, axis, "t")
    model = BayesianImpedanceModel(Priors(m, d, k, SE(1e-4, (0.3,)), noise=1e-4)).fit(inp, u)
    mean, var = model.infer_desired(inp)
    assert np.sqrt(np.mean((mean - xd[:, axis]) ** 2)) < 0.1 * np.sqrt(np.mean((x[:, axis] - xd[:, axis]) ** 2))
    assert np.all(var < 1e-4)


def test_metrics_of_known_predictions():
    real = np.array([[0.0, 1.0], [2.0, 3.0], [4.0, 5.0], [6.0, 7.0]])
    assert metrics.smse(real, real) == 0.0
    assert metrics.smse(real, np.full_like(real, real.mean(0))) == pytest.approx(1.0)
    # the trivial model (training mean and variance) has MSLL 0
    train = real.copy()
    assert metrics.msll(real, np.tile(train.mean(0), (4, 1)), np.tile(train.var(0), (4, 1)), train) == \
        pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="constant"):
        metrics.smse(np.ones((3, 1)), np.zeros((3, 1)))


def test_se_matrix_matches_its_definition():
    a, b = np.array([[0.0, 0.0], [0.1, 0.0]]), np.array([[0.0, 0.05]])
    K = kernels.se_matrix(a, b, KERN)
    expect = 0.7 * np.exp(-0.5 * np.array([0.05**2 / 0.05**2, 0.1**2 / 0.06**2 + 1.0]))
    np.testing.assert_allclose(K[:, 0], expect, rtol=1e-12)


def test_matrix_contractions_and_weighted_sum_agree_with_the_broadcast_derivatives():
    t, tp = np.linspace(0, 2, 7), np.linspace(0.3, 2.5, 5)
    ga, va, wa = curve(t)
    gb, vb, wb = curve(tp, 0.4)
    T = time_derivatives(ga[:, None], va[:, None], wa[:, None], gb[None], vb[None], wb[None], KERN)
    M = kernels.time_derivatives_matrix(ga, va, wa, gb, vb, wb, KERN)
    for name in ("k", "D", "Dp", "DD", "DpDp", "DDp", "DDDp", "DDpDp", "DDDpDp"):
        np.testing.assert_allclose(getattr(M, name), getattr(T, name), rtol=1e-9, atol=1e-12)
    c4, c3, c2, c11, c1, c0 = 1.3, -0.7, 2.1, 0.4, 5.0, 11.0
    expect = (c4 * T.DDDpDp + c3 * (T.DDDp + T.DDpDp) + c2 * (T.DD + T.DpDp) + c11 * T.DDp
              + c1 * (T.D + T.Dp) + c0 * T.k)
    got = kernels.weighted_sum(kernels.contractions_matrix(ga, va, wa, gb, vb, wb, KERN), c4, c3, c2, c11, c1, c0)
    np.testing.assert_allclose(got, expect, rtol=1e-9, atol=1e-12 * np.abs(expect).max())


def test_force_xd_covariance_is_eq_3_31():
    from hicdev.analysis.bayesian.model import force_xd_covariance

    t, *_, x, dx, ddx = synthetic(30)
    pri = Priors(2.0, 20.0, 300.0, SE(1e-4, (0.05, 0.05)), noise=1e-4)
    a = inputs(t, x, dx, ddx, 0, "x")
    star = a.subset(slice(0, None, 4))
    zero = np.zeros_like(star.gamma)
    T = time_derivatives(a.gamma[:, None], a.dgamma[:, None], a.ddgamma[:, None], star.gamma[None], zero[None],
                         zero[None], pri.xd)
    np.testing.assert_allclose(force_xd_covariance(pri, a, star), 2.0 * T.DD + 20.0 * T.D + 300.0 * T.k,
                               rtol=1e-9, atol=1e-15)


def test_model_with_the_impedance_off_is_the_naive_gp_it_copied():
    """Algorithm 3.1 step 3: with every impedance EMV zero and sigma_v^2 = 0 the model is u_eps alone, the
    naive GP's SE and white noise copied, so its predictions equal scikit-learn's (same 1/2 convention)."""
    from hicdev.analysis.bayesian.naive import train_naive

    rng = np.random.default_rng(5)
    t = np.linspace(0.0, 6.0, 40)
    x, dx, ddx = curve(t)
    u = np.sin(2.0 * t) + 0.05 * rng.standard_normal(t.size)
    for gamma in ("t", "x"):
        tr, te = inputs(t[::2], x[::2], dx[::2], ddx[::2], 0, gamma), inputs(t[1::2], x[1::2], dx[1::2], ddx[1::2], 0, gamma)
        naive = train_naive(tr.xibar, u[::2], seed=0)
        pri = Priors(0.0, 0.0, 0.0, SE(1e-6, (0.3,) * tr.gamma.shape[1]), noise=0.0, u_eps=naive.se,
                     u_eps_white=naive.noise)
        mean, var = BayesianImpedanceModel(pri).fit(tr, u[::2]).predict_force(te)
        n_mean, n_var = naive.predict(te.xibar)
        assert np.allclose(mean, n_mean, rtol=1e-6, atol=1e-8 * np.std(u)), gamma
        assert np.allclose(var, n_var, rtol=1e-5, atol=1e-8), gamma
