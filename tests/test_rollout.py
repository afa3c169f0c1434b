import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fatjax import build, replace, rollout
from fatjax.controllers import registry


def _metrics_close(a, b, rtol):
    for name in a._fields:
        np.testing.assert_allclose(np.asarray(getattr(a, name), float), np.asarray(getattr(b, name), float), rtol=rtol, err_msg=name)


# The other registered controllers: exhaustive (a second instance of the property; each runs the
# same rollout code, and the fast-against-straightforward guards cover their laws).
@pytest.mark.slow
@pytest.mark.parametrize("kind", [k if k == "proposed" else pytest.param(k, marks=pytest.mark.exhaustive) for k in registry.names()])
def test_jit_equals_eager(short_cfg, kind):
    # A few graded steps (eager mode runs every op of every step one at a time).
    cfg = short_cfg(**{"simulation.duration": 0.002, "simulation.dt_min": 5e-5, "simulation.growth": 1.5, "simulation.dt_max": 4e-4})
    params, static = build(cfg.with_values({"controller.kind": kind}), save_every=0)
    static = static.truncated(2)  # two steps carry the check; eager dispatches every op one by one
    jitted = rollout(params, static)
    with jax.disable_jit():
        eager = rollout(params, static)  # the jitted function, run op by op
    _metrics_close(jitted.metrics, eager.metrics, 1e-12)
    np.testing.assert_allclose(jitted.final_state, eager.final_state, rtol=1e-12, atol=1e-14)


def test_second_call_does_not_recompile(short_cfg):
    params, static = build(short_cfg(), save_every=0)
    rollout(params, static)
    size = rollout._cache_size()
    params2 = replace(params, {"proposed.Kp": params.controller.gains.Kp * 1.1})
    out = rollout(params2, static)
    jax.block_until_ready(out)
    assert rollout._cache_size() == size


@pytest.mark.slow
def test_recording_does_not_change_the_result(short_cfg):
    # Forward Euler: the recording (one scan for every tableau) is under test, not the integrator.
    params, static = build(short_cfg(**{"simulation.integrator": "euler"}), save_every=0)
    quiet = rollout(params, static)
    rec = rollout(params, static.__class__(**{**static.__dict__, "save_every": 10}))
    _metrics_close(quiet.metrics, rec.metrics, 1e-13)
    assert rec.trajectory.t.shape == (static.n_steps // 10,)
    # Sample j is the state at the start of step 10 j, on whatever grid the config has.
    np.testing.assert_allclose(np.asarray(rec.trajectory.t), np.asarray(static.grid.times(10 * np.arange(static.n_steps // 10))), rtol=0, atol=1e-15)


@pytest.mark.slow
def test_divergence_is_flagged_without_nan(short_cfg):
    # Forward Euler: the same divergence guard as RK4 (one rollout code path), a quarter of the
    # reverse-mode compile of the gradient below.
    params, static = build(short_cfg(**{"simulation.duration": 0.05, "simulation.integrator": "euler"}), save_every=10)
    # A negative current-loop gain makes (Kc + R)/L < 0: the currents grow at ~ 2e4 1/s.
    bad = replace(params, {"proposed.Kc": [-600.0, -600.0]})
    res = rollout(bad, static)
    m = res.metrics
    assert bool(m.diverged)
    assert 0.0 < float(m.divergence_time) < 0.05
    for name in m._fields:
        if name not in ("first_contact_time", "divergence_time"):
            assert np.isfinite(float(getattr(m, name))), name
    assert np.all(np.isfinite(res.final_state))
    assert all(np.all(np.isfinite(np.asarray(v))) for v in res.trajectory)
    # and the gradient through a diverged rollout is finite too (double where)
    g = jax.grad(lambda kc: rollout(replace(bad, {"proposed.Kc": kc}), static).metrics.mse_task)(bad.controller.gains.Kc)
    assert np.all(np.isfinite(g))


def test_healthy_rollout_is_not_flagged(short_cfg):
    params, static = build(short_cfg(), save_every=0)
    m = rollout(params, static).metrics
    assert not bool(m.diverged)
    assert np.isinf(float(m.divergence_time))


@pytest.mark.slow
def test_vmap_equals_loop(short_cfg):
    params, static = build(short_cfg(), save_every=0)
    kps = jnp.array([[900.0, 900.0], [1200.0, 1200.0], [1500.0, 1400.0]])
    masses = jnp.array([0.0, 2.0, 4.0])

    def with_(p, kp, mass):
        return replace(p, {"proposed.Kp": kp, "payload.mass": mass, "payload.t_on": 0.05, "payload.t_off": 0.15})

    batched = jax.vmap(lambda kp, m: rollout(with_(params, kp, m), static).metrics)(kps, masses)
    for i in range(3):
        single = rollout(with_(params, kps[i], masses[i]), static).metrics
        for name in single._fields:
            np.testing.assert_allclose(np.asarray(getattr(batched, name)[i], float), np.asarray(getattr(single, name), float), rtol=1e-10, err_msg=name)


@pytest.mark.parametrize("integrator", ["euler", pytest.param("rk4", marks=pytest.mark.slow), pytest.param("etd4", marks=pytest.mark.slow)])
def test_stage_residuals_square_to_the_integrals(short_cfg, integrator):
    """sum r^2 = mse_task (+ w_c mse_current): each integral is the step's own quadrature of the stage
    errors, so the residuals reproduce it to rounding; a diverged run's rows are zero from its divergence
    on, as its integrals freeze."""
    import functools

    from fatjax.sim.integrator import TABLEAUS
    from fatjax.sim.reference import stage_residuals

    params, static = build(short_cfg(**{"simulation.duration": 0.05, "simulation.integrator": integrator}), save_every=0)
    n_stages, n = len(TABLEAUS[integrator].b), static.n_links
    with_current = jax.jit(stage_residuals, static_argnums=1)
    task_only = jax.jit(functools.partial(stage_residuals, weight_current=0.0), static_argnums=1)
    cases = [params]
    if integrator == "euler":  # the divergence guard is one code path for every tableau
        cases.append(replace(params, {"proposed.Kc": [-600.0, -600.0]}))
    for p in cases:
        m = rollout(p, static).metrics
        r, res = with_current(p, static, 0.7)
        assert r.shape == (static.n_steps, 2 * n_stages * n)
        np.testing.assert_allclose(float(jnp.sum(r**2)), float(m.mse_task + 0.7 * m.mse_current), rtol=1e-12)
        r0, _ = task_only(p, static)
        assert r0.shape == (static.n_steps, n_stages * n)
        np.testing.assert_allclose(float(jnp.sum(r0**2)), float(m.mse_task), rtol=1e-12)
        assert bool(res.metrics.diverged) == bool(m.diverged)
        if bool(m.diverged):
            k = int(np.searchsorted(np.asarray(static.grid.times(np.arange(static.n_steps))), float(m.divergence_time)))
            assert np.all(np.asarray(r)[k:] == 0.0) and np.any(np.asarray(r)[: k] != 0.0)


@pytest.mark.slow
def test_rollout_direct_equals_rollout_and_its_forward_mode_agrees(short_cfg):
    # rollout_direct differentiates the fast formulation itself, rollout the straightforward one (a
    # custom_jvp): the same values to the bit, and two independent routes to the same tangent, through
    # the wall contact (0.335 s) and a payload window.
    from fatjax.sim.rollout import rollout_direct

    cfg = short_cfg(**{"simulation.duration": 0.4, "payload.mass": 2.0, "payload.t_on": 0.1, "payload.t_off": 0.25})
    params, static = build(cfg, save_every=0)
    a, b = rollout(params, static), rollout_direct(params, static)
    for name in a.metrics._fields:
        np.testing.assert_array_equal(np.asarray(getattr(a.metrics, name)), np.asarray(getattr(b.metrics, name)), err_msg=name)
    assert float(b.metrics.peak_force) > 0.0  # the run reaches its wall

    def metrics_of(run, kp, kc):
        m = run(replace(params, {"proposed.Kp": kp, "proposed.Kc": kc}), static).metrics
        return jnp.stack([m.mse_task, m.mse_current, m.peak_voltage, m.energy])

    g = params.controller.gains
    tangent = (jnp.array([1.0, -0.5]), jnp.array([0.3, 1.0]))
    _, t_ref = jax.jvp(lambda kp, kc: metrics_of(rollout, kp, kc), (g.Kp, g.Kc), tangent)
    _, t_dir = jax.jvp(lambda kp, kc: metrics_of(rollout_direct, kp, kc), (g.Kp, g.Kc), tangent)
    np.testing.assert_allclose(np.asarray(t_dir), np.asarray(t_ref), rtol=1e-9)
    assert np.all(np.abs(np.asarray(t_ref)) > 0.0)  # every metric moves with the gains


def test_a_start_out_of_reach_is_flagged_diverged_at_t0_not_clamped(short_cfg):
    """A `trajectory.start` replaced out of the arm's reach: initial_state clamps it onto the workspace's
    edge, so the run is flagged diverged at t = 0 (its numbers never reported as a run's), in both
    formulations and per scenario under vmap; a reachable start is untouched."""
    from fatjax.sim.rollout import rollout_reference

    params, static = build(short_cfg(**{"simulation.duration": 0.02}), save_every=0)
    far = replace(params, {"trajectory.start": jnp.array([5.0, 5.0])})
    for run in (rollout, rollout_reference):
        m = run(far, static).metrics
        assert bool(m.diverged) and float(m.divergence_time) == 0.0
        assert all(np.isfinite(float(getattr(m, k))) for k in ("mse_task", "mse_current", "peak_voltage", "rms_voltage"))
        assert not bool(run(params, static).metrics.diverged)
    starts = jnp.array([params.trajectory.start, [5.0, 5.0], params.trajectory.start])
    batch = jax.vmap(lambda s: rollout(replace(params, {"trajectory.start": s}), static).metrics)(starts)
    assert batch.diverged.tolist() == [False, True, False]
    assert batch.divergence_time.tolist()[1] == 0.0
