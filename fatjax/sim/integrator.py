"""Fixed-step Runge-Kutta integrators over a flat state vector, from one table of tableaus.

f(y, stage_input) -> (y', aux). `stage_inputs` = (input at t, at t + dt/2, at t + dt),
precomputed time-only signals; aux is returned from the first stage (at t).

Exponential schemes ("etd4", "lawson4") split off a stiff linear decay y_i' = -rate_i y_i + N_i(y)
on some entries (the armature currents: rate = (R + Kc)/L) and integrate it exactly; the other
entries take the classic RK4 coefficients, which both schemes reduce to at rate 0. Every
formulation of the rollout reads its coefficients from TABLEAUS and `exp_coefficients`, so
there is one definition of each scheme.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

VectorField = Callable[[Array, Any], tuple[Array, Any]]


class Tableau(NamedTuple):
    """An explicit Runge-Kutta method on the stage grid (t, t + dt/2, t + dt).

    a[s]: stage s's increments as multiples of dt on k_0..k_{s-1}; the step is
    y + (dt / b_div) * sum_j b[j] k_j; node[s]: stage s's time, 0: t, 1: t + dt/2, 2: t + dt;
    exponential: None (classic), "lawson" (integrating factor: RK4 on e^(rate t) y) or
    "krogstad" (exponential time differencing, Krogstad's ETDRK4-B); both reduce to this
    tableau's (a, b) at rate 0.
    """

    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    b_div: float
    node: tuple[int, ...]
    exponential: str | None = None


_RK4 = dict(a=((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)), b=(1.0, 2.0, 2.0, 1.0), b_div=6.0, node=(0, 1, 1, 2))
TABLEAUS: dict[str, Tableau] = {
    "rk4": Tableau(**_RK4),
    "euler": Tableau(a=((),), b=(1.0,), b_div=1.0, node=(0,)),
    "etd4": Tableau(**_RK4, exponential="krogstad"),
    "lawson4": Tableau(**_RK4, exponential="lawson"),
}
# Real-axis stability bound |lambda dt| of each method on the modes it integrates explicitly
# (the exponential schemes are RK4 on everything but the exactly integrated decay).
STABILITY_LIMIT = {"rk4": 2.785, "euler": 2.0, "etd4": 2.785, "lawson4": 2.785}
EXPONENTIAL = tuple(k for k, t in TABLEAUS.items() if t.exponential)

_SERIES_TERMS = 18  # |z| < 1: the phi series to z^17 / 20!, below 1e-18


def phi(z: Array) -> tuple[Array, Array, Array, Array]:
    """(e^z, phi_1, phi_2, phi_3) of z (any shape), phi_k(z) = sum_m z^m / (m + k)!.

    Series for |z| < 1 (the closed forms cancel there: phi_3 = (phi_2 - 1/2) / z), closed
    forms beyond; double where, so values and derivatives are finite at z = 0.
    """
    small = jnp.abs(z) < 1.0
    zs = jnp.where(small, z, 0.0)
    zb = jnp.where(small, -1.0, z)
    ser = []
    for k in (1, 2, 3):
        acc = jnp.zeros_like(zs) + 1.0 / math.factorial(_SERIES_TERMS - 1 + k)
        for m in range(_SERIES_TERMS - 2, -1, -1):  # Horner
            acc = acc * zs + 1.0 / math.factorial(m + k)
        ser.append(acc)
    p1 = jnp.expm1(zb) / zb
    p2 = (p1 - 1.0) / zb
    p3 = (p2 - 0.5) / zb
    big = (p1, p2, p3)
    return (jnp.exp(z), *(jnp.where(small, s, b) for s, b in zip(ser, big, strict=True)))


class ExpCoefficients(NamedTuple):
    """Y_s = e_stage[s] y + dt sum_j a[s][j] N_j;  y+ = e_step y + dt sum_j b[j] N_j (each z's shape;
    None: a structural zero)."""

    e_stage: tuple[Array, ...]
    a: tuple[tuple[Array | None, ...], ...]
    b: tuple[Array, ...]
    e_step: Array


def exp_coefficients(tab: Tableau, z: Array) -> ExpCoefficients:
    """The coefficients of an exponential scheme at z = -rate dt (any shape)."""
    c = [0.5 * nd for nd in tab.node]
    if tab.exponential == "lawson":
        e1, e2 = jnp.exp(z), jnp.exp(0.5 * z)
        ex = {0.0: jnp.ones_like(z), 0.5: e2, 1.0: e1}
        a = tuple(tuple(None if cf == 0.0 else cf * ex[c[s] - c[j]] for j, cf in enumerate(row)) for s, row in enumerate(tab.a))
        b = tuple((bj / tab.b_div) * ex[1.0 - c[j]] for j, bj in enumerate(tab.b))
        return ExpCoefficients(tuple(ex[cs] for cs in c), a, b, e1)
    if tab.exponential == "krogstad":
        e1, p1, p2, p3 = phi(z)
        e2, q1, q2, _ = phi(0.5 * z)
        a = ((), (0.5 * q1,), (0.5 * q1 - q2, q2), (p1 - 2.0 * p2, None, 2.0 * p2))
        b_mid = 2.0 * p2 - 4.0 * p3
        b = (p1 - 3.0 * p2 + 4.0 * p3, b_mid, b_mid, 4.0 * p3 - p2)
        return ExpCoefficients((jnp.ones_like(z), e2, e2, e1), a, b, e1)
    raise ValueError(f"not an exponential tableau: {tab}")


def rk_step(tab: Tableau, f: VectorField, y: Array, stage_inputs: tuple[Any, Any, Any], dt: Any,
            stiff: tuple[slice, Array] | None = None, all_aux: bool = False, rolled: bool = False) -> tuple[Array, Any]:
    """One step of `tab` on y (m,); aux from the first stage (all_aux: a tuple of every stage's aux,
    in stage order: a quantity integrated by the step is sum_s (dt / b_div) b[s] of its stage rates).

    stiff = (entries, rate): for an exponential tableau, y[entries]' = -rate y[entries] + N
    with rate (1/s, the entries' shape) integrated exactly; None or a classic tableau: plain RK.
    The classic combinations round as the textbook RK4 (y + (dt/6)(k1 + 2 k2 + 2 k3 + k4)).

    rolled: the stages as a lax.scan over one copy of f (the tableau's rows read by stage index,
    its structural zeros adding exact zeros, 0 x k) instead of one inlined copy per stage; equal to
    rounding, not to the bit (the combinations are sums over the rows, in another order). One copy
    of f to trace and compile instead of four, slower calls: what pays where is measured in
    docs/performance.md ("Rolled stages").
    """
    if rolled:
        return _rk_step_rolled(tab, f, y, stage_inputs, dt, stiff, all_aux)
    ks: list[Array] = []
    ys: list[Array] = []
    aux = None
    coef = None
    if tab.exponential and stiff is not None:
        sl, rate = stiff
        coef = exp_coefficients(tab, -rate * dt)
        y_lin = y[sl]
    for s, node in enumerate(tab.node):
        y_s = y
        for cf, k in zip(tab.a[s], ks, strict=False):
            if cf != 0.0:
                y_s = y_s + (cf * dt) * k
        if coef is not None:
            lin = coef.e_stage[s] * y_lin
            for j, cf in enumerate(coef.a[s]):
                if cf is not None:
                    lin = lin + dt * cf * (ks[j][sl] + rate * ys[j][sl])
            y_s = y_s.at[sl].set(lin)
        k, a = f(y_s, stage_inputs[node])
        if all_aux:
            aux = (a,) if s == 0 else (*aux, a)
        elif s == 0:
            aux = a
        ks.append(k)
        ys.append(y_s)
    acc = None
    for bj, k in zip(tab.b, ks, strict=True):
        term = k if bj == 1.0 else bj * k
        acc = term if acc is None else acc + term
    y_new = y + (dt / tab.b_div) * acc
    if coef is not None:
        lin = coef.e_step * y_lin
        for j, bj in enumerate(coef.b):
            lin = lin + dt * bj * (ks[j][sl] + rate * ys[j][sl])
        y_new = y_new.at[sl].set(lin)
    return y_new, aux


def _rk_step_rolled(tab: Tableau, f: VectorField, y: Array, stage_inputs: tuple[Any, Any, Any], dt: Any,
                    stiff: tuple[slice, Array] | None, all_aux: bool) -> tuple[Array, Any]:
    """rk_step with the stages in a lax.scan (rk_step's `rolled`): the rates k_s and stage states Y_s
    are carried as (S, m) arrays, row s written by stage s; the same coefficients as rk_step's."""
    n_st = len(tab.node)
    a_full = np.zeros((n_st, n_st))
    for s, row in enumerate(tab.a):
        a_full[s, : len(row)] = row
    a_mat, b_vec = jnp.asarray(a_full, y.dtype), jnp.asarray(tab.b, y.dtype)
    node = jnp.asarray(tab.node)
    inputs = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *stage_inputs)  # (3, ...) by node
    coef = None
    if tab.exponential and stiff is not None:
        sl, rate = stiff
        y_lin = y[sl]
        rate = jnp.broadcast_to(rate, y_lin.shape)  # a scalar rate too: the stacked coefficients need the entries' shape
        coef = exp_coefficients(tab, -rate * dt)
        zero = jnp.zeros_like(coef.e_step)
        e_stage = jnp.stack(coef.e_stage)  # (S, |sl|)
        a_exp = jnp.stack([jnp.stack([zero if j >= len(row) or row[j] is None else row[j] for j in range(n_st)])
                           for row in coef.a])  # (S, S, |sl|), structural zeros as zeros

    def stage(carry: tuple[Array, Array], s: Array) -> tuple[tuple[Array, Array], Any]:
        ks, ys = carry
        y_s = y + dt * jnp.sum(a_mat[s][:, None] * ks, axis=0)
        if coef is not None:
            lin = e_stage[s] * y_lin + dt * jnp.sum(a_exp[s] * (ks[:, sl] + rate * ys[:, sl]), axis=0)
            y_s = y_s.at[sl].set(lin)
        k, aux = f(y_s, jax.tree_util.tree_map(lambda x: x[node[s]], inputs))
        return (ks.at[s].set(k), ys.at[s].set(y_s)), aux

    empty = jnp.zeros((n_st,) + y.shape, y.dtype)
    (ks, ys), auxes = jax.lax.scan(stage, (empty, empty), jnp.arange(n_st))
    first = jax.tree_util.tree_map(lambda x: x[0], auxes)
    aux = tuple(jax.tree_util.tree_map(lambda x, s=s: x[s], auxes) for s in range(n_st)) if all_aux else first
    y_new = y + (dt / tab.b_div) * jnp.sum(b_vec[:, None] * ks, axis=0)
    if coef is not None:
        lin = coef.e_step * y_lin + dt * jnp.sum(jnp.stack(coef.b) * (ks[:, sl] + rate * ys[:, sl]), axis=0)
        y_new = y_new.at[sl].set(lin)
    return y_new, aux


def rk4(f: VectorField, y: Array, stage_inputs: tuple[Any, Any, Any], dt: float) -> tuple[Array, Any]:
    """Classic fourth-order Runge-Kutta step; stable for |lambda dt| < 2.78 on the real axis."""
    return rk_step(TABLEAUS["rk4"], f, y, stage_inputs, dt)


def euler(f: VectorField, y: Array, stage_inputs: tuple[Any, Any, Any], dt: float) -> tuple[Array, Any]:
    """Forward Euler (first order), for convergence comparisons only."""
    return rk_step(TABLEAUS["euler"], f, y, stage_inputs, dt)


def integrator(name: str) -> Callable[..., tuple[Array, Any]]:
    """step(f, y, stage_inputs, dt, stiff=None, all_aux=False, rolled=False) of the tableau `name`."""
    tab = TABLEAUS[name]

    def step(f: VectorField, y: Array, stage_inputs: tuple[Any, Any, Any], dt: Any, stiff: tuple[slice, Array] | None = None,
             all_aux: bool = False, rolled: bool = False) -> tuple[Array, Any]:
        return rk_step(tab, f, y, stage_inputs, dt, stiff, all_aux, rolled)

    step.__name__ = name
    return step


INTEGRATORS: dict[str, Callable[..., tuple[Array, Any]]] = {name: integrator(name) for name in TABLEAUS}
