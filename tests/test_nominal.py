"""The nominal computed-torque impedance controller (fatjax/controllers/nominal.py)."""

import jax.numpy as jnp
import numpy as np
import pytest
from fdcheck import fd_check

from fatjax import build, load_config, replace, rollout
from fatjax.controllers import ControllerInputs
from fatjax.physics import plant as plant_mod
from fatjax.physics.plant import PlantState
from fatjax.sim.rollout import controller_of, reference_at


def _case(**over):
    return build(load_config("configs/circle.toml", {"controller.kind": "nominal", **over}), save_every=0)


def test_exact_model_makes_the_task_acceleration_the_command():
    """With the nominal model equal to the plant and the currents at I_d, the arm's task
    acceleration is exactly a = h_t'' + Kd (h_t' - h') + Kp (h_t - h), at any state, in contact
    or not (the law cancels M, c, g and the measured wall force)."""
    params, static = _case()
    ctrl = controller_of(static)
    pp, cp = params.plant, params.controller
    rng = np.random.default_rng(0)
    x0 = plant_mod.initial_state(pp, params.trajectory.start)
    for _ in range(5):
        q = x0.q + jnp.asarray(rng.normal(scale=0.2, size=2))
        qd = jnp.asarray(rng.normal(size=2))
        ref = reference_at(params, static, float(rng.uniform(0, 2)))
        meas0 = plant_mod.measure(pp, PlantState(q, qd, jnp.zeros(2)))
        s = ctrl.init(cp, ControllerInputs(meas0, ref))
        s = s._replace(ht=s.ht + jnp.asarray(rng.normal(scale=0.01, size=2)), ht_dot=jnp.asarray(rng.normal(size=2)))
        _, out = ctrl.step(cp, s, ControllerInputs(meas0, ref))  # I_d does not depend on the measured current
        x = PlantState(q, qd, out.current_ref)
        meas = plant_mod.measure(pp, x)
        s_dot, out = ctrl.step(cp, s, ControllerInputs(meas, ref))
        _, hdd = plant_mod.derivative(pp, x, out.voltage, jnp.asarray(False), meas)
        g = cp.gains
        a = s_dot.ht_dot + g.Kd * (s.ht_dot - meas.hd) + g.Kp * (s.ht - meas.h)
        np.testing.assert_allclose(hdd, a, rtol=1e-10, atol=1e-9)
        # and the P current loop: u = R I_d + Kb q' at I = I_d (the feedforward of eq 2 without L I_d')
        np.testing.assert_allclose(out.voltage, pp.motor.resistance * x.current + pp.motor.back_emf * qd, rtol=1e-12)


def test_model_is_the_nominal_plant_and_a_batch_leaves_it():
    """The controller's model is the config's [robot] and [motor]; perturbing the true plant
    (fatjax.replace, as a batch does) leaves the model at its nominal value."""
    params, _ = _case()
    p2 = replace(params, {"robot.link_masses": [0.7, 0.9], "motor.resistance": [1.3, 1.3]})
    np.testing.assert_array_equal(p2.controller.gains.arm.link_masses, [0.5, 0.5])
    np.testing.assert_array_equal(p2.controller.gains.motor.resistance, [1.0, 1.0])
    np.testing.assert_array_equal(p2.plant.arm.link_masses, [0.7, 0.9])


@pytest.mark.slow
def test_payload_the_model_does_not_know_costs_tracking():
    """The nominal controller does not know the payload: carrying 4 kg raises its mse_task
    (the FAT controllers estimate it instead)."""
    params, static = _case(**{"payload.mass": 4.0})
    loaded = rollout(params, static).metrics
    free = rollout(replace(params, {"payload.mass": 0.0}), static).metrics
    assert not loaded.diverged and not free.diverged
    assert float(loaded.mse_task) > 2.0 * float(free.mse_task)


@pytest.mark.slow
def test_gain_gradients_match_central_differences(short_cfg):
    # Forward Euler: the law's derivatives are under test, not the integrator (a quarter of the compile).
    params, static = build(short_cfg(**{"controller.kind": "nominal", "simulation.integrator": "euler"}), save_every=0)

    def loss(x):
        return rollout(replace(params, {f"nominal.{k}": v for k, v in x.items()}), static).metrics.mse_task

    g = params.controller.gains
    fd_check(loss, {"Kp": g.Kp, "Kd": g.Kd, "Kc": g.Kc})
