# Diagnostic probe behind docs/tuning.md ("Diagnosis"); run from the repository root: python docs/probes/<name>.py CONFIG N [--set-style overrides]
import sys

import numpy as np
from jax.flatten_util import ravel_pytree

from fatjax.config.load import load_config
from tuning.methods import Box, full_value_and_grad
from tuning.objective import initial_theta
from tuning.train import make_evaluator, objective_of, setup

pb = setup(load_config(sys.argv[1], sys.argv[2:]))
obj = objective_of(pb)
theta0 = initial_theta(pb.params, pb.spec)
box = Box(dict(pb.spec.bounds), theta0)
ev = make_evaluator(pb.static, pb.spec)
z0 = np.clip(box.from_theta(theta0), 0, 1)
def f(z):
    return float(ev(box.host_theta(z), *obj.data)[0])
vg = full_value_and_grad(obj, pb.spec.mode)
v, g = vg(box.host_theta(z0), obj.data)
g = np.asarray(ravel_pytree(g)[0]) * box.width
print("loss", float(v), "fwd", f(z0))
for h in (1e-3, 1e-5):
    fd = np.array([(f(z0 + h * e) - f(z0 - h * e)) / (2 * h) for e in np.eye(box.dim)])
    print("h", h)
    print(" ad", g)
    print(" fd", fd)
# per-scenario pieces at z0
_, (losses, m) = ev(box.host_theta(z0), *obj.data)
print("mse_task", np.asarray(m.mse_task))
print("peakV/limit", np.asarray(m.peak_voltage) / np.asarray(obj.data[2]))
