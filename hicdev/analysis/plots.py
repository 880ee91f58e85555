"""Report plots of chapter 4, drawn with matplotlib's Agg canvas (no display, no pyplot state).

- :func:`plot_jerk_esd`: averaged ESDs psi_UP, psi_P and psi_FB of the jerks per axis
  with the high-pass cut-offs as vertical lines (Fig. 4.5);
- :func:`plot_endpoint_ellipses`: endpoint ellipses of the Cartesian inertia, damping and
  stiffness M_x, D_x, K_x (eqs. 2.29-2.31) derived from pi, D_q and K_q (Fig. 4.10);
- :func:`plot_ellipses`: the same for several estimates and the truth, with a legend;
- :func:`plot_nrmse_time`: NRMSE of the variational dynamics over the time since the
  perturbation onset per method (Fig. 4.6);
- :func:`write_report_plots`: the ESDs and ellipses as PNGs into a folder.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .fji import ArmGeometry, JerkESD, as_arm, cartesian_matrix, inverse_kinematics
from .regressor import inertia_matrix


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=120)
    return path


def plot_jerk_esd(esd: JerkESD, cutoff_hz: Sequence[float] | None, path: str | Path, f_max_hz: float = 30.0) -> Path:
    """Fig. 4.5b: psi_UP, psi_P and psi_FB per axis on log axes, cut-offs marked."""
    fig = Figure(figsize=(9, 3.6), layout="constrained")
    band = (esd.freqs > 0) & (esd.freqs <= f_max_hz)
    f = esd.freqs[band]
    for axis in range(2):
        ax = fig.add_subplot(1, 2, axis + 1)
        ax.loglog(f, esd.psi_up[band, axis], label=r"$\psi_{UP}$")
        ax.loglog(f, esd.psi_p[band, axis], label=r"$\psi_{P}$")
        fb = esd.psi_fb[band, axis]
        ax.loglog(f[fb > 0], fb[fb > 0], ".", markersize=2, label=r"$\psi_{FB}$ (> 0)")
        if cutoff_hz is not None:
            ax.axvline(cutoff_hz[axis], color="k", linestyle="--", label=f"$f_c$ = {cutoff_hz[axis]:.2f} Hz")
        ax.set_title(f"jerk ESD, axis $x_{axis + 1}$")
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel(r"$\psi$ [m$^2$/s$^4$]")
        ax.legend(fontsize=8)
    return _save(fig, Path(path))


def ellipse_points(matrix: np.ndarray, n: int = 200) -> np.ndarray:
    """(n, 2) outline of the ellipse of the symmetric part of a 2x2 matrix: the image of the
    unit circle, so the semi-axes are its eigenvalues along its eigenvectors."""
    sym = 0.5 * (np.asarray(matrix, dtype=float) + np.asarray(matrix, dtype=float).T)
    theta = np.linspace(0, 2 * np.pi, n)
    return (sym @ np.stack([np.cos(theta), np.sin(theta)])).T


def plot_endpoint_ellipses(
    pi: np.ndarray,
    D_q: np.ndarray,
    K_q: np.ndarray,
    arm: ArmGeometry | Sequence[float],
    positions: Sequence[Sequence[float]],
    path: str | Path,
) -> Path:
    """Fig. 4.10: M_x, D_x, K_x ellipses of one estimate centred on each hand position."""
    return plot_ellipses({"estimate": (pi, D_q, K_q)}, arm, positions, path)


def plot_ellipses(
    estimates: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]],
    arm: ArmGeometry | Sequence[float],
    positions: Sequence[Sequence[float]],
    path: str | Path,
    truth: str | None = None,
) -> Path:
    """Fig. 4.10 comparing estimates: label -> (pi, D_q, K_q); the ``truth`` label is drawn black and
    solid, every other label in its own colour, dashed. One scale per panel for all of them."""
    arm = as_arm(arm)
    positions = np.atleast_2d(np.asarray(positions, dtype=float))
    q = inverse_kinematics(positions, arm)
    fig = Figure(figsize=(12, 4.6), layout="constrained")
    spacing = np.min(np.ptp(positions, axis=0)[np.ptp(positions, axis=0) > 0], initial=0.1)
    names = (("inertia $M_x$", "kg"), ("damping $D_x$", "N s/m"), ("stiffness $K_x$", "N/m"))
    mats = {label: (cartesian_matrix(inertia_matrix(q, pi), q, arm),
                    cartesian_matrix(np.broadcast_to(D, q.shape[:-1] + (2, 2)), q, arm),
                    cartesian_matrix(np.broadcast_to(K, q.shape[:-1] + (2, 2)), q, arm))
            for label, (pi, D, K) in estimates.items()}
    colours = iter(["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"])
    style = {label: (dict(color="k", linestyle="-", linewidth=2.0) if label == truth
                     else dict(color=next(colours), linestyle="--", linewidth=1.3)) for label in estimates}
    for k, (title, unit) in enumerate(names):
        ax = fig.add_subplot(1, 3, k + 1)
        largest = max(np.abs(np.linalg.eigvalsh(0.5 * (m + np.swapaxes(m, -1, -2)))).max()
                      for ms in mats.values() for m in [ms[k]])
        scale = 0.4 * spacing / largest  # the largest semi-axis spans 40 % of the spacing
        for label, ms in mats.items():
            for i, (centre, m) in enumerate(zip(positions, ms[k])):
                outline = centre + scale * ellipse_points(m)
                ax.plot(outline[:, 0], outline[:, 1], label=label if i == 0 else None, **style[label])
        ax.plot(positions[:, 0], positions[:, 1], "k+", label="hand position")
        ax.set_aspect("equal")
        ax.set_title(f"{title}\n(1 m on the plot = {1 / scale:.3g} {unit})", fontsize=10)
        ax.set_xlabel("$x_1$ [m]")
        ax.set_ylabel("$x_2$ [m]")
        ax.legend(fontsize=7, loc="best")
    return _save(fig, Path(path))


NRMSE_PANELS = (("dx", r"$\delta x$"), ("dxd", r"$\delta \dot x$"), ("dxdd", r"$\delta \ddot x$"),
                ("du_ext", r"$\delta u_{ext}$"))


def plot_nrmse_time(estimated: dict[str, Sequence], truth: Sequence, fs: float, path: str | Path) -> Path:
    """Fig. 4.6: NRMSE (eq. 4.28) of each method's variational dynamics against the true ones over
    the time since the perturbation onset; mean over perturbed trials with a band of +- 1 SD."""
    from .metrics import nrmse

    fig = Figure(figsize=(11, 6), layout="constrained")
    for k, (attr, name) in enumerate(NRMSE_PANELS):
        ax = fig.add_subplot(2, 2, k + 1)
        for method, variationals in estimated.items():
            curves = 100.0 * np.array([nrmse(getattr(t, attr), getattr(e, attr)) for e, t in zip(variationals, truth)])
            t_ms = np.arange(curves.shape[1]) / fs * 1e3
            mean, sd = curves.mean(axis=0), curves.std(axis=0)
            (line,) = ax.plot(t_ms, mean, label=f"{method} (mean)")
            ax.fill_between(t_ms, mean - sd, mean + sd, color=line.get_color(), alpha=0.2, label=f"{method} ± 1 SD")
        ax.set_title(f"NRMSE of {name}")
        ax.set_yscale("log")  # the methods differ by orders of magnitude (ERD in position)
        ax.set_xlabel("time since perturbation onset [ms]")
        ax.set_ylabel("NRMSE [%] (log scale)")
        ax.legend(fontsize=7)
    return _save(fig, Path(path))


def write_report_plots(
    folder: str | Path,
    esd: JerkESD | None,
    cutoff_hz: Sequence[float] | None,
    pi: np.ndarray,
    D_q: np.ndarray,
    K_q: np.ndarray,
    arm: ArmGeometry | Sequence[float],
    positions: Sequence[Sequence[float]],
) -> list[Path]:
    """Write jerk_esd.png (if ESDs are given) and endpoint_ellipses.png; returns the paths."""
    folder = Path(folder)
    paths = []
    if esd is not None:
        paths.append(plot_jerk_esd(esd, cutoff_hz, folder / "jerk_esd.png"))
    paths.append(plot_endpoint_ellipses(pi, D_q, K_q, arm, positions, folder / "endpoint_ellipses.png"))
    return paths
