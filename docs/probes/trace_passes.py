# Diagnostic probe behind docs/performance.md ("Tracing a vmapped rollout"); run from the repository root.
"""Where the first call of the tuning loss goes before XLA: Python tracing, lowering, then XLA's compile,
for the forward loss and its value_and_grad, each traced afresh in one process; with how many times
lax.scan's rules processed a loop body (batching, jvp, partial evaluation: a fixpoint over the carry).

    FATJAX_CACHE_DIR=off python docs/probes/trace_passes.py configs/tune_proposed.toml
    FATJAX_CACHE_DIR=off python docs/probes/trace_passes.py configs/tune_proposed.toml --without
    FATJAX_CACHE_DIR=off python docs/probes/trace_passes.py configs/tune_proposed.toml --rolled

--without: the carry's start unbatched as before (fatjax.sim.loop.batched_as replaced by the identity in
both formulations), for an A/B in two processes; --rolled: the training's stage layout
(simulation.stages = "rolled"; under the thunk runtime here unless XLA_FLAGS says otherwise). The limits are placeholders (ones): the loss printed is
not the tuning loss, only a check that both settings compute the same numbers.
"""

import collections
import sys
import time

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()  # the command lines' XLA:CPU code generation

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jax._src.interpreters import ad, batching  # noqa: E402
from jax._src.interpreters import partial_eval as pe  # noqa: E402

import fatjax.sim.fast as fast  # noqa: E402
import fatjax.sim.reference as reference  # noqa: E402
from fatjax.config.load import build, load_config, use_precision  # noqa: E402
from fatjax.studies.sweep import sample  # noqa: E402
from tuning.objective import initial_theta, make_batch_loss  # noqa: E402
from tuning.spec import parse_tune  # noqa: E402

if "--without" in sys.argv:
    fast.batched_as = reference.batched_as = lambda tree, witness: tree

passes: collections.Counter = collections.Counter()
for mod, name in ((batching, "batch_jaxpr"), (ad, "jvp_jaxpr"), (ad, "linearize_jaxpr"), (pe, "partial_eval_jaxpr_nounits_fwd")):
    real = getattr(mod, name)

    def counted(*a, _real=real, _name=name, **k):
        passes[_name] += 1
        return _real(*a, **k)

    setattr(mod, name, counted)

cfg = load_config(sys.argv[1])
use_precision(cfg)
spec = parse_tune(cfg)
params, static = build(cfg, save_every=0)
if "--rolled" in sys.argv:  # the training's stage layout (simulation.stages = "rolled")
    import dataclasses

    static = dataclasses.replace(static, stages="rolled")
train = {k: jnp.asarray(v) for k, v in sample(spec.dists, spec.train_samples, spec.seed).items()}
theta0 = initial_theta(params, spec)
loss = make_batch_loss(static, spec)
limits = jnp.ones(spec.train_samples)
programs = (("forward", jax.jit(loss)), ("value_and_grad", jax.jit(jax.value_and_grad(lambda th, *a: loss(th, *a)[0]))))
print(f"{sys.argv[1]}, {spec.train_samples} scenarios, {static.n_steps} steps; carry start {'unbatched (--without)' if '--without' in sys.argv else 'batched (batched_as)'}")
for name, fn in programs:
    passes.clear()
    t0 = time.perf_counter()
    traced = fn.trace(theta0, params, train, limits)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    compiled = lowered.compile()
    t3 = time.perf_counter()
    out = jax.block_until_ready(compiled(theta0, params, train, limits))
    value = out[0] if name == "forward" else out[0]
    print(f"{name}: trace {t1 - t0:.2f} s, lower {t2 - t1:.2f} s, XLA compile {t3 - t2:.2f} s; "
          f"{len(lowered.as_text().splitlines())} StableHLO lines; jaxpr transformation calls {dict(passes)}; value {float(value)!r}")
