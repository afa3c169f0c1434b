"""Levenberg-Marquardt on the multiple-shooting residuals, Gauss-Newton covariance and identifiability.

Unknowns: z (P,), the fitted constants in a box-bounded log space,
    log p = log lower + (log upper - log lower) * sigmoid(z),
and (identify.free_initial, the default) X (W, 3n), each window's initial state: the measured
state is noisy, and a window started from it would carry that noise through its whole
trajectory as correlated residuals the covariance formula does not know about.

Residuals r = (simulated - measured) / sigma per matched channel and sample, (W, K + 1, C).
The Jacobian [dr/dz, dr/dX] comes from jax.jacfwd (forward mode: P + 3n tangents per window,
against thousands of residuals), vmapped over windows, in one jitted function whose arguments
are the data, so refitting another record of the same shape (the calibration's noise seeds)
compiles nothing. dr/dX is block diagonal (window w's residuals depend on its own x0 only), so
each LM step eliminates the window states by a Schur complement: a P x P solve plus W small
3n x 3n solves, linear in the record length.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from fatjax.identify.replay import Windows, replay_window
from fatjax.identify.spec import IdentifySpec
from fatjax.runs.batch import replace
from fatjax.util import levenberg


class Structure(NamedTuple):
    """Static (hashable) shape of the problem: one compile per Structure."""

    entries: tuple[tuple[str, int | None], ...]
    channels: tuple[str, ...]
    substeps: int
    free_initial: bool
    voltage: str = "linear"


class Data(NamedTuple):
    """Array arguments of the jitted residual (float64): base params, bounds, windows."""

    params: Any
    log_lo: Array
    log_hi: Array
    t0: Array
    h: Array
    u: Array
    meas: Array
    weight: Array
    x0: Array


def to_z(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Physical values (P,) -> the unconstrained z (P,)."""
    s = (np.log(p) - np.log(lo)) / (np.log(hi) - np.log(lo))
    return np.log(s) - np.log1p(-s)


def from_z(z: Any, log_lo: Any, log_hi: Any) -> Any:
    """z -> log p (P,) (numpy or jax)."""
    xp = jnp if isinstance(z, jax.Array) else np
    return log_lo + (log_hi - log_lo) / (1.0 + xp.exp(-z))


def dlogp_dz(z: np.ndarray, log_lo: np.ndarray, log_hi: np.ndarray) -> np.ndarray:
    s = 1.0 / (1.0 + np.exp(-z))
    return (log_hi - log_lo) * s * (1.0 - s)


def plant_at(st: Structure, data: Data, z: Array):
    """The PlantParams with the fitted entries set from z (everything else from the config)."""
    p = jnp.exp(from_z(z, data.log_lo, data.log_hi))
    base = data.params
    values: dict[str, Array] = {}
    for i, (key, idx) in enumerate(st.entries):
        if idx is None:
            values[key] = p[i]
        else:
            table, field = key.split(".")
            group = {"robot": "arm", "motor": "motor", "wall": "wall", "payload": "payload"}[table]
            cur = values.get(key, getattr(getattr(base.plant, group), field))
            values[key] = cur.at[idx].set(p[i])
    return replace(base, values).plant


def _window_residual(st: Structure, data: Data, z: Array, x0: Array, t0: Array, h: Array, u: Array, meas: Array, weight: Array) -> Array:
    sim = replay_window(plant_at(st, data, z), x0, t0, h, u, st.channels, st.substeps, st.voltage)
    return ((sim - meas) * weight).reshape(-1)


def _x0(st: Structure, data: Data, X: Array) -> Array:
    return X if st.free_initial else data.x0


@functools.partial(jax.jit, static_argnums=0)
def residuals(st: Structure, data: Data, z: Array, X: Array) -> Array:
    """Weighted residuals (W, R) with R = (K + 1) C."""
    f = jax.vmap(_window_residual, in_axes=(None, None, None, 0, 0, 0, 0, 0, 0))
    return f(st, data, z, _x0(st, data, X), data.t0, data.h, data.u, data.meas, data.weight)


@functools.partial(jax.jit, static_argnums=0)
def residuals_and_jacobian(st: Structure, data: Data, z: Array, X: Array) -> tuple[Array, Array, Array]:
    """r (W, R), dr/dz (W, R, P), dr/dx0 (W, R, 3n) (zero when the window states are fixed)."""

    def one(x0, t0, h, u, meas, weight):
        def f(zz, xx):
            r = _window_residual(st, data, zz, xx, t0, h, u, meas, weight)
            return r, r  # the residual itself comes back as aux: one primal pass with the tangents

        if st.free_initial:
            (jz, jx), r = jax.jacfwd(f, argnums=(0, 1), has_aux=True)(z, x0)
        else:  # fixed window states: no tangents for them
            jz, r = jax.jacfwd(f, argnums=0, has_aux=True)(z, x0)
            jx = jnp.zeros((r.shape[0], x0.shape[0]), r.dtype)
        return r, jz, jx

    return jax.vmap(one)(_x0(st, data, X), data.t0, data.h, data.u, data.meas, data.weight)


class Normal(NamedTuple):
    """Blocks of J^T J and J^T r: a (P, P), c (W, P, m), b (W, m, m), gz (P,), gx (W, m)."""

    a: np.ndarray
    c: np.ndarray
    b: np.ndarray
    gz: np.ndarray
    gx: np.ndarray


def normal_blocks(r: np.ndarray, jz: np.ndarray, jx: np.ndarray) -> Normal:
    return Normal(
        np.einsum("wrp,wrq->pq", jz, jz), np.einsum("wrp,wrm->wpm", jz, jx), np.einsum("wrm,wrk->wmk", jx, jx),
        np.einsum("wrp,wr->p", jz, r), np.einsum("wrm,wr->wm", jx, r),
    )


def _schur(nb: Normal, free: bool, lam: float) -> tuple[np.ndarray, np.ndarray | None]:
    """The damped reduced matrix S (P, P) on z after eliminating the window states, and B^-1."""
    a = nb.a + lam * np.diag(np.diag(nb.a) + 1e-12)
    if not free:
        return a, None
    m = nb.b.shape[-1]
    b = nb.b + lam * (nb.b * np.eye(m)) + 1e-12 * np.eye(m) * (1.0 + lam)
    binv = np.linalg.inv(b)
    return a - np.einsum("wpm,wmk,wqk->pq", nb.c, binv, nb.c), binv


def _gradient_small(nb: Normal, free: bool, cost: float, tol: float = 1e-4) -> bool:
    """Whether the cost's gradient J^T r vanishes at this point, scale-free: every column's
    cosine with the residual, |J_i . r| / (|J_i| |r|), is below tol (a numerical minimum)."""
    r_norm = np.sqrt(max(2.0 * cost, 1e-300))
    cos_z = np.abs(nb.gz) / (np.sqrt(np.maximum(np.diag(nb.a), 1e-300)) * r_norm)
    worst = float(np.max(cos_z, initial=0.0))
    if free:
        diag_b = np.maximum(np.einsum("wmm->wm", nb.b), 1e-300)
        worst = max(worst, float(np.max(np.abs(nb.gx) / (np.sqrt(diag_b) * r_norm), initial=0.0)))
    return worst < tol


def lm_step(nb: Normal, free: bool, lam: float, states_only: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """The damped Gauss-Newton step (dz (P,), dX (W, m)) and its predicted cost decrease.
    states_only: move the window states alone (dz = 0)."""
    s, binv = _schur(nb, free, lam)
    if states_only:
        dz = np.zeros_like(nb.gz)
        dx = np.einsum("wmk,wk->wm", binv, -nb.gx)
    elif free:
        rhs = -nb.gz + np.einsum("wpm,wmk,wk->p", nb.c, binv, nb.gx)
        dz = np.linalg.solve(s, rhs)
        dx = np.einsum("wmk,wk->wm", binv, -nb.gx - np.einsum("wpm,p->wm", nb.c, dz))
    else:
        dz = np.linalg.solve(s, -nb.gz)
        dx = np.zeros_like(nb.gx)
    # predicted decrease of 0.5 |r|^2 under the linear model: -g.d - 0.5 d^T A d
    ad_z = nb.a @ dz + np.einsum("wpm,wm->p", nb.c, dx)
    ad_x = np.einsum("wpm,p->wm", nb.c, dz) + np.einsum("wmk,wk->wm", nb.b, dx)
    gd = nb.gz @ dz + np.sum(nb.gx * dx)
    dad = dz @ ad_z + np.sum(dx * ad_x)
    return dz, dx, float(-gd - 0.5 * dad)


MAX_DZ = 1.0
"""Largest accepted change of any z in one step (z is the logit of the position in the log box)."""


class FitResult(NamedTuple):
    """z, X at the optimum; cost history; the undamped normal blocks there; timings (s)."""

    z: np.ndarray
    X: np.ndarray
    cost: float
    history: list[dict[str, float]]
    normal: Normal
    n_residuals: int
    compile_s: float
    wall_s: float
    converged: bool


def make_data(params: Any, spec: IdentifySpec, win: Windows) -> Data:
    f = jnp.asarray
    return Data(
        params, f(np.log(spec.lower)), f(np.log(spec.upper)), f(win.t0), f(win.h), f(win.u), f(win.meas), f(win.weight), f(win.x0),
    )


def levenberg_marquardt(
    st: Structure, data: Data, z0: np.ndarray, X0: np.ndarray, iterations: int, tolerance: float,
    progress: Callable[[str], None] | None = None, update_states: bool = True, label: str = "", states_only: bool = False,
) -> FitResult:
    """Minimise 0.5 |r(z, X)|^2 from (z0, X0) by Levenberg-Marquardt with Marquardt's diagonal
    scaling and Nielsen's damping update (fatjax.util.levenberg, shared with the Gauss-Newton tuner); stops when a step lowers the cost by less than
    `tolerance` (relative) or the step is tiny, or after `iterations` Jacobians.

    update_states False keeps X at X0 (the window states are not moved; same compiled code).
    A step that moves some z by more than MAX_DZ counts as rejected (more damping): far from the
    optimum the Gauss-Newton model is poor, and the sigmoid saturates for large |z|.
    """
    free = st.free_initial and update_states
    start = time.perf_counter()
    z, X = np.asarray(z0, float), np.asarray(X0, float)
    r, jz, jx = (np.asarray(a) for a in residuals_and_jacobian(st, data, jnp.asarray(z), jnp.asarray(X)))
    compile_s = time.perf_counter() - start
    cost = 0.5 * float(np.sum(r * r))
    nb = normal_blocks(r, jz, jx)
    lam, nu = levenberg.INITIAL_DAMPING, 2.0
    history = [{"iteration": 0, "cost": cost, "step": 0.0, "lambda": lam}]
    if progress:
        progress(f"{label}iter   0  cost {cost:.6e}  (first Jacobian incl. compile {compile_s:.2f} s)")
    converged = False
    for it in range(1, iterations + 1):
        accepted = False
        for _ in range(30):  # raise the damping until a step lowers the cost
            dz, dx, pred = lm_step(nb, free, lam, states_only)
            if not np.all(np.isfinite(dz)) or not np.all(np.isfinite(dx)) or np.max(np.abs(dz), initial=0.0) > MAX_DZ:
                lam, nu = levenberg.after_reject(lam, nu)
                continue
            r_new = np.asarray(residuals(st, data, jnp.asarray(z + dz), jnp.asarray(X + dx)))
            cost_new = 0.5 * float(np.sum(r_new * r_new)) if np.all(np.isfinite(r_new)) else np.inf
            rho = levenberg.gain_ratio(cost, cost_new, pred)
            if levenberg.accepted(rho):
                accepted = True
                lam, nu = levenberg.after_accept(lam, rho)
                break
            lam, nu = levenberg.after_reject(lam, nu)
        if not accepted:
            # No damped step lowers the cost: a minimum if the gradient vanishes there,
            # otherwise the fit is stuck (reported as not converged).
            converged = bool(_gradient_small(nb, free, cost))
            break
        step = float(np.max(np.abs(dx if states_only else dz), initial=0.0))
        rel = (cost - cost_new) / max(cost, 1e-300)
        z, X, cost = z + dz, X + dx, cost_new
        r, jz, jx = (np.asarray(a) for a in residuals_and_jacobian(st, data, jnp.asarray(z), jnp.asarray(X)))
        nb = normal_blocks(r, jz, jx)
        history.append({"iteration": it, "cost": cost, "step": step, "lambda": lam})
        if progress:
            progress(f"{label}iter {it:3d}  cost {cost:.6e}  max|dz| {step:.2e}  lambda {lam:.1e}")
        if rel < tolerance or step < 1e-8:
            converged = True
            break
    n_res = int(np.count_nonzero(np.asarray(data.weight)))
    return FitResult(z, X, cost, history, nb, n_res, compile_s, time.perf_counter() - start, converged)


class Uncertainty(NamedTuple):
    """At the optimum, in log-parameter coordinates (columns d r / d log p):

    s2: residual variance estimate 2 cost / (N - P - 3n W); singular: (P,) singular values of the
    weighted sensitivity (after eliminating the window states), descending; vectors: (P, P) the
    right-singular vectors as columns; unidentified: indices of the singular values below
    threshold * largest; identified: (P,) bool, False for parameters in those combinations;
    se_log: (P,) standard errors of log p (NaN where not identified); se: (P,) in the keys' units;
    cov_log: (P, P) the covariance of log p on the identified subspace (zero along the
    unidentified combinations, whose variance the data do not bound).
    """

    s2: float
    dof: int
    singular: np.ndarray
    vectors: np.ndarray
    unidentified: list[int]
    identified: np.ndarray
    se_log: np.ndarray
    se: np.ndarray
    cov_log: np.ndarray


COMBINATION_WEIGHT = 0.1
"""A parameter belongs to the unidentified combinations if its share of their subspace (the
norm of its row over the subspace's orthonormal basis) is at least this large."""


def uncertainty(res: FitResult, spec: IdentifySpec, free: bool, n_windows: int, n_state: int) -> Uncertainty:
    """Gauss-Newton covariance s^2 (J^T J)^-1 and the identifiability analysis at the optimum."""
    nb = res.normal
    s_z, _ = _schur(nb, free, 0.0)  # the information on z with the window states profiled out
    c = dlogp_dz(res.z, np.log(spec.lower), np.log(spec.upper))
    s_log = s_z / np.outer(c, c)  # chain rule: d r / d log p = (d r / d z) / (d log p / d z)
    s_log = 0.5 * (s_log + s_log.T)
    evals, vecs = np.linalg.eigh(s_log)
    order = np.argsort(evals)[::-1]
    evals, vecs = np.clip(evals[order], 0.0, None), vecs[:, order]
    sv = np.sqrt(evals)
    unident = [i for i in range(len(sv)) if sv[i] <= spec.sv_threshold * sv[0]]
    # A parameter's share of the unidentified subspace: the norm of its row over that subspace's
    # basis, which does not depend on the basis eigh happens to return when singular values repeat.
    share = np.linalg.norm(vecs[:, unident], axis=1) if unident else np.zeros(len(sv))
    identified = share < COMBINATION_WEIGHT
    dof = res.n_residuals - len(sv) - (n_windows * n_state if free else 0)
    s2 = 2.0 * res.cost / max(dof, 1)
    keep = [i for i in range(len(sv)) if i not in unident]
    cov = s2 * (vecs[:, keep] / evals[keep]) @ vecs[:, keep].T if keep else np.zeros_like(s_log)
    se_log = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    se_log = np.where(identified, se_log, np.nan)
    p = np.exp(from_z(res.z, np.log(spec.lower), np.log(spec.upper)))
    return Uncertainty(s2, dof, sv, vecs, unident, identified, se_log, p * se_log, cov)
