"""Virtual coupling of two wrist handles (thesis eq. 5.15), rendered stably through a sampled loop.

    d_k    = theta_2,k - theta_1,k                         (the angles read at SYNC k)
    tau_1  = k_VC d_k + b_VC (d_k - d_k-1) / T,   tau_2 = -tau_1

each clipped to the rig's torque limit; uncoupled (solo trials) both are 0.
The spring is eq. 5.15; the damper b_VC is this project's addition, and the
only one: at b_VC = 0 the law is the thesis's.

Why the damper (docs/wrist-rig.md, "Virtual coupling", has the numbers).
Relative to each other the two handles are one mass J/2 on the spring k_VC
with damping b/2 (J = 0.005 kg m^2 hand and manipulandum, b = 0.021 N m s/rad
wrist and bearing, per handle). The rendered spring acts T_d late: the angle
is sampled at SYNC, the command reaches the module some latency L after it
(0 in lockstep; on the real bus after four TPDOs and the computation, about
0.6 ms at 1 Mbit/s; a full period if the module applied RPDOs on SYNC), is
held over a period (zero-order hold: T/2 on average), and the current loop
lags 1/(2 pi f_c) (80 us at an assumed 2 kHz). A late spring is a spring
minus a damper of k_VC T_d: the relative mode grows once k_VC T_d > b/2.
In lockstep (T_d = T/2 + 80 us) that is k_VC > 18 N m/rad: 17.2 decays,
34.4 limit-cycles at the torque limit, which is what the plain spring did
(Colgate & Schenkel 1997 give the same bound, b > K T / 2, for a sampled
wall).

The damper cancels that: b_VC = k_VC T_d for the worst delay above,
T_d = T (one cycle late) + T/2 (hold) + 1/(2 pi f_c) (the default
``damping``). It acts on the backward difference of the angles read, which
lags T/2 itself, so at the coupled mode (about 19 Hz at 34.4 N m/rad) it is
99 % a damper; the relative mode's net damping is then at least b/2 > 0 for
any latency from 0 to one cycle (and k_VC (T_d - T/2 - 80 us) more with
less), i.e. the coupling no longer feeds energy into the pair. The sensor
filters do not enter: the coupling reads only the encoders. Quantisation: one
count per period (2 pi / 20 000 rad in 1 ms) is 0.31 rad/s in the estimate,
b_VC x 0.31 = 0.017 N m at 34.4 N m/rad, RMS about 0.007 N m (below the
TRT-100's noise); no filter, since a filter's lag would be delay the damper
must cover again. Strict passivity against any passive hand up to the Nyquist
frequency (Colgate: b > K T/2 + |B| with b the handle's own bearing damping
alone) is out of reach at either stiffness with a 0.001 N m s/rad bearing;
the claim here is the weaker, measured one: the pair's energy decays.
"""

from __future__ import annotations

import math

CURRENT_LOOP_HZ = 2000.0  # the amplifier's current loop (assumed, docs/devices.md "Wrist rig")


def compensating_damping(stiffness: float, period: float, current_loop_hz: float = CURRENT_LOOP_HZ) -> float:
    """b_VC = k_VC T_d, T_d = 1.5 periods (one late, half held) + the current loop's time constant (N m s/rad)."""
    return stiffness * (1.5 * period + 1.0 / (2.0 * math.pi * current_loop_hz))


class VirtualCoupling:
    """Spring ``stiffness`` (N m/rad) and damper ``damping`` (N m s/rad; None: :func:`compensating_damping`)."""

    def __init__(self, stiffness: float, torque_limit: float, coupled: bool = True, period: float = 0.001,
                 damping: float | None = None):
        if not (stiffness >= 0 and math.isfinite(stiffness)):
            raise ValueError(f"virtual spring stiffness must be a finite number >= 0 N m/rad, got {stiffness!r}")
        if not torque_limit > 0:
            raise ValueError(f"torque limit must be > 0 N m, got {torque_limit!r}")
        if not period > 0:
            raise ValueError(f"control period must be > 0 s, got {period!r}")
        if damping is None:
            damping = compensating_damping(stiffness, period)
        if not (damping >= 0 and math.isfinite(damping)):
            raise ValueError(f"virtual damping must be a finite number >= 0 N m s/rad, got {damping!r}")
        self.stiffness, self.torque_limit, self.coupled = float(stiffness), float(torque_limit), coupled
        self.period, self.damping = float(period), float(damping)
        self._last: float | None = None  # the last cycle's angle difference

    def reset(self) -> None:
        """Forget the last angles (the next cycle's damper term is 0): after a stop, or a new trial."""
        self._last = None

    def torques(self, angle_1: float, angle_2: float) -> tuple[float, float]:
        """The torques (N m) on handles 1 and 2 for the angles (rad) read this cycle (call once a cycle)."""
        d = angle_2 - angle_1
        last, self._last = self._last, d
        if not self.coupled:
            return 0.0, 0.0
        tau = self.stiffness * d
        if last is not None:
            tau += self.damping * (d - last) / self.period
        lim = self.torque_limit
        tau = -lim if tau < -lim else lim if tau > lim else tau
        return tau, -tau
