"""Probe: the tuning loss's forward and reverse-mode cost against the number of training scenarios B
(is a batched gradient bound by per-kernel overhead, or by arithmetic?).

    python docs/probes/gradient_batch.py configs/tune_proposed.toml 1,8

Prints, per B, the first call (compile) and the median of 3 calls, wall and process CPU.
"""

import sys
import time

import jax

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()  # the command lines' XLA:CPU code generation
jax.config.update("jax_enable_x64", True)

import tuning.objective as objective  # noqa: E402
from fatjax.config.load import load_config  # noqa: E402
from tuning.train import setup  # noqa: E402


def main(config: str, sizes: list[int]) -> None:
    for b in sizes:
        pb = setup(load_config(config, {"tune.train_samples": b, "tune.batch": b, "tune.validation_samples": 2}))
        theta = objective.initial_theta(pb.params, pb.spec)
        args = (pb.params, pb.train, pb.train_limits)
        batch_loss = objective.make_batch_loss(pb.static, pb.spec)

        def loss(th, *a, bl=batch_loss):
            return bl(th, *a)[0]

        for name, fn in (("forward", jax.jit(loss)), ("reverse", jax.jit(jax.value_and_grad(loss)))):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(theta, *args))
            first = time.perf_counter() - t0
            walls, cpus = [], []
            for _ in range(3):
                t0, c0 = time.perf_counter(), time.process_time()
                jax.block_until_ready(fn(theta, *args))
                walls.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
            print(f"B={b} {name}: first {first:.1f} s, median {sorted(walls)[1]:.3f} s wall, {sorted(cpus)[1]:.3f} s CPU", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], [int(x) for x in (sys.argv[2] if len(sys.argv) > 2 else "1,8").split(",")])
