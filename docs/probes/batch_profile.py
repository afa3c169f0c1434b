"""Probe: where a B-scenario batch's step goes, kernel by kernel (JAX's profiler on XLA:CPU's thunk runtime).

    python docs/probes/batch_profile.py [B] [all|mass]

The bench's case (the paper's circle with the 4 kg payload, proposed controller), cut to 0.3 s with the
payload window at 0.1-0.2 s (744 steps), vmapped over B payload masses (default 1024): `all` batches every
parameter leaf (the whole Params repeated per scenario, as the bench's "every parameter batched" rows),
`mass` only payload.mass (as fatjax.simulate_batch and the sweeps do; the default). One profiled call after
a warm-up; prints the median per-scenario-step time of 3 plain calls, then the 25 dearest kernels (total ms,
calls, us a call, name), the number of kernels a step, their time a step and its split over threads.
"""

import collections
import glob
import gzip
import json
import sys
import tempfile
import time

import jax
import jax.numpy as jnp

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()  # the command lines' XLA:CPU code generation
jax.config.update("jax_enable_x64", True)

from fatjax.runs.batch import replace  # noqa: E402
from fatjax.sim.rollout import rollout  # noqa: E402
from fatjax.studies.bench import _payload_batch, _problem  # noqa: E402


def main() -> None:
    b = int(sys.argv[1]) if len(sys.argv) > 1 else 1024
    how = sys.argv[2] if len(sys.argv) > 2 else "mass"
    params, static = _problem({"simulation.duration": 0.3, "payload.t_on": 0.1, "payload.t_off": 0.2})
    if how == "all":
        fn, x = jax.jit(jax.vmap(lambda p: rollout(p, static).metrics.mse_task)), _payload_batch(params, b)
    else:
        fn = jax.jit(jax.vmap(lambda m: rollout(replace(params, {"payload.mass": m}), static).metrics.mse_task))
        x = jnp.linspace(0.0, 4.0, b)
    jax.block_until_ready(fn(x))
    walls = []
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(x))
        walls.append(time.perf_counter() - t0)
    n = static.n_steps
    print(f"B = {b} ({how} batched), {n} steps: {1e6 * sorted(walls)[1] / (b * n):.3f} us a scenario-step (median of 3)")
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            jax.block_until_ready(fn(x))
        trace = json.load(gzip.open(sorted(glob.glob(f"{d}/**/*.trace.json.gz", recursive=True))[-1]))
    total, calls, threads = collections.Counter(), collections.Counter(), collections.Counter()
    for e in trace["traceEvents"]:
        name = e.get("name", "")
        if e.get("ph") != "X" or name.startswith("$") or name.startswith("ThunkExecutor"):
            continue  # Python frames and the executor's own spans
        total[name] += e["dur"]
        calls[name] += 1
        threads[e.get("tid")] += e["dur"]
    for name, us in total.most_common(25):
        print(f"{us / 1e3:10.1f} ms {calls[name]:7d} {us / calls[name]:9.2f} us  {name[:90]}")
    per_step = {k: v for k, v in total.items() if calls[k] >= n}
    print(f"{len(per_step)} kernels a step, {sum(per_step.values()) / n:.0f} us of kernel time a step; by thread: "
          + ", ".join(f"{v / n:.0f} us" for v in sorted(threads.values(), reverse=True) if v / n >= 1))


if __name__ == "__main__":
    main()
