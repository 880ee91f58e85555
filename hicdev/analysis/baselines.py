"""Baseline estimates of the unperturbed dynamics the thesis compares against (section 4.1).

GOM (the method of ref. [52]): the unperturbed dynamics of a perturbed trial are its
values at the onset plus the averaged unbiased dynamics of all perturbed movements::

    y*_i(t) = y_i(0) + mean_k (y_k(t) - y_k(0)),   y in {x, x', x'', u_ext}

where t runs from the onset and k over every perturbed trial given. Over a balanced
set of perturbation directions the average cancels the perturbation responses and
leaves the mean movement.

ERD (the method of ref. [53]): positions and forces lose their offsets at the onset,
velocities and accelerations are the derivatives of the variational position::

    x* = x(0),  x'* = 0,  x''* = 0,  u_ext* = u_ext(0)

so dx = x - x(0), dx' = x', dx'' = x'' and du_ext = u_ext - u_ext(0).

Both return :class:`~hicdev.analysis.fji.CartesianSegment` objects, turned into joint
space by :func:`~hicdev.analysis.fji.variational_dynamics` exactly as for FJI.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .fji import CartesianSegment


def _unbiased(seg: CartesianSegment) -> tuple[np.ndarray, ...]:
    return tuple(a - a[:1] for a in (seg.x, seg.xd, seg.xdd, seg.u_ext))


def gom_unperturbed(measured: Sequence[CartesianSegment]) -> list[CartesianSegment]:
    """GOM unperturbed segments, one per measured perturbed segment (all of equal length)."""
    if len(measured) == 0:
        raise ValueError("gom_unperturbed: no perturbed trials given")
    lengths = {seg.x.shape[0] for seg in measured}
    if len(lengths) != 1:
        raise ValueError(f"gom_unperturbed: segments must share one length, got {sorted(lengths)}")
    mean = [np.mean(parts, axis=0) for parts in zip(*(_unbiased(seg) for seg in measured))]
    return [
        CartesianSegment(*(a[:1] + m for a, m in zip((seg.x, seg.xd, seg.xdd, seg.u_ext), mean)))
        for seg in measured
    ]


def erd_unperturbed(measured: CartesianSegment) -> CartesianSegment:
    """ERD unperturbed segment: constant onset position and force, zero velocity and acceleration."""
    h = measured.x.shape[0]
    zeros = np.zeros_like(measured.x)
    return CartesianSegment(
        np.repeat(measured.x[:1], h, axis=0), zeros, zeros.copy(), np.repeat(measured.u_ext[:1], h, axis=0)
    )
