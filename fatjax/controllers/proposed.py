"""The paper's FAT-based robust adaptive impedance controller (Section 4; docs/model.md §10).

Two Fourier-series estimates, W_xi of the lumped task-space uncertainty Xi (eq 10)
and W_f of the current-loop term f (eq 22), each (n beta) x n, adapted by eq 29
with the signs of the Lyapunov derivation (eqs 26-28).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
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
from fatjax.physics.arm import jacobian, matvec_t
from fatjax.physics.basis import stacked_basis
from fatjax.physics.impedance import target_acceleration
from fatjax.util.lanes import concat
from fatjax.util.schema import Field, number, vector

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

    reference = "filtered" (reading A, docs/model.md §10.2): v_d = h_t.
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

    return Controller("proposed", init, linear_step(form), num_weights=2 * nb * n)


TABLE = {
    "Kp": vector([1200.0, 1200.0], doc="1/s^2"),
    "Kd": vector([70.0, 70.0], doc="1/s"),
    "Kc": vector([100.0, 100.0], doc="V/A"),
    "gamma_xi": number(1e-4, "positive", "Gamma_xi = gamma_xi I; adaptation rate 1/gamma_xi"),
    "gamma_f": number(1e-4, "positive", "Gamma_f = gamma_f I; adaptation rate 1/gamma_f"),
    "sigma_xi": number(0.0, "nonneg", "sigma-modification"),
    "sigma_f": number(0.0, "nonneg", "sigma-modification"),
    "lyapunov_q": vector([1.0, 1.0, 1.0, 1.0], length="2n", doc="diagonal of Q (eq 27), [h entries, h' entries]"),
    "reference": Field("str", "filtered", choices=READINGS, doc="reference-model reading (docs/model.md §10.2)"),
    **BASIS_TABLE,
}


def modes(cfg: Any) -> list[tuple[float, str]]:
    """Fastest-mode estimates (1/s): the current loops with the W_f adaptation, the last joint's
    velocity loop through its current loop (base.velocity_loop_mode), and per axis the
    position loop with the Xi adaptation, e'' + Kd e' + Kp e + xi~ = 0, xi~' = k (p12 e + p22 e'),
    k = n |z|^2 / gamma_xi, so s^3 + Kd s^2 + (Kp + k p22) s + k p12 = 0."""
    g, n = cfg["proposed"], cfg.n_links
    z_sq = n * (g["basis_terms"] + 1) / 2  # |Z|^2 = n (1 + K), K harmonics of cos^2 + sin^2
    out = current_loop_modes(cfg, g["Kc"], 1.0 / g["gamma_f"], z_sq)
    out.append(velocity_loop_mode(cfg, g["Kd"], g["Kc"]))
    k = z_sq / g["gamma_xi"]
    for i in range(n):
        kp, kd = g["Kp"][i], g["Kd"][i]
        qh, qv = g["lyapunov_q"][i], g["lyapunov_q"][n + i]
        p12, p22 = qh / (2 * kp), (qv + qh / kp) / (2 * kd)
        roots = np.roots([1.0, kd, kp + k * p22, k * p12])
        out.append((float(np.max(np.abs(roots))), f"position loop and Xi adaptation of axis {i + 1}"))
    return out


# The graded grid's dt_max share 0.6 leaves a margin below 0.8, where sigma-modification
# (sigma_f = 0.05) already made the paper's circle unstable: the mode estimate is approximate.
CONTROLLER = ControllerDef(
    name="proposed",
    summary="the paper's FAT-based robust adaptive impedance controller; knows J and H only (Section 4)",
    table=TABLE,
    gains=ProposedGains,
    make=lambda n, options: make_proposed(n, **options),  # options: exactly the keys of `options` below
    options=("reference", "basis_terms"),
    tunable=("Kp", "Kd", "Kc", "gamma_xi", "gamma_f", "sigma_xi", "sigma_f", "lyapunov_q"),
    default_tuned=("Kp", "Kd", "Kc", "gamma_xi", "gamma_f"),
    modes=modes,
    dt_max_share=0.6,
    linear_form=lambda n, options: linear_form(n, **options),
    estimates=("xi", "f"),
)
