"""The paper's FAT-based robust adaptive impedance controller (Section 4; SPEC 3).

Two Fourier-series estimates, W_xi of the lumped task-space uncertainty Xi (eq 10)
and W_f of the current-loop term f (eq 22), each (n beta) x n, adapted by eq 29
with the signs of the Lyapunov derivation (eqs 26-28).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from fatjax.arm import jacobian
from fatjax.basis import stacked_basis
from fatjax.controllers.base import ControlOutput, Controller, ControllerInputs, ControllerParams
from fatjax.impedance import target_acceleration

READINGS = ("filtered", "exact")


class ProposedGains(NamedTuple):
    """Kp (n,) 1/s^2, Kd (n,) 1/s, Kc (n,) V/A: diagonal gains; gamma_xi, gamma_f (): the paper's
    Gamma = gamma I, so the adaptation RATE is 1/gamma; sigma_xi, sigma_f (): sigma-modification;
    lyapunov_q (2n,): diagonal of Q for x~ = [h - h_r; h' - h_r']; basis_period (): T_b in s."""

    Kp: Array
    Kd: Array
    Kc: Array
    gamma_xi: Array
    gamma_f: Array
    sigma_xi: Array
    sigma_f: Array
    lyapunov_q: Array
    basis_period: Array


class ProposedState(NamedTuple):
    """ht, ht_dot: target impedance (n,); hr, hr_dot: reference model (n,); w_xi, w_f: (n beta, n)."""

    ht: Array
    ht_dot: Array
    hr: Array
    hr_dot: Array
    w_xi: Array
    w_f: Array


def lyapunov_pb(kp: Array, kd: Array, q: Array) -> tuple[Array, Array]:
    """The rows of P B for A^T P + P A = -Q (eq 27), diagonal gains and Q, closed form per axis.

    With A_i = [[0, 1], [-kp, -kd]] and Q_i = diag(q_h, q_v):
    p12 = q_h / (2 kp), p22 = (q_v + q_h / kp) / (2 kd). Returns (p12, p22), each (n,),
    so that B^T P x~ = p12 (h - h_r) + p22 (h' - h_r').
    """
    n = kp.shape[0]
    q_h, q_v = q[:n], q[n:]
    p12 = q_h / (2.0 * kp)
    p22 = (q_v + q_h / kp) / (2.0 * kd)
    return p12, p22


def make_proposed(n: int, basis_terms: int, reference: str = "filtered") -> Controller:
    """Build the proposed controller for n joints, beta = basis_terms, and a reference-model reading.

    reference = "filtered" (SPEC reading A): v_d = h_t.
    reference = "exact" (reading B): v_d = h_t + Kp^-1 (Kd h_t' + h_t''), so x_r = [h_t; h_t'].
    """
    if reference not in READINGS:
        raise ValueError(f"proposed.reference: unknown reading {reference!r}; expected one of {READINGS}")
    nb = n * basis_terms

    def init(params: ControllerParams, inputs: ControllerInputs) -> ProposedState:
        d = inputs.ref.desired
        zeros = jnp.zeros((nb, n), d.pos.dtype)
        # h_t(0) = h_d(0), h_t'(0) = h_d'(0); x_r(0) = [h_t(0); h_t'(0)]; weights 0 (paper).
        return ProposedState(d.pos, d.vel, d.pos, d.vel, zeros, zeros)

    def step(params: ControllerParams, s: ProposedState, inputs: ControllerInputs) -> tuple[ProposedState, ControlOutput]:
        g = params.gains
        m, ref = inputs.meas, inputs.ref
        d = ref.desired
        ht_ddot = target_acceleration(params.impedance, s.ht, s.ht_dot, d.pos, d.vel, d.acc, m.force)
        if reference == "filtered":
            vd = s.ht
        else:
            vd = s.ht + (g.Kd * s.ht_dot + ht_ddot) / g.Kp
        hr_ddot = -g.Kp * s.hr - g.Kd * s.hr_dot + g.Kp * vd

        zz = stacked_basis(ref.z, n)
        xi_hat = s.w_xi.T @ zz
        aleph = -xi_hat / g.Kp  # eq 17
        v = aleph + vd  # eq 18
        jac = jacobian(params.model.link_lengths, m.q)
        current_ref = jac.T @ (-g.Kp * m.h - g.Kd * m.hd + g.Kp * v) / params.model.torque_constant  # eq 11
        e_i = m.current - current_ref
        f_hat = s.w_f.T @ zz
        voltage = f_hat - g.Kc * e_i  # eqs 20, 23

        p12, p22 = lyapunov_pb(g.Kp, g.Kd, g.lyapunov_q)
        pbx = p12 * (m.h - s.hr) + p22 * (m.hd - s.hr_dot)  # B^T P x~, (n,)
        w_xi_dot = (jnp.outer(zz, pbx) - g.sigma_xi * s.w_xi) / g.gamma_xi  # eq 29
        w_f_dot = -(jnp.outer(zz, e_i) + g.sigma_f * s.w_f) / g.gamma_f

        state_dot = ProposedState(s.ht_dot, ht_ddot, s.hr_dot, hr_ddot, w_xi_dot, w_f_dot)
        out = ControlOutput(voltage, current_ref, s.ht, s.hr, xi_hat, f_hat)
        return state_dot, out

    return Controller("proposed", init, step, num_weights=2 * nb * n)
