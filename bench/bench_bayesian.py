"""Benchmark: Bayesian-model inference with h = 1000 training points (issue 13: < 2 s).

Inference = Algorithm 3.1 steps 6-7 with the hyperparameters fixed (the naive GP's are given,
not trained): for both axes, build the 1000 x 1000 interaction kernel (eq. 3.25, gamma = x,
mu_m = 3, mu_d = 40, mu_k = 800, x_d {1e-6, (0.2 0.2)}, estimated-force prior on), factor it,
infer x_d (eqs. 3.32-3.33) at the 1000 training inputs and predict the force (eq. 3.24) at 200
validation inputs. Data: a recorded trajectory-following session (SESSION) or, without one,
the reference trajectory of Fig. 3.4 with a lagging hand and the force of a linear impedance.
One BLAS thread (as ``hicdev analyze bayesian`` runs). Five runs; prints best and median.

    .venv/bin/python bench/bench_bayesian.py [SESSION]
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np
from threadpoolctl import threadpool_limits

from hicdev.analysis.bayesian.kernels import SE
from hicdev.analysis.bayesian.model import BayesianImpedanceModel, Priors, inputs

H = 1000
N_TEST = 200
LIMIT_S = 2.0
U_EPS = SE(2.5, (0.1, 0.1, 0.3, 0.3))  # a naive GP's trained SE (the order of the sessions' ones)


def synthetic():
    from hicdev.models.tasks import reference_plan

    plan = reference_plan()
    n = len(plan.x)
    t = np.arange(3 * n) * plan.dt
    xd, dxd, ddxd = (np.tile(a, (3, 1)) for a in (plan.x, plan.v, plan.a))
    lag = 20  # ms
    x, dx, ddx = (np.roll(a, lag, axis=0) for a in (xd, dxd, ddxd))
    u = 3.0 * (ddxd - ddx) + 40.0 * (dxd - dx) + 800.0 * (xd - x)
    return t, x, dx, ddx, u


def recorded(path):
    from hicdev.analysis.bayesian.sessions import read_tracking_session

    s = read_tracking_session(path)
    i = s.select(s.repetitions)
    return s.t[i], s.x[i], s.dx[i], s.ddx[i], s.u[i]


def infer(t, x, dx, ddx, u, train, test):
    for axis in (0, 1):
        inp = inputs(t, x, dx, ddx, axis, "x")
        pri = Priors(3.0, 40.0, 800.0, SE(1e-6, (0.2, 0.2)), 1e-4, u_eps=U_EPS)
        model = BayesianImpedanceModel(pri).fit(inp.subset(train), u[train, axis])
        model.infer_desired(inp.subset(train))
        model.predict_force(inp.subset(test))


def main() -> int:
    data = recorded(sys.argv[1]) if len(sys.argv) > 1 else synthetic()
    n = len(data[0])
    train = np.linspace(0, n - 1, H).astype(int)
    test = np.linspace(0, n - 2, N_TEST).astype(int) + 1
    times = []
    with threadpool_limits(1):
        for _ in range(5):
            t0 = time.perf_counter()
            infer(*data, train, test)
            times.append(time.perf_counter() - t0)
    best, med = min(times), statistics.median(times)
    src = sys.argv[1] if len(sys.argv) > 1 else "synthetic reference trajectory"
    print(f"data: {src}, {n} samples; h = {H} training, {N_TEST} validation, both axes, gamma = x")
    print(f"RESULT bayesian_inference_h{H}_s best={best:.3f} median={med:.3f} (goal < {LIMIT_S} s)")
    return 0 if best < LIMIT_S else 1


if __name__ == "__main__":
    sys.exit(main())
