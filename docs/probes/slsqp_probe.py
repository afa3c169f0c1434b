# Diagnostic probe behind docs/tuning.md ("Peaks as candidates": the standard controller); run from the repository root:
#     python docs/probes/slsqp_probe.py configs/tune_standard.toml 90 forward
"""scipy's SLSQP on the tuning objective as a constrained problem: minimise the smooth part (mean mse_task)
subject to every training scenario's voltage limit c_i <= 0, in box coordinates, from the config's
gains, for a wall-clock budget (seconds, outside compilation). Gradients and constraint Jacobians from
tuning.objective.make_batch_parts_jacobian (tune.mode as given), values from make_batch_parts; prints
the penalised training loss along the way and the validation loss of the best point."""

import math
import sys
import time

import jax
import numpy as np

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults(whole_loops=True)  # as `fatjax-tune race` compiles
from scipy.optimize import minimize  # noqa: E402

from fatjax.config.load import load_config  # noqa: E402
from tuning.methods import Box  # noqa: E402
from tuning.objective import initial_theta, make_batch_parts, make_batch_parts_jacobian  # noqa: E402
from tuning.train import make_evaluator, setup  # noqa: E402


class OutOfTime(Exception):
    pass


def main(config: str, budget: float, mode: str) -> None:
    pb = setup(load_config(config, [f'tune.mode="{mode}"']))
    theta0 = initial_theta(pb.params, pb.spec)
    box = Box(dict(pb.spec.bounds), theta0)
    jac = jax.jit(make_batch_parts_jacobian(pb.static, pb.spec))
    parts = jax.jit(make_batch_parts(pb.static, pb.spec))
    ev = make_evaluator(pb.static, pb.spec)
    args = (pb.params, pb.train, pb.train_limits)
    z0 = np.clip(box.from_theta(theta0), 0, 1)
    jax.block_until_ready(jac(box.host_theta(z0), *args))
    jax.block_until_ready(parts(box.host_theta(z0), *args))
    w, b = pb.spec.weight_effort, pb.train_limits.shape[0]
    cache: dict[bytes, tuple[np.ndarray, np.ndarray | None]] = {}
    log: list[tuple[float, float]] = []
    t0 = time.perf_counter()

    def loss_of(u):
        return float(u[0] + w / b * np.sum(np.maximum(u[1:], 0) ** 2))

    def full(z):
        k = z.tobytes()
        if k not in cache or cache[k][1] is None:
            u, j = jac(box.host_theta(z), *args)
            cache[k] = (np.asarray(u), np.asarray(j) * box.width)
            log.append((time.perf_counter() - t0, loss_of(cache[k][0])))
        return cache[k]

    def value(z):
        k = z.tobytes()
        if k not in cache:
            s, c = parts(box.host_theta(z), *args)
            cache[k] = (np.concatenate([[float(s)], np.asarray(c)]), None)
            log.append((time.perf_counter() - t0, loss_of(cache[k][0])))
        if time.perf_counter() - t0 > budget:
            raise OutOfTime
        return cache[k][0]

    cons = {"type": "ineq", "fun": lambda z: -value(z)[1:], "jac": lambda z: -full(z)[1][1:]}
    try:
        res = minimize(lambda z: value(z)[0], z0, jac=lambda z: full(z)[1][0], method="SLSQP", bounds=[(0, 1)] * box.dim,
                       constraints=[cons], options={"maxiter": 500, "ftol": 1e-12})
        print(res.message, res.nit)
    except OutOfTime:
        print(f"budget of {budget:g} s spent")
    best = math.inf
    marks = []
    for t, f in log:
        best = min(best, f)
        marks.append(f"{t:.0f}s:{best:.3e}")
    print("best penalised training loss so far:", " ".join(marks[:: max(1, len(marks) // 15)]))
    f_best, key = min((loss_of(u), k) for k, (u, _) in cache.items())
    z = np.frombuffer(key)
    v0 = float(ev(box.host_theta(z0), pb.params, pb.val, pb.val_limits)[0])
    v = float(ev(box.host_theta(z), pb.params, pb.val, pb.val_limits)[0])
    print(f"best training loss {f_best:.4e}; validation {v:.4e} ({v / v0:.4f}x the config's gains)")


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]), sys.argv[3] if len(sys.argv) > 3 else "auto")
