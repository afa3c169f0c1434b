# Diagnostic probe behind docs/tuning.md ("The voltage wall: why the gradient methods stop short of CMA-ES"); run from the repository root:
#     python docs/probes/wall_line.py configs/tune_proposed.toml out/race_p90_s8/race.json lbfgsb cmaes
"""The training loss, mse_task and the largest peak / limit - 1 on the straight line (in box coordinates z)
from method A's tuned gains (s = 0) to method B's (s = 1), s from -0.2 to 1.2: one batched call."""

import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()
from fatjax.config.load import load_config  # noqa: E402
from tuning.methods import Box  # noqa: E402
from tuning.objective import initial_theta, make_batch_loss  # noqa: E402
from tuning.train import setup  # noqa: E402

pb = setup(load_config(sys.argv[1]))
theta0 = initial_theta(pb.params, pb.spec)
box = Box(dict(pb.spec.bounds), theta0)
results = json.load(open(sys.argv[2]))["results"]


def z_of(name):
    g = results[name]["best_gains"]
    return box.from_theta({k: jnp.log(jnp.asarray(g[k], float)) for k in theta0})


batch_loss = make_batch_loss(pb.static, pb.spec)


@jax.jit
def along(Z):
    def one(z):
        loss, (_, m) = batch_loss(box.to_theta(z), pb.params, pb.train, pb.train_limits)
        return loss, jnp.max(m.peak_voltage / pb.train_limits) - 1.0, jnp.mean(m.mse_task)

    return jax.vmap(one)(Z)


za, zb = z_of(sys.argv[3]), z_of(sys.argv[4])
s = np.linspace(-0.2, 1.2, 15)
loss, over, task = along(jnp.asarray(np.clip(za[None] + s[:, None] * (zb - za)[None], 0.0, 1.0)))
print(f"z({sys.argv[3]}) = {np.round(za, 4)}\nz({sys.argv[4]}) = {np.round(zb, 4)}")
for si, f, c, t in zip(s, np.asarray(loss), np.asarray(over), np.asarray(task), strict=True):
    print(f"s {si:5.2f}  loss {f:.8e}  peak/limit-1 {c:+.3e}  mse_task {t:.8e}")
