"""Probe: the closed loop's fastest mode, linearised along the run, against the config's estimate.

    python docs/probes/modes.py configs/circle_3link.toml [--set KEY=VALUE ...]

Integrates the closed-loop field (fatjax.sim.loop.closed_loop, the one every rollout integrates) with
RK4 on a fine uniform grid, and at every `every`-th step takes the eigenvalues of its Jacobian
(jax.jacfwd, the 6 integrals' rows and columns left out: they feed nothing back). Prints the largest
|lambda| and where it occurs, beside config.load.fastest_mode's estimate and the step both imply.
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from fatjax.config.load import build, fastest_mode, graded_dt_max, load_config  # noqa: E402
from fatjax.sim.integrator import STABILITY_LIMIT, rk4  # noqa: E402
from fatjax.sim.loop import N_INTEGRANDS, closed_loop, reference_at  # noqa: E402


def main(path: str, overrides: list[str], dt: float = 2e-5, every: int = 250) -> None:
    cfg = load_config(path, overrides)
    params, static = build(cfg)
    y0, field, _ = closed_loop(params, static)
    pay = params.plant.payload
    n_state = y0.shape[0] - N_INTEGRANDS  # the integrals come last in the flat state

    def f(t, y):
        on = (t >= pay.t_on) & (t < pay.t_off)
        return field(y, reference_at(params, static, t), on)[0]

    def step(y, t):  # the project's RK4 (fatjax.sim.integrator), stage inputs the stage times
        return rk4(lambda yy, tt: (f(tt, yy), None), y, (t, t + dt / 2, t + dt), dt)[0]

    n_steps = round(cfg["simulation"]["duration"] / dt)

    @jax.jit
    def run():
        def body(y, t):
            y1 = step(y, t)
            return y1, y1

        ts = jnp.arange(n_steps) * dt
        _, ys = jax.lax.scan(body, y0, ts)
        return ts[every - 1 :: every] + dt, ys[every - 1 :: every]

    @jax.jit
    def eigs(t, y):
        jac = jax.jacfwd(lambda yy: f(t, yy))(y)[:n_state, :n_state]
        return jac

    ts, ys = run()
    lam0 = np.linalg.eigvals(np.asarray(eigs(0.0, y0)))
    print(f"at t = 0:   max |lambda| = {np.max(np.abs(lam0)):.5g} 1/s")
    best = (0.0, 0.0, 0j)
    for t, y in zip(np.asarray(ts), np.asarray(ys), strict=True):
        lam = np.linalg.eigvals(np.asarray(eigs(t, y)))
        i = int(np.argmax(np.abs(lam)))
        if abs(lam[i]) > best[0]:
            best = (abs(lam[i]), t, lam[i])
    est, what = fastest_mode(cfg)
    lim = STABILITY_LIMIT[cfg["simulation"]["integrator"]]
    print(f"linearised: max |lambda| = {best[0]:.5g} 1/s at t = {best[1]:.4g} s (lambda = {best[2]:.5g}); "
          f"{cfg['simulation']['integrator']} real-axis limit {lim} -> step {lim / best[0]:.3g} s")
    print(f"estimate:   {est:.5g} 1/s ({what}) -> step {lim / est:.3g} s; graded dt_max {graded_dt_max(cfg):.3g} s")


if __name__ == "__main__":
    args = sys.argv[1:]
    sets = []
    while "--set" in args:
        i = args.index("--set")
        sets.append(args[i + 1])
        del args[i : i + 2]
    main(args[0], sets)
