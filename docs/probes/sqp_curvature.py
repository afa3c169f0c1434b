# Diagnostic probe behind docs/tuning.md ("The voltage wall: why the gradient methods stop short of CMA-ES"); run from the repository root:
#     python docs/probes/sqp_curvature.py configs/tune_proposed.toml 60
"""The shipped sqp (its CMA-ES exploration, then trust-region SQP) for N iterations, printing each trial's
radius, step and loss; then, at its point, the eigenvalues of its BFGS matrix against the Lagrangian's
Hessian by forward differences of its Jacobian (step 1e-4 in z; the penalty's multipliers 2 (w / B)
hinge(c_i) hinge'(c_i)), and the loss after the model step with that Hessian at four radii, with the largest
limit c_i there against its linearisation."""

import sys

import numpy as np

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults(whole_loops=True)  # as fatjax-tune race
from fatjax.config.load import load_config  # noqa: E402
from tuning.methods import Box, Sqp, _hinge_np, sqp_model  # noqa: E402
from tuning.objective import initial_theta  # noqa: E402
from tuning.train import objective_of, setup  # noqa: E402

pb = setup(load_config(sys.argv[1]))
obj = objective_of(pb)
theta0 = initial_theta(pb.params, pb.spec)
box = Box(dict(pb.spec.bounds), theta0)
m = Sqp(pb.spec, obj, pb.spec.seed, box)
m.warmup(theta0)
st = m.init(theta0)
trial = m._trial


def logged(s):
    z0, r0 = s["z"].copy(), float(s["radius"])
    s2, forward, jacobians = trial(s)
    c = s2["u"][1:]
    print(f"radius {r0:.2e}  moved {np.max(np.abs(s2['z'] - z0)):.2e}  loss {float(s2['f']):.10e}  max c {np.max(c):+.2e}", flush=True)
    return s2, forward, jacobians


m._trial = logged
for k in range(int(sys.argv[2])):
    st, info = m.step(st, k)
    if info.done:
        break

z, u, jac = st["z"], st["u"], st["jac"]
b = obj.n  # rows 1 .. b are the limits c_i; any after them are candidate peaks (tune.sqp.peaks)
hv, slope = _hinge_np(u[1:1 + b], m.spec)
lam = 2.0 * m.weight / b * hv * slope
eps, d = 1e-4, len(z)
H = np.zeros((d, d))
for i in range(d):
    step = eps if z[i] + eps <= 1.0 else -eps
    zi = z.copy()
    zi[i] += step
    ji = m._jac(zi, obj.data)[1]
    H[:, i] = ((ji[0] + lam @ ji[1:1 + b]) - (jac[0] + lam @ jac[1:1 + b])) / step
w, V = np.linalg.eigh(0.5 * (H + H.T))
print("BFGS matrix eigenvalues       ", np.array2string(np.linalg.eigvalsh(st["h"]), precision=2))
print("Lagrangian Hessian eigenvalues", np.array2string(w, precision=2))
Hp = (V * np.maximum(w, 1e-9 * w.max())) @ V.T
f0 = float(st["f"])
for r in (1e-3, 1e-2, 3e-2, 1e-1):
    s2 = dict(st, h=Hp, radius=np.asarray(r))
    step = m.model_step(s2)
    ut = m._jac(z + step, obj.data)[0]
    print(f"model step with that Hessian, radius {r:g}: |d| {np.max(np.abs(step)):.2e}  loss {m._cost(z + step):.10e} "
          f"(model {sqp_model(step, u, jac, Hp, m.weight, m.spec, b)[0]:.10e}, at the point {f0:.10e}); "
          f"max c there {np.max(ut[1:1 + b]):+.2e}, linearised {np.max(u[1:1 + b] + jac[1:1 + b] @ step):+.2e}; smooth part {ut[0] - u[0]:+.3e}")
