"""The standard FAT controller (docs/model.md §11, a reconstruction of Huang & Chien): Lyapunov-based
stability on the contact-free circle, gradients against finite differences, weight structure."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from fdcheck import fd_check

from fatjax import build, load_config, replace, rollout
from fatjax.controllers import ControllerInputs
from fatjax.controllers.standard import make_standard
from fatjax.physics import arm
from fatjax.physics.impedance import target_acceleration
from fatjax.physics.plant import initial_state, measure
from fatjax.physics.trajectory import desired
from fatjax.sim.rollout import reference_signals

STANDARD = ("Lam", "Kd", "Kc", "qM", "qC", "qg", "qf")


def _nonadaptive_v(params, traj):
    """V0(t) = s^T M_x s / 2 + e_I^T L e_I / 2 on the recorded samples, M_x = J^-T D(q) J^-1 (true plant).

    Without contact h_t = h_d (eq 8 with F_ext = 0 and h_t(0) = h_d(0), h_t'(0) = h_d'(0)), so
    s = (h' - h_d') + Lam (h - h_d) uses the analytic h_d'.
    """
    d = desired(params.trajectory, "circle", traj.t)
    lam = params.controller.gains.Lam
    s = (traj.hd - d.vel) + lam * (traj.h - d.pos)

    def m_x(q):
        j_inv = jnp.linalg.inv(arm.jacobian(params.plant.arm.link_lengths, q))
        return j_inv.T @ arm.mass_matrix(params.plant.arm, q) @ j_inv

    mx = jax.vmap(m_x)(traj.q)
    e_i = traj.current - traj.current_ref
    v0 = 0.5 * jnp.einsum("ti,tij,tj->t", s, mx, s) + 0.5 * jnp.sum(params.plant.motor.inductance * e_i**2, axis=1)
    return np.asarray(v0)


@pytest.mark.slow
def test_lyapunov_nonadaptive_part_decays_and_stays_bounded():
    """docs/model.md §11.3: V = s^T M_x s / 2 + e_I^T L e_I / 2 + sum_k |w~_k|^2 / (2 q_k). With
    F_d = M^ a + C^ v + g^ + F_ext - Kd s, the skew symmetry of M_x' - 2 C_x, and
    L e_I' = f^ - f - Kc e_I - H J^-1 s (the last term cancels s^T J^-T H e_I), the
    adaptation laws cancel the weight-error terms and leave
        V' = -s^T Kd s - e_I^T Kc e_I + s^T eps_x + e_I^T eps_f,
    with eps the Fourier truncation errors. So (i) while the weight errors are still
    those of the initial zeros the non-adaptive part V0 decays at the rates Kd / M_x and
    Kc / L (the 5 cm start offset and I(0) = 0 are wiped out within 0.1 s), and (ii) V
    never grows beyond its initial value plus the truncation-error drive, so V0 <= V stays
    bounded: energy moves between V0 and the weight terms while the weights learn (V0 is
    not monotone), but V0 stays an order of magnitude below V0(0) and does not grow.
    The wall is moved out of reach (contact-free circle) so that V is smooth.
    The check can fail: with every adaptation rate negated (the sign error of ascending V
    instead of descending it) the same run breaks the bound, and it is asserted to.
    """
    cfg = load_config("configs/circle.toml", {"controller.kind": "standard", "wall.position": 5.0})
    params, static = build(cfg, save_every=100)  # 10 ms samples
    res = rollout(params, static)
    tr = res.trajectory
    assert not bool(res.metrics.diverged)
    assert float(res.metrics.peak_force) == 0.0
    np.testing.assert_allclose(tr.h_target, tr.h_desired, atol=1e-12)  # h_t = h_d without contact
    t = np.asarray(tr.t)
    v0 = _nonadaptive_v(params, tr)
    assert np.all(np.isfinite(v0))
    v_init = v0[0]
    assert v_init > 0.05  # the start is 5 cm off h_d(0) and h' = 0 against h_d' = 0.63 m/s
    transient = v0[(t > 0) & (t <= 0.1)]
    assert transient.min() < 1e-2 * v_init  # (i) the initial error decays by two orders
    mid, late = v0[(t > 0.1) & (t < 1.0)], v0[t >= 1.0]
    assert mid.max() < 0.2 * v_init and late.max() < 0.2 * v_init  # (ii) bounded, well below V0(0)
    assert late.max() < mid.max()  # and not growing

    g = params.controller.gains
    bad_params = replace(params, {f"standard.{k}": -getattr(g, k) for k in ("qM", "qC", "qg", "qf")})
    bad = rollout(bad_params, static).trajectory  # same Static: no recompile
    v_bad = _nonadaptive_v(bad_params, bad)
    assert not np.all(np.isfinite(v_bad)) or np.nanmax(v_bad[t >= 1.0]) > 0.2 * v_init


@pytest.mark.slow
def test_standard_gain_gradients(short_cfg):
    """d mse_task / d (Lam, Kd, Kc, qM, qC, qg, qf) by reverse mode against central differences
    (0.2 s, before contact). Forward Euler keeps the reverse-mode compile a quarter of RK4's: the
    controller, plant and scan are the same code either way (RK4's gradient: test_gradients.py)."""
    params, static = build(short_cfg(**{"controller.kind": "standard", "simulation.integrator": "euler"}), save_every=0)
    gains = params.controller.gains

    def loss(x):
        return rollout(replace(params, {f"standard.{k}": v for k, v in x.items()}), static).metrics.mse_task

    fd_check(loss, {k: getattr(gains, k) for k in STANDARD})


def test_weights_keep_the_paper_structure():
    """Each entry m_ij, c_ij, g_i, f_i of the estimates has its own beta coefficients:
    M^_ij = w_M,ij^T z (an n x n x beta array, not one shared vector), and num_weights counts them."""
    cfg = load_config("configs/circle.toml", {"controller.kind": "standard", "simulation.duration": 0.01})
    params, static = build(cfg, save_every=0)
    n, beta = static.n_links, static.basis_terms
    ctrl = make_standard(n, beta)
    w_m = jnp.asarray(np.random.default_rng(0).normal(size=(n, n, beta)))

    @jax.jit
    def probe(w_m):
        ref = reference_signals(params, static, jnp.asarray(0.3))
        x0 = initial_state(params.plant, params.trajectory.start)
        inputs = ControllerInputs(measure(params.plant, x0), ref)
        s0 = ctrl.init(params.controller, inputs)
        st = s0._replace(w_m=w_m)
        _, out = ctrl.step(params.controller, st, inputs)
        # Bumping one coefficient (b = 3) of one entry m_01 changes F_d by e_0 z_3 a_1 only,
        # mapped to currents by H^-1 J^T.
        _, out2 = ctrl.step(params.controller, st._replace(w_m=w_m.at[0, 1, 3].add(1.0)), inputs)
        d, lam = ref.desired, params.controller.gains.Lam
        a = target_acceleration(params.controller.impedance, s0.ht, s0.ht_dot, d.pos, d.vel, d.acc, inputs.meas.force)
        a = a - lam * (inputs.meas.hd - s0.ht_dot)
        jac = arm.jacobian(params.controller.model.link_lengths, x0.q)
        expected = jac.T @ jnp.array([ref.z[3] * a[1], 0.0]) / params.controller.model.torque_constant
        return s0, out2.current_ref - out.current_ref, expected

    s0, change, expected = probe(w_m)
    assert s0.w_m.shape == (n, n, beta) and s0.w_c.shape == (n, n, beta)
    assert s0.w_g.shape == (n, beta) and s0.w_f.shape == (n, beta)
    assert ctrl.num_weights == sum(np.size(w) for w in (s0.w_m, s0.w_c, s0.w_g, s0.w_f)) == 2 * n * n * beta + 2 * n * beta
    assert np.all(np.abs(np.asarray(expected)) > 1e-6)
    np.testing.assert_allclose(change, expected, rtol=1e-10)
