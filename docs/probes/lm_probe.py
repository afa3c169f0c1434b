# Diagnostic probe behind docs/tuning.md ("Diagnosis"); run from the repository root: python docs/probes/<name>.py CONFIG N [--set-style overrides]
"""Levenberg-Marquardt (optimistix) on per-scenario residuals whose squares sum to the batch loss."""

import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from fatjax.config.load import load_config
from fatjax.runs.batch import replace
from fatjax.sim.rollout import rollout
from tuning.methods import Box
from tuning.objective import effort_of, initial_theta, with_gains
from tuning.train import make_evaluator, objective_of, setup

cfg_path, nsteps = sys.argv[1], int(sys.argv[2])
t0 = time.perf_counter()
pb = setup(load_config(cfg_path))
print("setup", round(time.perf_counter() - t0, 1), flush=True)
spec, static = pb.spec, pb.static
obj = objective_of(pb)
theta0 = initial_theta(pb.params, spec)
box = Box(dict(spec.bounds), theta0)
ev = make_evaluator(static, spec)
B = spec.train_samples
EDGE = 1e-6


def residuals(u, data):
    params, scen, limits = data
    z = 0.5 * (1 + jnp.tanh(0.5 * u))
    theta = box.to_theta(z)

    def one(s, lim):
        m = rollout(replace(with_gains(params, theta, static.controller), s), static).metrics
        task = jnp.sqrt(jnp.where(m.mse_task > 0, m.mse_task, 1.0)) * (m.mse_task > 0)
        pen = jnp.sqrt(spec.weight_effort) * jax.nn.relu(effort_of(m, spec) / lim - 1.0)
        div = jnp.sqrt(spec.divergence_loss)
        return jnp.where(m.diverged, jnp.stack([div, 0.0]), jnp.stack([task, pen])) / jnp.sqrt(B)

    return jax.vmap(one)(scen, limits).reshape(-1), None


z0 = np.clip(box.from_theta(theta0), EDGE, 1 - EDGE)
u0 = jnp.asarray(np.log(z0) - np.log1p(-z0))
solver = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-12)
f_struct = jax.eval_shape(lambda u: residuals(u, obj.data)[0], u0)
state = solver.init(residuals, u0, obj.data, {}, f_struct, None, frozenset())
import equinox as eqx  # noqa: E402

step = eqx.filter_jit(lambda u, st, data: solver.step(residuals, u, data, {}, st, frozenset())[:2])
def lossf(u):
    return float(ev(box.host_theta(0.5 * (1 + np.tanh(0.5 * np.asarray(u)))), *obj.data)[0])
def valf(u):
    return float(ev(box.host_theta(0.5 * (1 + np.tanh(0.5 * np.asarray(u)))), pb.params, pb.val, pb.val_limits)[0])
L0, V0 = lossf(u0), valf(u0)
r0 = residuals(u0, obj.data)[0]
print("sum sq residuals / loss - 1:", float(jnp.sum(r0**2)) / L0 - 1)
t0 = time.perf_counter()
u, st = step(u0, state, obj.data)
jax.block_until_ready(u)
print("compile+first step", round(time.perf_counter() - t0, 1), flush=True)
u, state = u0, state
tw = 0.0
for k in range(nsteps):
    t0 = time.perf_counter()
    u, state = step(u, state, obj.data)
    jax.block_until_ready(u)
    tw += time.perf_counter() - t0
    acc = 0.5 * (1 + np.tanh(0.5 * np.asarray(u)))
    print(
        f"step {k + 1} wall {tw:.1f}s train_at_y x {lossf(u) / L0:.4g} f_info loss x {float(jnp.sum(state.f_info.residual**2)) / L0:.4g} val x {valf(u) / V0:.4g} accepted {int(state.num_accepted_steps)}",
        flush=True,
    )
print("z", np.round(acc, 3), "gains", {k: np.round(np.exp(np.asarray(v)), 5).tolist() for k, v in box.host_theta(acc).items()})
