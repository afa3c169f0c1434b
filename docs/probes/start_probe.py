# Diagnostic probe behind docs/tuning.md ("Peaks as candidates, and the model solved exactly"); run from the repository root:
#   python docs/probes/start_probe.py CONFIG MAXFUN START [START ...]
# START: config (the config's gains), center (z = 0.5), corner:<c> (every z = c), race:<race.json>:<method>
# (that method's best gains), race:<race.json>:<method>:<iteration> (its point then), or z:<z1>,<z2>,... (box coordinates in the Box's flat order).
"""Plain scipy L-BFGS-B on the tuning objective from given starts: where each ends, how fast."""

import json
import sys
import time

import numpy as np

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults(whole_loops=True)  # as `fatjax-tune race` compiles

from jax.flatten_util import ravel_pytree  # noqa: E402
from scipy.optimize import minimize  # noqa: E402

from fatjax.config.load import load_config  # noqa: E402
from tuning.methods import Box, full_value_and_grad  # noqa: E402
from tuning.objective import initial_theta  # noqa: E402
from tuning.train import make_evaluator, objective_of, setup  # noqa: E402

cfg_path, nev, starts = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
pb = setup(load_config(cfg_path))
obj = objective_of(pb)
theta0 = initial_theta(pb.params, pb.spec)
box = Box(dict(pb.spec.bounds), theta0)
vg = full_value_and_grad(obj, pb.spec.mode)
ev = make_evaluator(pb.static, pb.spec)
names = sorted(theta0)


def val(z):
    return float(ev(box.host_theta(z), pb.params, pb.val, pb.val_limits)[0])


def start_z(s):
    if s == "config":
        return np.clip(box.from_theta(theta0), 0, 1)
    if s == "center":
        return np.full(box.dim, 0.5)
    if s.startswith("corner:"):
        return np.full(box.dim, float(s.split(":")[1]))
    if s.startswith("z:"):
        return np.array([float(x) for x in s[2:].split(",")])
    _, path, method, *step = s.split(":")
    res = json.load(open(path))["results"][method]
    if step:  # the point the method returned at that iteration (race.json's history)
        row = res["history"][int(step[0])]
        g = {k: [row[f"{k}[{i}]"] for i in range(np.size(theta0[k]))] if f"{k}[0]" in row else row[k] for k in theta0}
    else:
        g = res["best_gains"]
    return np.clip(box.from_theta({k: np.log(np.asarray(g[k], dtype=float)) for k in theta0}), 0, 1)


vg(box.host_theta(start_z("config")), obj.data)[0].block_until_ready()
v0 = val(start_z("config"))
print(f"initial (config gains) validation loss {v0:.4e}; z order {names}", flush=True)
for s in starts:
    z0 = start_z(s)
    hist, t0 = [], time.perf_counter()

    def fg(z, hist=hist, t0=t0):
        v, g = vg(box.host_theta(z), obj.data)
        hist.append((time.perf_counter() - t0, float(v)))
        return float(v), (np.asarray(ravel_pytree(g)[0]) * box.width).astype(np.float64)

    res = minimize(fg, z0, jac=True, method="L-BFGS-B", bounds=[(0, 1)] * box.dim, options={"maxfun": nev, "maxiter": nev})
    best = np.minimum.accumulate([v for _, v in hist])
    marks = " ".join(f"{t:.0f}s:{b:.3e}" for (t, _), b in list(zip(hist, best, strict=True))[:: max(1, len(hist) // 8)])
    print(f"{s}: start train {hist[0][1]:.4e}; {len(hist)} calls {hist[-1][0]:.1f} s; best train {best[-1]:.4e}; "
          f"val {val(res.x):.4e} ({val(res.x) / v0:.4f}x); {res.message}", flush=True)
    print("   best-so-far", marks)
    print("   z0", np.round(z0, 3).tolist(), "\n   z ", np.round(res.x, 3).tolist())
    print("   gains", {k: np.round(np.exp(np.asarray(v)), 3).tolist() for k, v in box.host_theta(res.x).items()}, flush=True)
