# Diagnostic probe behind docs/performance.md ("Forward-mode sensitivities"); run from the repository root:
#     python docs/probes/forward_mode.py
"""The bench's case (the paper's circle with the 4 kg payload, proposed controller, 8 payload masses): the
mean mse_task's forward pass, and its derivative with respect to 1 scalar (both joints' Kp) and to the 8
tuned log-gains of configs/tune_proposed.toml (Kp, Kd, Kc per joint, gamma_xi, gamma_f) by reverse mode
(jax.grad through `rollout`), forward mode through `rollout` (its custom_jvp: the straightforward
formulation) and forward mode through `rollout_direct` (the fast formulation itself). Medians of 3 calls."""

import time

import jax
import jax.numpy as jnp

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()
jax.config.update("jax_enable_x64", True)
from fatjax.runs.batch import replace  # noqa: E402
from fatjax.sim.rollout import rollout, rollout_direct  # noqa: E402
from fatjax.studies.bench import _payload_batch, _problem, timed  # noqa: E402

params, static = _problem()
batch = _payload_batch(params, 8)
g = params.controller.gains


def one_scalar(run):
    def f(kp):
        return jnp.mean(jax.vmap(lambda p: run(replace(p, {"proposed.Kp": kp}), static).metrics.mse_task)(batch))

    return f, g.Kp[0]


def eight_scalars(run):
    def f(x):
        e = jnp.exp(x)
        vals = {"proposed.Kp": e[0:2], "proposed.Kd": e[2:4], "proposed.Kc": e[4:6], "proposed.gamma_xi": e[6], "proposed.gamma_f": e[7]}
        return jnp.mean(jax.vmap(lambda p: run(replace(p, vals), static).metrics.mse_task)(batch))

    logs = [jnp.log(g.Kp), jnp.log(g.Kd), jnp.log(g.Kc), jnp.log(jnp.atleast_1d(g.gamma_xi)), jnp.log(jnp.atleast_1d(g.gamma_f))]
    return f, jnp.concatenate(logs)


for label, make in (("1 scalar", one_scalar), ("8 scalars", eight_scalars)):
    f_ref, x0 = make(rollout)
    f_dir, _ = make(rollout_direct)
    fns = {"forward pass": jax.jit(f_ref), "reverse mode (rollout)": jax.jit(jax.grad(f_ref)),
           "forward mode (rollout)": jax.jit(jax.jacfwd(f_ref)), "forward mode (rollout_direct)": jax.jit(jax.jacfwd(f_dir))}
    base = None
    for name, fn in fns.items():
        t0 = time.perf_counter()
        value = jax.block_until_ready(fn(x0))
        compile_s = time.perf_counter() - t0
        t = timed(lambda fn=fn, x0=x0: fn(x0), 3, warmup=0)
        base = base or t["wall_s"]
        print(f"{label:9s} {name:30s} {t['wall_s'] * 1e3:8.1f} ms (cpu {t['cpu_s'] * 1e3:8.1f} ms) = {t['wall_s'] / base:5.2f}x the forward pass; "
              f"first call {compile_s:5.1f} s; first entry {float(jnp.ravel(value)[0]):+.12e}", flush=True)
