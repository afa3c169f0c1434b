"""Probe: compile and run time of the tuning loss, forward and reverse, under the XLA_FLAGS you set
(for A/B comparisons of XLA options on the same program, in separate processes):

    python docs/probes/compile_ab.py configs/tune_proposed.toml
    XLA_FLAGS=--xla_backend_optimization_level=1 python docs/probes/compile_ab.py configs/tune_proposed.toml

Prints trace + lower + compile seconds (wall and CPU), the median of 5 calls, and the value (so
that a flag that changes the numbers shows it).
"""

import statistics
import sys
import time

import jax

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()  # the command lines' code generation, plus whatever XLA_FLAGS names
jax.config.update("jax_enable_x64", True)

import tuning.objective as objective  # noqa: E402
from fatjax.config.load import load_config  # noqa: E402
from tuning.train import setup  # noqa: E402


def main(config: str) -> None:
    pb = setup(load_config(config, {"tune.validation_samples": 2}))
    theta = objective.initial_theta(pb.params, pb.spec)
    args = (pb.params, pb.train, pb.train_limits)
    batch_loss = objective.make_batch_loss(pb.static, pb.spec)

    def loss(th, *a):
        return batch_loss(th, *a)[0]

    for name, fn in (("forward", jax.jit(loss)), ("reverse", jax.jit(jax.value_and_grad(loss)))):
        t0, c0 = time.perf_counter(), time.process_time()
        compiled = fn.lower(theta, *args).compile()
        t1, c1 = time.perf_counter(), time.process_time()
        times = []
        for _ in range(5):
            a = time.perf_counter()
            jax.block_until_ready(compiled(theta, *args))
            times.append(time.perf_counter() - a)
        out = compiled(theta, *args)
        value = out[0] if isinstance(out, tuple) else out
        print(f"{name}: trace+lower+compile {t1 - t0:.1f} s wall, {c1 - c0:.1f} s CPU; "
              f"median call {statistics.median(times):.4f} s; loss {float(value):.17g}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1])
