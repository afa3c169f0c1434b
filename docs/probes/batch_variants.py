"""Probe: variants of the fast formulation's step under a batch, each in fresh processes, alternated.

    python docs/probes/batch_variants.py [ROUNDS] [VARIANT,VARIANT,...]

Each variant patches fatjax.sim.fast in a subprocess (nothing in the package changes) and times the bench's
case, one rollout (median of 9) and a B = 1024 batch over payload masses with only the mass batched (median
of 3), and prints the last digits of both results (the variants must agree to rounding):
- base: the shipped code (the weights' projections, fatjax.sim.scalar.project, a multiply-and-sum for one
  scenario and one dot under vmap);
- chunks1: the small state in vectors of 1 instead of 8 (fatjax.sim.scalar.chunks);
- barrier: the divergence flag through an optimization barrier instead of `once`'s reduction;
- noguard-once: the flag used directly (no `once`);
- sum: the projections a multiply-and-sum under vmap too (the code before 2026-12-22);
- dot: the projections jnp.dot for one scenario too;
- and-finite: the divergence guard's finiteness test as a chain of isfinite-and over every 0-d entry (the
  code before 2026-12-24) instead of fatjax.sim.scalar.all_finite's sum of x * 0.
ROUNDS (default 1) repeats the whole alternation; the second argument picks variants (default all).
"""

import subprocess
import sys

VARIANTS = ("base", "chunks1", "barrier", "noguard-once", "sum", "dot", "and-finite")
CODE = r'''
import sys
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from fatjax.util.xla import use_cpu_defaults
use_cpu_defaults()
import fatjax.sim.fast as fa
import fatjax.sim.rollout as ro
import fatjax.sim.scalar as sc
v = sys.argv[1]
if v == "chunks1":
    orig = sc.chunks
    fa.chunks = sc.chunks = lambda entries, size=8: orig(entries, 1)
elif v == "barrier":
    fa.once = lambda flag, dtype: jax.lax.optimization_barrier(flag)
elif v == "noguard-once":
    fa.once = lambda flag, dtype: flag
elif v == "sum":
    fa.project = lambda w, z: jnp.sum(w[:, None, :] * z[None, :, :], axis=-1)
elif v == "dot":
    fa.project = lambda w, z: jnp.dot(w, z.T)
elif v == "and-finite":
    def and_finite(arrays):
        xs = sc.scalars(arrays)
        acc = jnp.isfinite(xs[0])
        for x in xs[1:]:
            acc = acc & jnp.isfinite(x)
        return acc
    fa.all_finite = and_finite
from fatjax.runs.batch import replace
from fatjax.studies.bench import _problem
from fatjax.util.timing import timed
params, static = _problem()
one = jax.jit(lambda m: ro.rollout(replace(params, {"payload.mass": m}), static).metrics.mse_task)
t1 = timed(lambda: one(jnp.asarray(4.0)), 9)
many = jax.jit(jax.vmap(lambda m: ro.rollout(replace(params, {"payload.mass": m}), static).metrics.mse_task))
x = jnp.linspace(0.0, 4.0, 1024)
tb = timed(lambda: many(x), 3)
per = 1e6 / (1024 * static.n_steps)
print("ROW", t1["wall_s"], tb["wall_s"] * per, tb["cpu_s"] * per, repr(float(t1["value"])), repr(float(tb["value"][-1])))
'''


def main() -> None:
    import os

    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 1
    chosen = sys.argv[2].split(",") if len(sys.argv) > 2 else list(VARIANTS)
    unknown = sorted(set(chosen) - set(VARIANTS))
    if unknown:
        sys.exit(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    env = {**os.environ, "FATJAX_CACHE_DIR": "off"}
    for r in range(rounds):
        for v in chosen:
            out = subprocess.run([sys.executable, "-c", CODE, v], capture_output=True, text=True, env=env, check=True).stdout
            one, us, us_cpu, a, b = next(ln for ln in out.splitlines() if ln.startswith("ROW")).split()[1:]
            print(f"round {r + 1} {v:<13} one rollout {1e3 * float(one):6.1f} ms   B=1024 {float(us):.3f} us a scenario-step "
                  f"(cpu {float(us_cpu):.3f})   {a} {b}", flush=True)


if __name__ == "__main__":
    main()
