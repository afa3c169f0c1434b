"""Probe: the tuning loss's forward and reverse-mode cost against the number of training scenarios B
(is a batched gradient bound by per-kernel overhead, or by arithmetic?).

    python docs/probes/gradient_batch.py configs/tune_proposed.toml 1,8

Prints, per B, the first call (compile) and the median of 3 calls, wall and process CPU
(docs/probes/gradient_routes.py's timer).
"""

import sys

import jax

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()  # the command lines' XLA:CPU code generation
jax.config.update("jax_enable_x64", True)

from gradient_routes import timed  # noqa: E402  (the neighbouring probe, on sys.path as this script's folder)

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
            timed(f"B={b} {name}", fn, theta, args)  # first call, then the median of 3 (gradient_routes' timer)


if __name__ == "__main__":
    main(sys.argv[1], [int(x) for x in (sys.argv[2] if len(sys.argv) > 2 else "1,8").split(",")])
