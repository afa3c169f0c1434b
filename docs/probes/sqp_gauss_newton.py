# Diagnostic probe behind docs/tuning.md ("The Gauss-Newton matrix in sqp"); run from the repository root:
#     FATJAX_CACHE_DIR=off python docs/probes/sqp_gauss_newton.py configs/tune_proposed.toml
#     FATJAX_CACHE_DIR=off FATJAX_XLA_WHOLE_LOOPS=on python docs/probes/sqp_gauss_newton.py configs/tune_proposed.toml
"""What one sqp model point costs on the training set, with the config's tune.sqp.peaks: the Jacobian of
[smooth, c, candidates] by reverse mode and by forward mode (tuning.objective.make_batch_parts_jacobian),
the same by forward mode with the Gauss-Newton matrix of the smooth part from that pass (gauss_newton=True,
tune.sqp.hessian = "gauss_newton"), and for comparison the normal equations of the whole loss's stage
residuals (what the gauss_newton method evaluates; tuning.methods.normal_equations). First call (its
compilation, one process: no cache unless FATJAX_CACHE_DIR says so) and median of 3 further calls, wall s;
then the Gauss-Newton matrix's eigenvalue range in box coordinates."""

import statistics
import sys
import time

import jax
import numpy as np

from fatjax.util.xla import use_cpu_defaults, whole_loops_wanted

use_cpu_defaults(whole_loops=whole_loops_wanted(False))
jax.config.update("jax_enable_x64", True)

from fatjax.config.load import load_config  # noqa: E402
from tuning.methods import Box, normal_equations  # noqa: E402
from tuning.objective import initial_theta, make_batch_parts_jacobian  # noqa: E402
from tuning.spec import parse_tune  # noqa: E402
from tuning.train import objective_of, setup  # noqa: E402


def timed(name: str, f):
    t = time.perf_counter()
    out = jax.block_until_ready(f())
    first = time.perf_counter() - t
    calls = []
    for _ in range(3):
        t = time.perf_counter()
        out = jax.block_until_ready(f())
        calls.append(time.perf_counter() - t)
    print(f"{name}: first call {first:.1f} s, median {statistics.median(calls):.3f} s", flush=True)
    return out


def main(config: str) -> None:
    pb = setup(load_config(config, {"tune.validation_samples": 2}))
    theta = initial_theta(pb.params, pb.spec)
    args = (pb.params, pb.train, pb.train_limits)
    peaks = pb.spec.sqp_peaks()
    print(f"{config}: {pb.spec.train_samples} training scenarios, {pb.static.n_steps} steps, peaks = {peaks}", flush=True)
    for mode in ("reverse", "forward"):
        spec = parse_tune(load_config(config, {"tune.mode": mode}))
        f = jax.jit(make_batch_parts_jacobian(pb.static, spec, peaks))
        timed(f"parts Jacobian, {mode} mode", lambda f=f: f(theta, *args))
    g = jax.jit(make_batch_parts_jacobian(pb.static, pb.spec, peaks, gauss_newton=True))
    _, _, a = timed("parts Jacobian + Gauss-Newton matrix, one forward pass", lambda: g(theta, *args))
    obj = objective_of(pb)
    box = Box(dict(pb.spec.bounds), theta)
    z = box.from_theta(theta)
    ne = normal_equations(obj, box)
    timed("normal equations of the stage residuals (the gauss_newton method's evaluation)", lambda: ne(z, obj.data))
    a_z = box.width[:, None] * np.asarray(a) * box.width[None, :]
    ev = np.linalg.eigvalsh(2.0 * a_z)
    print(f"Gauss-Newton matrix 2 A in box coordinates at the config's gains: eigenvalues {ev.min():.3g} .. {ev.max():.3g}")


if __name__ == "__main__":
    main(sys.argv[1])
