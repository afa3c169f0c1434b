# Diagnostic probe behind docs/tuning.md ("SQP: the voltage limit in the model"); run from the repository root:
#     python docs/probes/valley_line.py configs/tune_proposed.toml
"""The training loss along its steepest descent direction at CMA-ES's best point after 8 generations
(the seed's own run): (f - f0) / f0, and its departure from the linear prediction, at three scales."""

import sys

import jax.numpy as jnp
import numpy as np

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()
from fatjax.config.load import load_config  # noqa: E402
from tuning.methods import Box, Cmaes, batched_value_and_grad  # noqa: E402
from tuning.objective import initial_theta  # noqa: E402
from tuning.train import objective_of, setup  # noqa: E402

pb = setup(load_config(sys.argv[1]))
obj = objective_of(pb)
theta0 = initial_theta(pb.params, pb.spec)
box = Box(dict(pb.spec.bounds), theta0)
cm = Cmaes(pb.spec, obj, pb.spec.seed, box)
st = cm.init(theta0)
for k in range(8):
    st, _ = cm.step(st, k)
z0 = st["best_z"].copy()
vg = batched_value_and_grad(obj, box, pb.spec.mode, 1)
f0, g = vg(z0[None], obj.data)
f0, g = float(f0[0]), g[0]
d = -g / np.linalg.norm(g)
print("f0", f0, "|g|", np.linalg.norm(g), "g", g)
L = cm._losses  # CMA-ES's batched (population x scenarios) forward call
for scale in (1e-2, 1e-4, 1e-6):
    s = np.linspace(-scale, scale, 21)
    Z = np.clip(z0[None] + s[:, None] * d[None], 0, 1)
    fs = []
    for i in range(0, len(Z), cm.population):
        chunk = Z[i:i + cm.population]
        pad = np.concatenate([chunk, np.repeat(chunk[-1:], cm.population - len(chunk), 0)])
        fs.extend(np.asarray(L(jnp.asarray(pad), obj.data))[: len(chunk)])
    fs = np.asarray(fs)
    lin = f0 + s * np.dot(g, d)
    print(f"scale {scale}: (f - f0)/f0:", " ".join(f"{x:.3e}" for x in (fs - f0) / f0))
    print("   minus linear/f0:", " ".join(f"{x:.2e}" for x in (fs - lin) / f0))
