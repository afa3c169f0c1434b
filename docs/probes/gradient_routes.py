"""Probe: what a gradient of the tuning loss costs by each route, on a tune config's training set.

    python docs/probes/gradient_routes.py configs/tune_proposed.toml fwd,rev,rev_fast

Routes (comma-separated; default fwd, rev, rev_fast, jacfwd_fast): fwd (the batch loss, forward
only, as shipped), fwd_ref (the same through the straightforward formulation), rev
(jax.value_and_grad as shipped: the rollout's custom_jvp takes derivatives from the
straightforward formulation), rev_fast (reverse mode through the fast formulation differentiated
directly), jacfwd_ref / jacfwd_fast (forward mode, one tangent per tuned scalar, through either
formulation). Prints first-call (compile) seconds and the median of 3 calls, wall and process
CPU, then each route's gradient (they agree).
"""

import sys
import time

import jax
import numpy as np

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()  # the command lines' XLA:CPU code generation
jax.config.update("jax_enable_x64", True)

import tuning.objective as objective  # noqa: E402
from fatjax.config.load import load_config  # noqa: E402
from fatjax.sim import fast, reference  # noqa: E402
from fatjax.sim.rollout import rollout  # noqa: E402
from tuning.train import setup  # noqa: E402


def timed(name, fn, theta, args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(theta, *args))
    first = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(3):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(theta, *args))
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    print(f"{name:12s} first {first:7.2f} s  median {sorted(walls)[1]:.4f} s wall {sorted(cpus)[1]:.4f} s CPU", flush=True)
    return out


def main(config, routes):
    pb = setup(load_config(config))
    theta = objective.initial_theta(pb.params, pb.spec)
    args = (pb.params, pb.train, pb.train_limits)
    fast_j = jax.jit(fast.rollout_fast, static_argnames="static")
    ref_j = jax.jit(reference.rollout_straightforward, static_argnames="static")
    roll = {"fwd": rollout, "fwd_ref": ref_j, "rev": rollout, "rev_fast": fast_j, "jacfwd_ref": ref_j, "jacfwd_fast": fast_j}
    grads = {}
    for r in routes:
        objective.rollout = roll[r]  # make_batch_loss reads the module's rollout when it builds the loss
        bl = objective.make_batch_loss(pb.static, pb.spec)

        def loss(th, *a, bl=bl):
            return bl(th, *a)[0]

        if r.startswith("fwd"):
            fn = jax.jit(loss)
        elif r.startswith("rev"):
            fn = jax.jit(jax.value_and_grad(loss))
        else:
            fn = jax.jit(jax.jacfwd(loss))
        out = timed(r, fn, theta, args)
        if not r.startswith("fwd"):
            grads[r] = out[1] if r.startswith("rev") else out
    objective.rollout = rollout
    for r, g in grads.items():
        print(r, {k: np.asarray(v).round(12).tolist() for k, v in g.items()})


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2].split(",") if len(sys.argv) > 2 else ["fwd", "rev", "rev_fast", "jacfwd_fast"])
