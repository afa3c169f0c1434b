"""n-link arms: the generic model, the 3-link task space (x, y, phi), configs, tracking, scaling."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fatjax.config.load import ConfigError, build, desired_path, fastest_mode, load_config
from fatjax.controllers import ControllerInputs
from fatjax.physics import arm, plant
from fatjax.physics.arm import ArmParams
from fatjax.physics.trajectory import TrajectoryParams, desired, task_start
from fatjax.sim.integrator import rk4
from fatjax.sim.rollout import controller_of, rollout
from fatjax.studies import scaling


def arm_params(n, gravity=9.81):
    rng = np.random.default_rng(n)
    lengths = rng.uniform(0.3, 0.8, n)
    return ArmParams(
        jnp.array(lengths), jnp.array(lengths * rng.uniform(0.3, 0.7, n)), jnp.array(rng.uniform(0.2, 1.0, n)),
        jnp.array(rng.uniform(0.005, 0.03, n)), jnp.array(gravity),
    )


# ----------------------------------------------------------------------------- the generic model
def test_generic_model_equals_eq43_with_payload_masses():
    p = arm_params(2)
    rng = np.random.default_rng(1)
    q, qd = jnp.array(rng.normal(size=(5, 2)) * 2), jnp.array(rng.normal(size=(5, 2)) * 3)
    m = p.link_masses.at[1].add(4.0)  # the payload changes the last link's mass

    @jax.jit
    @jax.vmap
    def both(q, qd):
        return (arm.mass_matrix(p, q, m), arm.mass_matrix_generic(p, q, m), arm.bias_forces(p, q, qd, m),
                arm.bias_forces_generic(p, q, qd, m))

    d43, d_gen, b43, b_gen = both(q, qd)
    np.testing.assert_allclose(d43, d_gen, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b43, b_gen, rtol=0, atol=1e-12)
    assert np.max(np.abs(b43)) > 10.0  # gravity and Coriolis terms of real size


def _lagrangian(p, q, qd):
    """L = T - V straight from the link geometry (no COM Jacobians), for an independent check."""
    n = q.shape[0]

    def coms(qq):
        th = jnp.cumsum(qq)
        u = jnp.stack([jnp.cos(th), jnp.sin(th)], axis=1)  # (n, 2) link directions
        joints = jnp.concatenate([jnp.zeros((1, 2)), jnp.cumsum(p.link_lengths[:, None] * u, axis=0)[:-1]])
        return joints + p.link_com[:, None] * u

    pos, vel = jax.jvp(coms, (q,), (qd,))
    thd = jnp.cumsum(qd)
    kinetic = 0.5 * jnp.sum(p.link_masses * jnp.sum(vel**2, axis=1)) + 0.5 * jnp.sum(p.link_inertias * thd**2)
    assert pos.shape == (n, 2)
    return kinetic - p.gravity * jnp.sum(p.link_masses * pos[:, 1])


@pytest.mark.parametrize("n", [3, pytest.param(4, marks=pytest.mark.slow)])
def test_generic_model_equals_lagrange_by_autodiff(n):
    p = arm_params(n)
    rng = np.random.default_rng(2)
    q, qd = jnp.array(rng.normal(size=(3, n)) * 2), jnp.array(rng.normal(size=(3, n)) * 3)

    @jax.jit
    @jax.vmap
    def both(q, qd):
        d_ref = jax.hessian(_lagrangian, argnums=2)(p, q, qd)
        # d/dt dL/dq' - dL/dq at q'' = 0: the velocity and gravity terms C q' + g.
        mixed = jax.jacfwd(jax.grad(_lagrangian, argnums=2), argnums=1)(p, q, qd)
        bias_ref = mixed @ qd - jax.grad(_lagrangian, argnums=1)(p, q, qd)
        return arm.mass_matrix(p, q), d_ref, arm.bias_forces(p, q, qd), bias_ref

    d, d_ref, b, b_ref = both(q, qd)
    np.testing.assert_allclose(d, d_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b, b_ref, rtol=0, atol=1e-11)
    assert np.all(np.linalg.eigvalsh(np.asarray(d_ref)) > 0)
    assert np.max(np.abs(b_ref)) > 1.0


@jax.jit
def _run_passive(p, y, dt, steps):
    """RK4 of the passive arm (no torque, no wall): (y(T), E(0), max |E(t) - E(0)|); one compile per n."""
    n = y.shape[0] // 2

    def field(y, _):
        q, qd = y[:n], y[n:]
        return jnp.concatenate([qd, arm.small_solve(arm.mass_matrix(p, q), -arm.bias_forces(p, q, qd))]), None

    def energy(y):
        return arm.kinetic_energy(p, y[:n], y[n:]) + arm.potential_energy(p, y[:n])

    def body(_, c):
        y, e0, worst = c
        y = rk4(field, y, (None, None, None), dt)[0]
        return y, e0, jnp.maximum(worst, jnp.abs(energy(y) - e0))

    return jax.lax.fori_loop(0, steps, body, (y, energy(y), jnp.zeros(())))


def _energy_drift(p, y, duration=1.0):
    """Max |E(t) - E(0)| over `duration` s for RK4 steps dt = 1e-3 and 5e-4 s: (drifts (2,), y(T) at 5e-4, E(0))."""
    out = [_run_passive(p, y, dt, round(duration / dt)) for dt in (1e-3, 5e-4)]
    return np.array([float(o[2]) for o in out]), out[1][0], float(out[0][1])


@pytest.mark.parametrize("n", [3, 4])
@pytest.mark.slow
def test_passive_arm_conserves_energy(n):
    """No torque, no wall: without gravity the kinetic energy, with gravity the total energy is constant.

    RK4 is not symplectic, so the drift must be small and vanish as dt^4 (a wrong
    Coriolis term leaves a drift that does not shrink with dt).
    """
    for gravity, qd0 in ((0.0, jnp.linspace(1.5, -2.0, n)), (9.81, jnp.zeros(n))):
        p = arm_params(n, gravity)
        y0 = jnp.concatenate([jnp.linspace(0.3, 1.2, n), qd0])
        drift, y_end, e0 = _energy_drift(p, y0)
        scale = abs(e0) if gravity == 0.0 else float(jnp.sum(p.link_masses) * gravity * jnp.sum(p.link_lengths))
        assert drift[1] < 1e-7 * scale, (gravity, drift, scale)
        assert drift[0] / drift[1] > 10.0, (gravity, drift)  # fourth order: 16
        assert float(jnp.max(jnp.abs(y_end[:n] - y0[:n]))) > 0.3  # the arm really moved
        assert float(arm.kinetic_energy(p, y_end[:n], y_end[n:])) > 0.05


# ----------------------------------------------------------------------------- the task space (x, y, phi)
def test_three_link_kinematics():
    lengths = jnp.array([0.75, 0.75, 0.3])
    q, qd = jnp.array([0.3, 1.1, -1.6]), jnp.array([0.7, -1.3, 0.4])
    h = arm.forward_kinematics(lengths, q)
    np.testing.assert_allclose(h[2], q.sum(), atol=1e-15)
    jac = jax.jacfwd(lambda qq: arm.forward_kinematics(lengths, qq))(q)
    np.testing.assert_allclose(arm.jacobian(lengths, q), jac, atol=1e-14)
    jdot = jax.jvp(lambda qq: arm.jacobian(lengths, qq) @ qd, (q,), (qd,))[1]
    np.testing.assert_allclose(arm.jacobian_dot_qdot(lengths, q, qd), jdot, atol=1e-14)
    # det J = l1 l2 sin q2: the tool link never makes J singular.
    np.testing.assert_allclose(np.linalg.det(jac), 0.75 * 0.75 * math.sin(1.1), rtol=1e-12)
    b = jnp.array([0.3, -0.2, 0.5])
    np.testing.assert_allclose(arm.small_solve(jac, b), np.linalg.solve(jac, b), rtol=1e-12)

    qk = arm.inverse_kinematics_3link(lengths, h[:2], h[2])
    np.testing.assert_allclose(qk, q, atol=1e-12)  # q2 = 1.1 > 0: the elbow-up branch


@pytest.mark.parametrize("n", [1, 4])
def test_unsupported_n_fails_clearly(n):
    with pytest.raises(ValueError, match="robot.link_lengths: .*supported: n = 2, 3"):
        arm.jacobian(jnp.ones(n), jnp.zeros(n))
    with pytest.raises(ConfigError, match=rf"robot.link_lengths: {n}-link arms are not supported"):
        load_config(None, {"robot.link_lengths": [0.5] * n})


def test_desired_gains_a_constant_orientation_entry():
    p = TrajectoryParams(
        jnp.array([0.8, 0.75]), jnp.array([0.8, 1.0]), jnp.array(0.2), jnp.array(2.0), jnp.zeros((4, 2)),
        jnp.array(1.0), jnp.array(0.4),
    )
    t = jnp.linspace(0.0, 2.0, 7)
    d2, d3 = desired(p, "circle", t), desired(p, "circle", t, 3)
    for a2, a3 in zip(d2, d3, strict=True):
        assert a3.shape == (7, 3)
        np.testing.assert_array_equal(a3[:, :2], a2)  # the 2-D part is unchanged
    np.testing.assert_array_equal(d3.pos[:, 2], 0.4)
    np.testing.assert_array_equal(np.stack([d3.vel[:, 2], d3.acc[:, 2], d3.jerk[:, 2]]), 0.0)
    np.testing.assert_allclose(d2.pos[0], [0.8, 0.8], atol=1e-15)
    np.testing.assert_array_equal(task_start(p, 3), [0.8, 0.75, 0.4])
    np.testing.assert_array_equal(task_start(p, 2), [0.8, 0.75])


@pytest.mark.slow  # 12-16 s: compiles (docs/testing.md, the nineteenth session's fast-tier row)
def test_three_link_config_and_initial_state():
    cfg = load_config("configs/circle_3link.toml")
    assert cfg.n_links == 3
    # The n = 3 defaults are the config file's values.
    defaults = load_config(None, {"robot.link_lengths": [0.75, 0.75, 0.3]})
    for table in ("robot", "motor", "impedance", "proposed", "standard", "trajectory", "wall"):
        assert dict(defaults[table]) == dict(cfg[table]), table
    params, static = build(cfg)
    x0 = plant.initial_state(params.plant, task_start(params.trajectory, 3))
    np.testing.assert_allclose(arm.forward_kinematics(params.plant.arm.link_lengths, x0.q), [0.8, 0.75, 0.0], atol=1e-12)
    assert float(x0.q[1]) > 0.0
    # the wrist path keeps |sin q2| well above the margin
    wrist = desired_path(cfg) - np.array([0.3, 0.0])
    c2 = (np.sum(wrist**2, axis=1) - 2 * 0.75**2) / (2 * 0.75**2)
    assert np.min(np.sqrt(1 - c2**2)) > 0.8


@pytest.mark.parametrize(
    "over, message",
    [
        ({"trajectory.orientation": math.pi}, r"trajectory.center / trajectory.radius: the path leaves the reachable workspace .* \(wrist point"),
        ({"simulation.singularity_margin": 0.9}, r"trajectory.center / trajectory.radius: .*singularity margin .* \(wrist point.*\|sin q2\| = 0.839"),
        ({"robot.link_com": [0.375, 0.375, 0.5]}, "robot.link_com: entry 3"),
        ({"proposed.Kp": [1200.0, 1200.0]}, r"proposed.Kp: expected 3 entries"),
    ],
)
def test_three_link_config_errors(over, message):
    with pytest.raises(ConfigError, match=message):
        load_config("configs/circle_3link.toml", over)


# ----------------------------------------------------------------------------- closed loop
# the standard controller on three links: exhaustive (--exhaustive); the full run compiles and costs its n = 3 law in
# test_controller_flops_grow_with_n_and_standard_costs_more and tracks with it on two links throughout
@pytest.mark.parametrize("kind", ["proposed", pytest.param("standard", marks=pytest.mark.exhaustive)])
@pytest.mark.slow
def test_both_controllers_track_the_three_link_circle(kind):
    """1 s of the 3-link circle with the wall contact (0.27 to 0.73 s): no divergence, small errors."""
    cfg = load_config("configs/circle_3link.toml", {"controller.kind": kind, "simulation.duration": 1.0, "simulation.save_every": 50})
    params, static = build(cfg)
    res = rollout(params, static)
    m = res.metrics
    assert not bool(m.diverged)
    # Scale: an arm that stood still at its start, 1/2 int |h_d - h(0)|^2 dt.
    t = np.linspace(0.0, 1.0, 2001)
    hd = np.asarray(desired(params.trajectory, "circle", t, 3).pos)
    gap = 0.5 * np.sum((hd - np.array([0.8, 0.75, 0.0])) ** 2, axis=1)
    scale = float(np.sum(0.5 * (gap[1:] + gap[:-1]) * np.diff(t)))
    assert float(m.mse_task) < 0.05 * scale, (float(m.mse_task), scale)
    assert float(m.mse_desired) < 0.1 * scale
    tr = res.trajectory
    assert np.max(np.abs(np.asarray(tr.h[:, 2]))) < 0.01  # the orientation is held (rad)
    assert np.max(np.abs(np.asarray(tr.h - tr.h_target)[:, :2])) < 0.06  # m: bounded tracking error
    assert 0.25 < float(m.first_contact_time) < 0.4 and 10.0 < float(m.peak_force) < 200.0


def test_step_check_sees_the_tool_links_velocity_loop():
    """The light tool link's velocity loop, closed through its current loop (controllers.base.
    velocity_loop_mode), is the 3-link arm's fastest estimated mode for both FAT laws; under the
    proposed one a uniform 5e-4 s grid (on which the arm diverges, docs/performance.md) is refused
    before any simulation, naming the mode and its keys. The 2-link arms keep their estimates
    (the current loops decide there)."""
    over = {"simulation.grid": "uniform", "simulation.dt": 5e-4}
    with pytest.raises(ConfigError, match=r"^simulation\.dt: .*velocity loop of joint 3 .*proposed\.Kd"):
        load_config("configs/circle_3link.toml", over)
    load_config("configs/circle_3link.toml", {**over, "simulation.dt": 2e-4})  # within the limit
    for kind in ("proposed", "standard"):
        assert fastest_mode(load_config("configs/circle_3link.toml", {"controller.kind": kind}))[1] == "velocity loop of joint 3 through its current loop"
        assert fastest_mode(load_config("configs/circle.toml", {"controller.kind": kind}))[1] == "current loop of joint 2"


@pytest.mark.slow
@pytest.mark.parametrize(("path", "kind"), [("configs/circle_3link.toml", "proposed"), ("configs/circle_3link.toml", "standard"),
                                            ("configs/circle.toml", "proposed")])
def test_fastest_mode_estimate_matches_the_linearised_loop(path, kind):
    """config.load.fastest_mode against the eigenvalues of the closed loop's Jacobian at t = 0
    (the field every rollout integrates; the integrals' rows left out: they feed nothing back).
    Along the whole run the largest |lambda| is 1-3% above t = 0's (docs/probes/modes.py). On
    three links the tool link's velocity loop decides (the estimate without it was 0.33x)."""
    from fatjax.sim.loop import N_INTEGRANDS, closed_loop, reference_at

    cfg = load_config(path, {"controller.kind": kind})
    params, static = build(cfg, save_every=0, fitted=False)  # the field only: no pilot runs for a grid
    y0, field, _ = closed_loop(params, static)
    ref0 = reference_at(params, static, 0.0)
    k = y0.shape[0] - N_INTEGRANDS
    jac = jax.jit(jax.jacfwd(lambda y: field(y, ref0, jnp.asarray(False))[0]))(y0)
    fastest = float(np.max(np.abs(np.linalg.eigvals(np.asarray(jac)[:k, :k]))))
    estimate, what = fastest_mode(cfg)
    assert what.startswith("velocity loop of joint 3" if cfg.n_links == 3 else "current loop"), what
    assert 0.8 < estimate / fastest < 1.25, (estimate, fastest)


# ----------------------------------------------------------------------------- scaling
def test_paper_matrix_sizes_and_weight_counts():
    # The paper's printed sizes for n = 2, beta = 11 (Section 5).
    assert [(r, c) for _, r, c in scaling.paper_matrices("standard", 2, 11)] == [(44, 2), (44, 2), (22, 2), (22, 2)]
    assert [(r, c) for _, r, c in scaling.paper_matrices("proposed", 2, 11)] == [(22, 2), (22, 2)]
    for n in (2, 3):
        assert scaling.paper_entries("standard", n, 11) == 2 * n**3 * 11 + 2 * n**2 * 11
        for kind in ("proposed", "standard"):
            cfg = scaling.scenario(n, kind, 0.01)
            params, static = build(cfg, save_every=0)
            ctrl = controller_of(static)
            x0 = plant.initial_state(params.plant, task_start(params.trajectory, n))
            ref0 = scaling.rk4_step(params, static)[2][0][0]  # the Reference at t = 0
            state = ctrl.init(params.controller, ControllerInputs(plant.measure(params.plant, x0), ref0))
            stored = sum(leaf.size for name, leaf in state._asdict().items() if name.startswith("w_"))
            assert stored == ctrl.num_weights


@pytest.mark.slow
def test_controller_flops_grow_with_n_and_standard_costs_more():
    flops = {}
    for n in (2, 3):
        for kind in ("proposed", "standard"):
            params, static = build(scaling.scenario(n, kind, 0.01), save_every=0)
            ctrl = controller_of(static)
            step, y0, stages = scaling.rk4_step(params, static)
            x0 = plant.initial_state(params.plant, task_start(params.trajectory, n))
            inputs = ControllerInputs(plant.measure(params.plant, x0), stages[0][0])
            c0 = ctrl.init(params.controller, inputs)
            flops[n, kind] = scaling._flops(lambda c, s, i, ctrl=ctrl: ctrl.step(c, s, i), params.controller, c0, inputs)
            if (n, kind) == (3, "proposed"):  # the measured step is the rollout's step
                one = rollout(params, _one_step(static))
                np.testing.assert_allclose(jax.jit(step)(y0, stages), one.final_state, rtol=1e-12, atol=1e-12)
    for n in (2, 3):
        assert 0 < flops[n, "proposed"] < flops[n, "standard"], flops
    for kind in ("proposed", "standard"):
        assert flops[3, kind] > flops[2, kind], flops


def _one_step(static):

    return static.truncated(1)


def test_format_table_ratios():
    rows = [
        scaling.Row(2, "proposed", 11, scaling.paper_matrices("proposed", 2, 11), 88, 88, 100.0, 1000.0, 1e-5, 4e-5),
        scaling.Row(2, "standard", 11, scaling.paper_matrices("standard", 2, 11), 264, 132, 150.0, 1500.0, 2e-5, math.nan),
    ]
    text = scaling.format_table(rows)
    assert "| 2 | proposed | 22x2, 22x2 | 88 | 88 | 100 | 1000 | 10.00 | 40.00 |" in text
    assert "| 2 | 3.00 | 1.50 | 1.50 | 1.50 | 2.00 | - |" in text
