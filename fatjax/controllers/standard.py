"""The standard FAT adaptive impedance controller of Huang and Chien (the paper's ref 28).

A RECONSTRUCTION (SPEC 4): the paper only names it and its source was not available.
Task-space M(h), C(h, h'), g(h) and the current-loop term f are each represented
entry by entry by Fourier series (each entry m_ij, c_ij, g_i, f_i has its own beta
coefficients) and adapted by gradient laws from V = s^T M_x s / 2 + e_I^T L e_I / 2 + ...
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from fatjax.arm import jacobian, small_solve
from fatjax.controllers.base import ControlOutput, Controller, ControllerInputs, ControllerParams
from fatjax.impedance import target_acceleration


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


def make_standard(n: int, basis_terms: int) -> Controller:
    """Build the standard controller for n joints and beta = basis_terms."""
    b = basis_terms

    def init(params: ControllerParams, inputs: ControllerInputs) -> StandardState:
        d = inputs.ref.desired
        dt = d.pos.dtype
        return StandardState(
            d.pos, d.vel, jnp.zeros((n, n, b), dt), jnp.zeros((n, n, b), dt), jnp.zeros((n, b), dt), jnp.zeros((n, b), dt)
        )

    def step(params: ControllerParams, s: StandardState, inputs: ControllerInputs) -> tuple[StandardState, ControlOutput]:
        g = params.gains
        m, ref = inputs.meas, inputs.ref
        d, z = ref.desired, ref.z
        ht_ddot = target_acceleration(params.impedance, s.ht, s.ht_dot, d.pos, d.vel, d.acc, m.force)
        e = m.h - s.ht
        e_dot = m.hd - s.ht_dot
        sl = e_dot + g.Lam * e
        v = s.ht_dot - g.Lam * e
        a = ht_ddot - g.Lam * e_dot
        m_hat = s.w_m @ z
        c_hat = s.w_c @ z
        g_hat = s.w_g @ z
        f_hat = s.w_f @ z
        force_ref = m_hat @ a + c_hat @ v + g_hat + m.force - g.Kd * sl
        jac = jacobian(params.model.link_lengths, m.q)
        h_diag = params.model.torque_constant
        current_ref = jac.T @ force_ref / h_diag
        e_i = m.current - current_ref
        # The last term cancels the s^T J^-T H e_I coupling in V'.
        voltage = f_hat - g.Kc * e_i - h_diag * small_solve(jac, sl)

        w_m_dot = -g.qM * (jnp.einsum("i,j,b->ijb", sl, a, z) + g.sigma * s.w_m)
        w_c_dot = -g.qC * (jnp.einsum("i,j,b->ijb", sl, v, z) + g.sigma * s.w_c)
        w_g_dot = -g.qg * (jnp.outer(sl, z) + g.sigma * s.w_g)
        w_f_dot = -g.qf * (jnp.outer(e_i, z) + g.sigma * s.w_f)
        state_dot = StandardState(s.ht_dot, ht_ddot, w_m_dot, w_c_dot, w_g_dot, w_f_dot)
        xi_hat = jnp.zeros_like(e)
        out = ControlOutput(voltage, current_ref, s.ht, s.ht, xi_hat, f_hat)
        return state_dot, out

    return Controller("standard", init, step, num_weights=2 * n * n * b + 2 * n * b)
