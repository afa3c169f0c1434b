"""The solvers a user would pick instead of fatjax, on fatjax's own closed-loop vector field.

`ode(params, static)` gives the closed-loop ODE y' = f(t, y) of `fatjax.sim.rollout.closed_loop`
(the same functions the rollout integrates; the payload is on for t in [t_on, t_off)),
and these helpers solve it with diffrax (adaptive, jump times at the payload switches)
or scipy's solve_ivp, returning the integral metrics at T. `fatjax bench` uses them for
the converged reference (diffrax Dopri8 at rtol 1e-11) and for the peer timings.

diffrax and scipy are optional (the `bench` and `test` extras); importing this module
does not import them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from fatjax.sim.metrics import INTEGRALS
from fatjax.sim.rollout import Params, Static, closed_loop, reference_at

_I_TASK, _I_CURRENT = INTEGRALS.index("mse_task"), INTEGRALS.index("mse_current")


def ode(params: Params, static: Static) -> tuple[Array, Callable[[Array, Array], Array], Callable]:
    """(y0, f, unravel): the flat initial state, y' = f(t, y) (t in s), and the state's unravel."""
    y0, field, unravel = closed_loop(params, static)
    pay = params.plant.payload

    def f(t: Array, y: Array) -> Array:
        ref = reference_at(params, static, t)
        on = (t >= pay.t_on) & (t < pay.t_off)
        return field(y, ref, on)[0]

    return y0, f, unravel


def integral_metrics(y_end: Array, unravel: Callable) -> dict[str, Array]:
    """mse_task and mse_current (m^2 s, A^2 s) from a final flat state."""
    integrals = unravel(y_end)[2]
    return {"mse_task": integrals[_I_TASK], "mse_current": integrals[_I_CURRENT]}


def diffrax_solve(params: Params, static: Static, rtol: float, atol: float, solver: str = "tsit5",
                  max_steps: int = 1_000_000, adjoint: Any = None) -> tuple[dict[str, Array], Array]:
    """Solve on [0, T] with diffrax's `solver` ("tsit5" | "dopri8" | "dopri5") and a PID
    controller; the payload switch times are jump times. Returns (metrics, accepted steps).
    Traceable: jit, vmap and grad it (grad uses `adjoint`, diffrax's default if None)."""
    import diffrax

    y0, f, unravel = ode(params, static)
    pay = params.plant.payload
    solvers = {"tsit5": diffrax.Tsit5, "dopri8": diffrax.Dopri8, "dopri5": diffrax.Dopri5}
    controller = diffrax.ClipStepSizeController(diffrax.PIDController(rtol=rtol, atol=atol), jump_ts=jnp.stack([pay.t_on, pay.t_off]))
    kwargs = {} if adjoint is None else {"adjoint": adjoint}
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, y, args: f(t, y)), solvers[solver](), 0.0, static.duration, 1e-6, y0,
        saveat=diffrax.SaveAt(t1=True), stepsize_controller=controller, max_steps=max_steps, **kwargs,
    )
    return integral_metrics(sol.ys[-1], unravel), sol.stats["num_accepted_steps"]


def scipy_solve(params: Params, static: Static, method: str = "RK45", rtol: float = 1e-6, atol: float = 1e-9) -> tuple[dict[str, float], int]:
    """scipy.integrate.solve_ivp on the same field (jit-compiled, called from numpy), split at
    the payload switch times so that no step straddles a jump. Returns (metrics, nfev)."""
    from scipy.integrate import solve_ivp

    y0, f, unravel = ode(params, static)
    f_jit = jax.jit(f)
    rhs = lambda t, y: np.asarray(f_jit(jnp.asarray(t, y0.dtype), jnp.asarray(y, y0.dtype)))  # noqa: E731
    pay = params.plant.payload
    cuts = sorted({0.0, static.duration, *(float(x) for x in (pay.t_on, pay.t_off) if 0.0 < float(x) < static.duration)})
    y, nfev = np.asarray(y0), 0
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        sol = solve_ivp(rhs, (a, b), y, method=method, rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"solve_ivp {method} failed on [{a}, {b}]: {sol.message}")
        y, nfev = sol.y[:, -1], nfev + sol.nfev
    m = integral_metrics(jnp.asarray(y), unravel)
    return {k: float(v) for k, v in m.items()}, nfev
