# Diagnostic probe behind docs/tuning.md ("SQP"); run from the repository root:
#     python docs/probes/sqp_jacobian.py configs/tune_proposed.toml
"""sqp's Jacobian of [smooth, c_1 .. c_B] on the training set (tuning.objective.make_batch_parts_jacobian),
by reverse mode (per scenario, two cotangents) and by forward mode (one tangent per tuned scalar):
first call (compilation) and median of 3, and their agreement."""

import sys
import time

import jax
import numpy as np

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()
from fatjax.config.load import load_config  # noqa: E402
from tuning.objective import initial_theta, make_batch_parts_jacobian  # noqa: E402
from tuning.spec import parse_tune  # noqa: E402
from tuning.train import setup  # noqa: E402

pb = setup(load_config(sys.argv[1]))
theta = initial_theta(pb.params, pb.spec)
args = (pb.params, pb.train, pb.train_limits)
out = {}
for mode in ("reverse", "forward"):
    spec = parse_tune(load_config(sys.argv[1], {"tune.mode": mode}))
    f = jax.jit(make_batch_parts_jacobian(pb.static, spec))
    t = time.perf_counter()
    jax.block_until_ready(f(theta, *args))
    first = time.perf_counter() - t
    times = []
    for _ in range(3):
        t = time.perf_counter()
        out[mode] = jax.block_until_ready(f(theta, *args))
        times.append(time.perf_counter() - t)
    print(f"{mode}: first call {first:.1f} s, median {sorted(times)[1]:.3f} s", flush=True)
(ur, jr), (uf, jf) = out["reverse"], out["forward"]
print("largest relative difference of J:", float(np.max(np.abs(np.asarray(jr) - np.asarray(jf))) / np.max(np.abs(np.asarray(jf)))))
