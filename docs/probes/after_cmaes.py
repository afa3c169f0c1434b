# Diagnostic probe behind docs/tuning.md ("SQP"); run from the repository root:
#     python docs/probes/after_cmaes.py configs/tune_proposed.toml
"""From CMA-ES's best point after 8 generations (the seed's own run, what `sqp` explores): plain scipy
L-BFGS-B (minimize, maxfun 25) with a callback printing each iterate's loss and largest effort / limit,
then the project's gauss_newton for 45 s, printing its best training and validation loss and damping."""

import sys
import time

import numpy as np
from scipy.optimize import minimize

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()
from fatjax.config.load import load_config  # noqa: E402
from tuning.methods import Box, Cmaes, GaussNewton, batched_value_and_grad  # noqa: E402
from tuning.objective import initial_theta  # noqa: E402
from tuning.train import make_evaluator, objective_of, setup  # noqa: E402

pb = setup(load_config(sys.argv[1]))
spec = pb.spec
obj = objective_of(pb)
theta0 = initial_theta(pb.params, spec)
box = Box(dict(spec.bounds), theta0)
ev = make_evaluator(pb.static, spec)
cm = Cmaes(spec, obj, spec.seed, box)
st = cm.init(theta0)
t0 = time.perf_counter()
for k in range(8):
    st, _ = cm.step(st, k)
print("cma", time.perf_counter() - t0, st["best_f"], flush=True)
z0 = st["best_z"].copy()
vg = batched_value_and_grad(obj, box, spec.mode, 1)


def info(z):
    loss, (_, m) = ev(box.host_theta(z), *obj.data)
    return float(loss), np.asarray(m.peak_voltage) / np.asarray(pb.train_limits)


def val(z):
    return float(ev(box.host_theta(z), pb.params, pb.val, pb.val_limits)[0])


loss, ratio = info(z0)
print("start", loss, np.round(ratio, 5))


def fg(z):
    f, g = vg(np.asarray(z)[None], obj.data)
    return float(f[0]), g[0]


t0 = time.perf_counter()
n = [0]


def cb(z):
    loss, ratio = info(z)
    n[0] += 1
    print(f"  it {n[0]} t {time.perf_counter() - t0:.1f} f {loss:.6g} V/L max {ratio.max():.5f} active {(ratio > 1).sum()} z {np.round(z, 3)}", flush=True)


res = minimize(fg, z0, jac=True, method="L-BFGS-B", bounds=[(0, 1)] * len(z0), options={"maxfun": 25}, callback=cb)
print("L-BFGS-B:", res.message, res.nfev, res.fun)

gn = GaussNewton(spec, obj, spec.seed, box)
s = gn.init(box.host_theta(z0))
gn.warmup(box.host_theta(z0))
t0 = time.perf_counter()
k = 0
while time.perf_counter() - t0 < 45 and not bool(s["done"]):
    s, step = gn.step(s, k)
    k += 1
    print(f"gauss_newton it {k} t {time.perf_counter() - t0:.1f} best {float(s['best_f']):.6g} val {val(s['best_z']):.5g} "
          f"lam {float(s['lam']):.3g} jac {step.grad_evals > 0}", flush=True)
