# Diagnostic probe behind docs/tuning.md ("Diagnosis"); run from the repository root: python docs/probes/<name>.py CONFIG N [--set-style overrides]
"""Plain scipy L-BFGS-B vs the shipped lbfgsb method on the same objective."""

import sys
import time

import numpy as np
from jax.flatten_util import ravel_pytree
from scipy.optimize import minimize

from fatjax.config.load import load_config
from tuning.methods import Box, Lbfgsb, full_value_and_grad
from tuning.objective import initial_theta
from tuning.train import drive, make_evaluator, objective_of, setup

cfg_path = sys.argv[1] if len(sys.argv) > 1 else "configs/tune_proposed.toml"
nev = int(sys.argv[2]) if len(sys.argv) > 2 else 30
sets = sys.argv[3:]
cfg = load_config(cfg_path, sets) if sets else load_config(cfg_path)
t0 = time.perf_counter()
pb = setup(cfg)
print("setup", time.perf_counter() - t0, flush=True)
obj = objective_of(pb)
theta0 = initial_theta(pb.params, pb.spec)
box = Box(dict(pb.spec.bounds), theta0)
vg = full_value_and_grad(obj, pb.spec.mode)
ev = make_evaluator(pb.static, pb.spec)


def val(z):
    return float(ev(box.host_theta(z), pb.params, pb.val, pb.val_limits)[0])


t0 = time.perf_counter()
vg(box.host_theta(box.from_theta(theta0)), obj.data)[0].block_until_ready()
print("compile vg", time.perf_counter() - t0, flush=True)
v0 = val(box.from_theta(theta0))
print("initial val", v0)
hist = []


def fg(z):
    v, g = vg(box.host_theta(z), obj.data)
    g = np.asarray(ravel_pytree(g)[0]) * box.width
    hist.append(float(v))
    return float(v), g.astype(np.float64)


z0 = np.clip(box.from_theta(theta0), 0, 1)
print("z0", z0, "grad0", fg(z0)[1])
hist.clear()
t0 = time.perf_counter()
res = minimize(fg, z0, jac=True, method="L-BFGS-B", bounds=[(0, 1)] * box.dim, options={"maxfun": nev, "maxiter": nev})
print("plain: wall", time.perf_counter() - t0, res.message, "nfev", res.nfev)
print("plain losses", " ".join(f"{x:.3g}" for x in hist))
print("plain best train", min(hist) / hist[0], "val x", val(res.x) / v0, "z", res.x)
import os  # noqa: E402

if os.environ.get("PLAIN_ONLY"):
    sys.exit(0)
m = Lbfgsb(pb.spec, obj, pb.spec.seed, box)
t0 = time.perf_counter()
th, best_theta, history, sk = drive(pb, m, iterations=nev, validate_every=1, progress=False)
print("shipped: wall", time.perf_counter() - t0)
print("shipped losses", " ".join(f"{r['loss']:.3g}" for r in history[1:]))
print("shipped val x", history[-1]["best_val_loss"] / v0, "z", box.from_theta(best_theta))
