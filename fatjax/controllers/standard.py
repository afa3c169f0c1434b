"""The standard FAT adaptive impedance controller of Huang and Chien (the paper's ref 28).

A RECONSTRUCTION (docs/model.md §11): the paper only names it and its source was not available.
Task-space M(h), C(h, h'), g(h) and the current-loop term f are each represented
entry by entry by Fourier series (each entry m_ij, c_ij, g_i, f_i has its own beta
coefficients) and adapted by gradient laws from V = s^T M_x s / 2 + e_I^T L e_I / 2 + ...
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
from jax import Array

from fatjax.controllers.base import (
    BASIS_TABLE,
    Controller,
    ControllerDef,
    ControllerInputs,
    ControllerParams,
    ControlOutput,
    LinearForm,
    current_loop_modes,
    linear_step,
    velocity_loop_mode,
)
from fatjax.physics.arm import jacobian, matvec, matvec_t, small_solve
from fatjax.physics.impedance import target_acceleration
from fatjax.util.lanes import Lanes, concat, outer_flat, zeros_like
from fatjax.util.schema import number, vector


class StandardGains(NamedTuple):
    """Lam (n,) 1/s: sliding surface; Kd (n,) N s/m; Kc (n,) V/A; qM, qC, qg, qf (): adaptation
    rates; sigma (): sigma-modification; basis_period (): T_b in s."""

    Lam: Array
    Kd: Array
    Kc: Array
    qM: Array
    qC: Array
    qg: Array
    qf: Array
    sigma: Array
    basis_period: Array


class StandardState(NamedTuple):
    """ht, ht_dot (n,): target impedance; w_m, w_c (n, n, beta); w_g, w_f (n, beta)."""

    ht: Array
    ht_dot: Array
    w_m: Array
    w_c: Array
    w_g: Array
    w_f: Array


def _matvec_flat(flat: Array, x: Array, n: int) -> Array:
    """flat.reshape(n, n) @ x for a row-major flat (n n,) matrix; a Lanes if flat or x is one."""
    if isinstance(flat, Lanes) or isinstance(x, Lanes):
        rows = []
        for i in range(n):
            acc = flat[i * n] * x[0]
            for j in range(1, n):
                acc = acc + flat[i * n + j] * x[j]
            rows.append(acc)
        return Lanes(rows)
    return matvec(flat.reshape(n, n), x)


def linear_form(n: int, basis_terms: int) -> LinearForm:
    """The standard law split as LinearForm: low = (h_t, h_t'), each (n,);
    Wt = [w_M (n n rows); w_C (n n); w_g (n); w_f (n)], shape (2 n^2 + 2 n, beta), rows of
    w_M and w_C in row-major (i, j) order; est = Wt @ z; the regressor is z itself."""
    b = basis_terms
    nn = n * n

    def split(s: StandardState) -> tuple[tuple[Array, Array], Array]:
        wt = jnp.concatenate([s.w_m.reshape(nn, b), s.w_c.reshape(nn, b), s.w_g, s.w_f], axis=0)
        return (s.ht, s.ht_dot), wt

    def join(low: tuple[Array, Array], wt: Array) -> StandardState:
        w_m, w_c = wt[:nn].reshape(n, n, b), wt[nn : 2 * nn].reshape(n, n, b)
        return StandardState(low[0], low[1], w_m, w_c, wt[2 * nn : 2 * nn + n], wt[2 * nn + n :])

    def law(params: ControllerParams, low: tuple[Array, Array], est: Array, inputs: ControllerInputs) -> tuple[tuple, Array, ControlOutput]:
        g = params.gains
        m, d = inputs.meas, inputs.ref.desired
        ht, ht_dot = low
        ht_ddot = target_acceleration(params.impedance, ht, ht_dot, d.pos, d.vel, d.acc, m.force)
        e = m.h - ht
        e_dot = m.hd - ht_dot
        sl = e_dot + g.Lam * e
        v = ht_dot - g.Lam * e
        a = ht_ddot - g.Lam * e_dot
        # est = (M^ row-major, C^ row-major, g^, f^)
        g_hat = est[2 * nn : 2 * nn + n]
        f_hat = est[2 * nn + n :]
        force_ref = _matvec_flat(est[:nn], a, n) + _matvec_flat(est[nn : 2 * nn], v, n) + g_hat + m.force - g.Kd * sl
        jac = jacobian(params.model.link_lengths, m.q)
        h_diag = params.model.torque_constant
        current_ref = matvec_t(jac, force_ref) / h_diag
        e_i = m.current - current_ref
        # The last term cancels the s^T J^-T H e_I coupling in V'.
        voltage = f_hat - g.Kc * e_i - h_diag * small_solve(jac, sl)
        # w_M,ij' = -qM (s_i a_j z + sigma w_M,ij), and alike for w_C (v), w_g (1), w_f (e_I).
        drive = concat([-g.qM * outer_flat(sl, a), -g.qC * outer_flat(sl, v), -g.qg * sl, -g.qf * e_i])
        out = ControlOutput(voltage, current_ref, ht, ht, zeros_like(e), f_hat)
        return (ht_dot, ht_ddot), drive, out

    def decay(params: ControllerParams) -> Array:
        g = params.gains
        rates = (g.qM, g.qC, g.qg, g.qf)
        return jnp.concatenate([jnp.broadcast_to(r * g.sigma, (k,)) for r, k in zip(rates, (nn, nn, n, n), strict=True)])

    def regressor(z: Array) -> Array:
        return z

    return LinearForm(split, join, law, decay, regressor)


def make_standard(n: int, basis_terms: int) -> Controller:
    """Build the standard controller for n joints and beta = basis_terms."""
    b = basis_terms
    form = linear_form(n, basis_terms)

    def init(params: ControllerParams, inputs: ControllerInputs) -> StandardState:
        d = inputs.ref.desired
        dt = d.pos.dtype
        return StandardState(
            d.pos, d.vel, jnp.zeros((n, n, b), dt), jnp.zeros((n, n, b), dt), jnp.zeros((n, b), dt), jnp.zeros((n, b), dt)
        )

    return Controller("standard", init, linear_step(form), num_weights=2 * n * n * b + 2 * n * b)


TABLE = {
    "Lam": vector([10.0, 10.0], doc="1/s"),
    "Kd": vector([20.0, 20.0], doc="N s/m"),
    "Kc": vector([100.0, 100.0], doc="V/A"),
    "qM": number(1.0, "positive", "adaptation rate"),
    "qC": number(1.0, "positive", "adaptation rate"),
    "qg": number(100.0, "positive", "adaptation rate"),
    "qf": number(1e4, "positive", "adaptation rate"),
    "sigma": number(0.0, "nonneg", "sigma-modification"),
    **BASIS_TABLE,
}


def modes(cfg: Any) -> list[tuple[float, str]]:
    """Fastest-mode estimates (1/s): the current loops with the w_f adaptation at rate qf, and the
    last joint's velocity loop through its current loop (base.velocity_loop_mode: -Kd s in F_d)."""
    g = cfg["standard"]
    return [*current_loop_modes(cfg, g["Kc"], g["qf"], (g["basis_terms"] + 1) / 2), velocity_loop_mode(cfg, g["Kd"], g["Kc"])]


# dt_max share 0.3: its mse_current is 20x smaller than the proposed one's and its current
# loop faster, so it needs the smaller share to stay within 1e-4 of a converged run.
CONTROLLER = ControllerDef(
    name="standard",
    summary="Huang and Chien's FAT adaptive impedance controller (a reconstruction, docs/model.md §11); knows J and H only",
    table=TABLE,
    gains=StandardGains,
    make=lambda n, options: make_standard(n, **options),  # options: exactly the keys of `options` below
    options=("basis_terms",),
    tunable=("Lam", "Kd", "Kc", "qM", "qC", "qg", "qf", "sigma"),
    default_tuned=("Lam", "Kd", "Kc", "qM", "qC", "qg", "qf"),
    modes=modes,
    dt_max_share=0.3,
    linear_form=lambda n, options: linear_form(n, **options),
    estimates=("f",),
)
