"""The paper's FAT-based robust adaptive impedance controller (Section 4; SPEC 3).

Two Fourier-series estimates, W_xi of the lumped task-space uncertainty Xi (eq 10)
and W_f of the current-loop term f (eq 22), each (n beta) x n, adapted by eq 29
with the signs of the Lyapunov derivation (eqs 26-28).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp
from jax import Array

from fatjax.arm import jacobian, matvec_t
from fatjax.basis import stacked_basis
from fatjax.controllers.base import Controller, ControllerInputs, ControllerParams, ControlOutput
from fatjax.impedance import target_acceleration
from fatjax.lanes import concat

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


class LinearForm(NamedTuple):
    """A controller whose adaptive weights enter linearly, split for the fast rollout.

    The controller state splits into `low` (a tuple of small arrays) and the weights
    Wt, shape (R, K): R estimated scalars, each a K-term series in the regressor
    Z = regressor(z) (K,). Every row obeys  Wt_r' = drive_r(t) Z(t) - decay_r Wt_r
    (both FAT laws have this form) and the law reads the weights only through the
    estimates est = Wt @ Z, shape (R,). The rollout integrates Wt in closed form per
    RK step, from three dot products per step (fatjax.rollout).

    split(state) -> (low, Wt); join(low, Wt) -> state;
    law(params, low, est, inputs) -> (low_dot, drive (R,), ControlOutput);
    decay(params) -> (R,) 1/s; regressor(z (..., beta)) -> (..., K).
    """

    split: Callable[[Any], tuple[Any, Array]]
    join: Callable[[Any, Array], Any]
    law: Callable[[ControllerParams, Any, Array, ControllerInputs], tuple[Any, Array, ControlOutput]]
    decay: Callable[[ControllerParams], Array]
    regressor: Callable[[Array], Array]


def _check_reading(reference: str) -> None:
    if reference not in READINGS:
        raise ValueError(f"proposed.reference: unknown reading {reference!r}; expected one of {READINGS}")


def linear_form(n: int, basis_terms: int, reference: str = "filtered") -> LinearForm:
    """The proposed law split as LinearForm: low = (h_t, h_t', h_r, h_r'), each (n,);
    Wt = [W_xi^T; W_f^T], shape (2n, n beta); est = (xi_hat, f_hat) = Wt @ Z; Z = 1_n (x) z."""
    _check_reading(reference)

    def split(s: ProposedState) -> tuple[tuple[Array, ...], Array]:
        return (s.ht, s.ht_dot, s.hr, s.hr_dot), jnp.concatenate([s.w_xi.T, s.w_f.T], axis=0)

    def join(low: tuple[Array, ...], wt: Array) -> ProposedState:
        return ProposedState(*low, wt[:n].T, wt[n:].T)

    def law(params: ControllerParams, low: tuple[Array, ...], est: Array, inputs: ControllerInputs) -> tuple[tuple, Array, ControlOutput]:
        g = params.gains
        m, d = inputs.meas, inputs.ref.desired
        ht, ht_dot, hr, hr_dot = low
        ht_ddot = target_acceleration(params.impedance, ht, ht_dot, d.pos, d.vel, d.acc, m.force)
        if reference == "filtered":
            vd = ht
        else:
            vd = ht + (g.Kd * ht_dot + ht_ddot) / g.Kp
        hr_ddot = -g.Kp * hr - g.Kd * hr_dot + g.Kp * vd

        xi_hat, f_hat = est[:n], est[n:]  # W_xi^T Z, W_f^T Z
        aleph = -xi_hat / g.Kp  # eq 17
        v = aleph + vd  # eq 18
        jac = jacobian(params.model.link_lengths, m.q)
        current_ref = matvec_t(jac, -g.Kp * m.h - g.Kd * m.hd + g.Kp * v) / params.model.torque_constant  # eq 11
        e_i = m.current - current_ref
        voltage = f_hat - g.Kc * e_i  # eqs 20, 23

        p12, p22 = lyapunov_pb(g.Kp, g.Kd, g.lyapunov_q)
        pbx = p12 * (m.h - hr) + p22 * (m.hd - hr_dot)  # B^T P x~, (n,)
        # eq 29 as Wt_r' = drive_r Z - decay_r Wt_r: W_xi' = (Z pbx^T - sigma_xi W_xi) / gamma_xi,
        # W_f' = -(Z e_I^T + sigma_f W_f) / gamma_f.
        drive = concat([pbx / g.gamma_xi, -e_i / g.gamma_f])
        out = ControlOutput(voltage, current_ref, ht, hr, xi_hat, f_hat)
        return (ht_dot, ht_ddot, hr_dot, hr_ddot), drive, out

    def decay(params: ControllerParams) -> Array:
        g = params.gains
        ones = jnp.ones(n, jnp.result_type(g.sigma_xi, g.gamma_xi))
        return jnp.concatenate([ones * (g.sigma_xi / g.gamma_xi), ones * (g.sigma_f / g.gamma_f)])

    def regressor(z: Array) -> Array:
        return stacked_basis(z, n)

    return LinearForm(split, join, law, decay, regressor)


def make_proposed(n: int, basis_terms: int, reference: str = "filtered") -> Controller:
    """Build the proposed controller for n joints, beta = basis_terms, and a reference-model reading.

    reference = "filtered" (SPEC reading A): v_d = h_t.
    reference = "exact" (reading B): v_d = h_t + Kp^-1 (Kd h_t' + h_t''), so x_r = [h_t; h_t'].
    """
    _check_reading(reference)
    nb = n * basis_terms
    form = linear_form(n, basis_terms, reference)

    def init(params: ControllerParams, inputs: ControllerInputs) -> ProposedState:
        d = inputs.ref.desired
        zeros = jnp.zeros((nb, n), d.pos.dtype)
        # h_t(0) = h_d(0), h_t'(0) = h_d'(0); x_r(0) = [h_t(0); h_t'(0)]; weights 0 (paper).
        return ProposedState(d.pos, d.vel, d.pos, d.vel, zeros, zeros)

    def step(params: ControllerParams, s: ProposedState, inputs: ControllerInputs) -> tuple[ProposedState, ControlOutput]:
        # The straightforward evaluation: estimates W^T Z (eqs 17, 20) and the weight rates (eq 29)
        # from the full weights at this stage. (The fast rollout integrates the weights in closed form.)
        low, wt = form.split(s)
        zz = form.regressor(inputs.ref.z)
        low_dot, drive, out = form.law(params, low, wt @ zz, inputs)
        wt_dot = drive[:, None] * zz[None, :] - form.decay(params)[:, None] * wt
        return form.join(low_dot, wt_dot), out

    return Controller("proposed", init, step, num_weights=2 * nb * n)
