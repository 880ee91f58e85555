"""The squared-exponential kernel (eq. 3.28) and its analytic time derivatives (eqs. 3.22-3.23).

kappa(gamma, gamma') = s2 exp(-1/2 r^T P r), r = gamma - gamma', P = diag(1 / l^2).
Eq. 3.28 is printed without the 1/2; the hyperparameters the thesis quotes are length
scales l, which we read in the common convention of GP toolboxes (Rasmussen & Williams,
the GPML covSEard the thesis' authors used, scikit-learn's RBF): Lambda = diag(l^2) with
the 1/2.

The impedance kernel needs derivatives of kappa(gamma(t), gamma'(t')) with respect to the
times t and t' of the two samples, up to second order in each. With v = d gamma / dt and
w = d^2 gamma / dt^2 (and v', w' for the second sample), eqs. 3.22-3.23 are the chain rule
through the input. kappa depends on r only, so a derivative with respect to gamma' is minus
one with respect to r; g_n[a, b, ...] below is the n-th derivative tensor of kappa in r
contracted with the vectors a, b, ... (Hermite-like polynomials in u = P r times kappa):

    D kappa     = g1[v]                       D' kappa = -g1[v']
    D^2 kappa   = g2[v, v] + g1[w]            D'^2 kappa = g2[v', v'] - g1[w']
    D D' kappa  = -g2[v, v']
    D^2 D' kappa = -(g3[v, v, v'] + g2[w, v'])
    D D'^2 kappa = g3[v, v', v'] - g2[v, w']
    D^2 D'^2 kappa = g4[v, v, v', v'] + g3[w, v', v'] - g3[v, v, w'] - g2[w, w']

For gamma = t: v = 1, w = 0. Arrays broadcast: pass (nA, 1, n) and (1, nB, n) for a
kernel matrix, (m, n) and (m, n) for its diagonal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SE:
    """Hyperparameters {variance, (length scales)} of one SE kernel, as the thesis writes them."""

    variance: float
    lengthscales: tuple[float, ...]

    def __post_init__(self) -> None:
        if not self.variance >= 0:
            raise ValueError(f"SE variance must be >= 0, got {self.variance!r}")
        if not self.lengthscales or not all(l > 0 for l in self.lengthscales):
            raise ValueError(f"SE length scales must be > 0, got {self.lengthscales!r}")

    @property
    def precision(self) -> np.ndarray:
        return 1.0 / np.asarray(self.lengthscales, float) ** 2

    def check_inputs(self, x: np.ndarray, name: str) -> None:
        if x.shape[-1] != len(self.lengthscales):
            raise ValueError(f"{name}: inputs have {x.shape[-1]} dimensions, the SE kernel "
                             f"{len(self.lengthscales)} length scales")


def se(a: np.ndarray, b: np.ndarray, kern: SE) -> np.ndarray:
    """kappa(a, b): a (..., n) and b (..., n) broadcast against each other."""
    r = a - b
    return kern.variance * np.exp(-0.5 * np.sum(r * r * kern.precision, axis=-1))


def se_matrix(a: np.ndarray, b: np.ndarray, kern: SE) -> np.ndarray:
    """The (len(a), len(b)) kernel matrix, through matrix products (no (nA, nB, n) temporaries)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    P = kern.precision
    r2 = np.sum(a * a * P, 1)[:, None] + np.sum(b * b * P, 1)[None, :] - 2.0 * (a * P) @ b.T
    return kern.variance * np.exp(-0.5 * np.maximum(r2, 0.0))


@dataclass
class TimeDerivatives:
    """kappa and its time derivatives for two sets of samples (D: first sample, Dp: second)."""

    k: np.ndarray
    D: np.ndarray
    Dp: np.ndarray
    DD: np.ndarray
    DpDp: np.ndarray
    DDp: np.ndarray
    DDDp: np.ndarray
    DDpDp: np.ndarray
    DDDpDp: np.ndarray


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=-1)


def time_derivatives(ga, va, wa, gb, vb, wb, kern: SE) -> TimeDerivatives:
    """All derivatives of kappa(gamma_a(t), gamma_b(t')) that eq. 3.21 needs (broadcast shapes)."""
    return assemble(*contractions(ga, va, wa, gb, vb, wb, kern))


def time_derivatives_matrix(ga, va, wa, gb, vb, wb, kern: SE) -> TimeDerivatives:
    """As :func:`time_derivatives` for the (nA, nB) matrices of two sample sets (nA, n), (nB, n)."""
    return assemble(*contractions_matrix(ga, va, wa, gb, vb, wb, kern))


def contractions(ga, va, wa, gb, vb, wb, kern: SE) -> tuple:
    """kappa and the contractions its derivatives are polynomials in (broadcast shapes)."""
    P = kern.precision
    r = ga - gb
    g = kern.variance * np.exp(-0.5 * _dot(r * r, P))
    u = r * P
    # u . a for the four vectors, and a^T P b for each pair
    uv, uw, uvp, uwp = _dot(u, va), _dot(u, wa), _dot(u, vb), _dot(u, wb)
    vv, vpvp = _dot(va * P, va), _dot(vb * P, vb)
    vvp, vwp, wvp, wwp = _dot(va * P, vb), _dot(va * P, wb), _dot(wa * P, vb), _dot(wa * P, wb)
    return g, uv, uw, uvp, uwp, vv, vpvp, vvp, vwp, wvp, wwp


def contractions_matrix(ga, va, wa, gb, vb, wb, kern: SE) -> tuple:
    """:func:`contractions` for the (nA, nB) matrices of two sample sets (nA, n), (nB, n), through
    matrix products: r^T P r = a P a + b P b - 2 a P b, u . v = a P v - b P v with the sample's
    own vector, a^T P b' as products of the two sets (no (nA, nB, n) temporaries)."""
    P = kern.precision
    gaP, gbP = ga * P, gb * P
    vaP, waP = va * P, wa * P
    r2 = np.sum(gaP * ga, 1)[:, None] + np.sum(gbP * gb, 1)[None, :] - 2.0 * gaP @ gb.T
    g = kern.variance * np.exp(-0.5 * np.maximum(r2, 0.0))
    uv = np.sum(gaP * va, 1)[:, None] - vaP @ gb.T
    uw = np.sum(gaP * wa, 1)[:, None] - waP @ gb.T
    uvp = gaP @ vb.T - np.sum(gbP * vb, 1)[None, :]
    uwp = gaP @ wb.T - np.sum(gbP * wb, 1)[None, :]
    vv, vpvp = np.sum(vaP * va, 1)[:, None], np.sum(vb * P * vb, 1)[None, :]
    vvp, vwp, wvp, wwp = vaP @ vb.T, vaP @ wb.T, waP @ vb.T, waP @ wb.T
    return g, uv, uw, uvp, uwp, vv, vpvp, vvp, vwp, wvp, wwp


def assemble(g, uv, uw, uvp, uwp, vv, vpvp, vvp, vwp, wvp, wwp) -> TimeDerivatives:
    """The nine derivative kernels from the contractions (module docstring)."""
    # g1[a] = -(ua) g; g2[a,b] = (ua ub - aPb) g; g3, g4 as in the module docstring
    D = -uv * g
    Dp = uvp * g
    DD = (uv * uv - vv - uw) * g
    DpDp = (uvp * uvp - vpvp + uwp) * g
    DDp = -(uv * uvp - vvp) * g
    g3_vvvp = -uv * uv * uvp + vv * uvp + 2.0 * vvp * uv
    g2_wvp = uw * uvp - wvp
    DDDp = -(g3_vvvp + g2_wvp) * g
    g3_vvpvp = -uv * uvp * uvp + 2.0 * vvp * uvp + vpvp * uv
    g2_vwp = uv * uwp - vwp
    DDpDp = (g3_vvpvp - g2_vwp) * g
    g4 = (uv * uv * uvp * uvp - vv * uvp * uvp - 4.0 * vvp * uv * uvp - vpvp * uv * uv
          + vv * vpvp + 2.0 * vvp * vvp)
    g3_wvpvp = -uw * uvp * uvp + 2.0 * wvp * uvp + vpvp * uw
    g3_vvwp = -uv * uv * uwp + vv * uwp + 2.0 * vwp * uv
    g2_wwp = uw * uwp - wwp
    DDDpDp = (g4 + g3_wvpvp - g3_vvwp - g2_wwp) * g
    return TimeDerivatives(g, D, Dp, DD, DpDp, DDp, DDDp, DDpDp, DDDpDp)


def weighted_sum(c, c4, c3, c2, c11, c1, c0) -> np.ndarray:
    """c4 D^2D'^2 + c3 (D^2D' + DD'^2) + c2 (D^2 + D'^2) + c11 DD' + c1 (D + D') + c0 kappa.

    The combination eq. 3.21 needs (its terms come in these symmetric pairs), from the
    contractions ``c`` with one multiplication by kappa: the same polynomials as
    :func:`assemble`, summed first (tests check both agree).
    """
    g, a, uw, b, uwp, vv, vpvp, vvp, vwp, wvp, wwp = c
    a2, b2, ab = a * a, b * b, a * b
    poly = c0 + c1 * (b - a) + c11 * (vvp - ab) + c2 * (a2 - vv - uw + b2 - vpvp + uwp)
    g3_vvvp = -a2 * b + vv * b + 2.0 * vvp * a
    g3_vvpvp = -a * b2 + 2.0 * vvp * b + vpvp * a
    poly = poly + c3 * (g3_vvpvp - (a * uwp - vwp) - g3_vvvp - (uw * b - wvp))
    if np.any(c4 != 0):
        g4 = a2 * b2 - vv * b2 - 4.0 * vvp * ab - vpvp * a2 + vv * vpvp + 2.0 * vvp * vvp
        g3_wvpvp = -uw * b2 + 2.0 * wvp * b + vpvp * uw
        g3_vvwp = -a2 * uwp + vv * uwp + 2.0 * vwp * a
        poly = poly + c4 * (g4 + g3_wvpvp - g3_vvwp - (uw * uwp - wwp))
    return poly * g
