"""The exponential RK4 schemes (etd4: Krogstad's ETDRK4; lawson4: integrating factor): the current
loop's decay (R + Kc)/L integrated exactly, fourth order, the same in both rollout formulations,
differentiable, and batched like a loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cases import assert_rollouts_agree
from fdcheck import fd_check

from fatjax import build, load_config, replace
from fatjax.physics import plant as plant_mod
from fatjax.sim.integrator import INTEGRATORS, phi
from fatjax.sim.rollout import rollout, rollout_reference


def _scalar_run(name, a, forcing, h, n, y0=1.0):
    """y' = -a y + forcing(t), the decay a integrated exactly; time rides as a second entry."""
    f = lambda y, _: (jnp.stack([-a * y[0] + forcing(y[1]), jnp.ones_like(y[1])]), None)  # noqa: E731
    step = jax.jit(lambda y: INTEGRATORS[name](f, y, (None, None, None), h, (slice(0, 1), jnp.array([a])))[0])
    y = jnp.array([y0, 0.0])
    for _ in range(n):
        y = step(y)
    return float(y[0])


@pytest.mark.parametrize("name", ["etd4", "lawson4"])
def test_pure_decay_is_exact_at_any_step(name):
    # a h = 50: RK4 would be unstable (2.785); the exact part gives e^(-a t) to rounding.
    a, h, n = 5000.0, 1e-2, 3
    got = _scalar_run(name, a, lambda t: 0.0 * t, h, n, y0=2.0)
    np.testing.assert_allclose(got, 2.0 * np.exp(-a * h * n), rtol=1e-12, atol=1e-300)
    got = _scalar_run(name, 40.0, lambda t: 0.0 * t, 1e-2, 5, y0=2.0)
    np.testing.assert_allclose(got, 2.0 * np.exp(-40.0 * 0.05), rtol=1e-13)


def test_etd4_constant_forcing_is_exact():
    # y' = -a y + c: y = c/a + (y0 - c/a) e^(-a t), exact for ETD (phi_1 carries it) at a h = 100.
    a, c, h, n = 1e4, 3.0, 1e-2, 2
    got = _scalar_run("etd4", a, lambda t: c + 0.0 * t, h, n)
    np.testing.assert_allclose(got, c / a + (1.0 - c / a) * np.exp(-a * h * n), rtol=1e-12)


def test_phi_series_meets_closed_forms():
    z = jnp.array([-1e-12, -1e-3, -0.5, -0.999, -1.001, -3.0, -40.0, 0.0, 0.7])
    e, p1, p2, p3 = phi(z)
    zz = np.asarray(z, dtype=np.longdouble)
    ex = np.exp(zz)
    with np.errstate(all="ignore"):
        q1 = np.where(zz == 0, 1, np.expm1(zz) / zz)
        q2 = np.where(zz == 0, 0.5, (ex - 1 - zz) / zz**2)
        q3 = np.where(zz == 0, 1 / 6, (ex - 1 - zz - zz**2 / 2) / zz**3)
    big = np.abs(zz) > 1e-2  # the long-double closed forms cancel below
    for got, want in ((p1, q1), (p2, q2), (p3, q3)):
        np.testing.assert_allclose(np.asarray(got)[big], np.asarray(want, float)[big], rtol=1e-14)
    # small z: the series' first terms, 1/6 + z/24 + z^2/120 + z^3/720
    want3 = [1 / 6 + z / 24 + z**2 / 120 + z**3 / 720 for z in (-1e-12, -1e-3)]
    np.testing.assert_allclose(np.asarray(p3)[:2], want3, rtol=1e-14)
    np.testing.assert_allclose(np.asarray(e), np.exp(np.asarray(z)), rtol=1e-15)
    # derivative at 0 through the double where: d phi_1/dz = 1/2
    assert abs(float(jax.grad(lambda x: phi(x)[1])(0.0)) - 0.5) < 1e-15


def test_etd4_is_fourth_order_on_a_stiff_forced_decay():
    a, w = 50.0, 3.0
    exact = (1.0 + w / (a * a + w * w)) * np.exp(-a) + (a * np.sin(w) - w * np.cos(w)) / (a * a + w * w)
    errs = [abs(_scalar_run("etd4", a, lambda t: jnp.sin(w * t), 1.0 / n, n) - exact) for n in (40, 80, 160)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.8) & (orders < 4.3)), (errs, orders)


def test_zero_voltage_current_decays_as_the_closed_form():
    # The plant alone, u = 0 and no back-emf: L I' = -R I whatever the arm does, so with the
    # stiff entries (the currents, 2n..3n of the plant state) at rate R/L the current is
    # I0 e^(-R t / L) to rounding on 1 ms steps (R/L = 40 1/s) while the arm swings under gravity.
    cfg = load_config("configs/circle.toml", {"motor.back_emf": [0.0, 0.0], "motor.resistance": [1.0, 2.0]})
    params, _ = build(cfg, save_every=0)
    pp = params.plant
    n = 2
    y = jnp.concatenate([jnp.array([0.4, 1.2]), jnp.zeros(2), jnp.array([3.0, -2.0])])

    def field(y, _):
        x = plant_mod.PlantState(y[:n], y[n : 2 * n], y[2 * n :])
        dx, _ = plant_mod.derivative(pp, x, jnp.zeros(n), jnp.asarray(False), plant_mod.measure(pp, x))
        return jnp.concatenate(dx), None

    rate = pp.motor.resistance / pp.motor.inductance
    h, steps = 1e-3, 50
    step = jax.jit(lambda y: INTEGRATORS["etd4"](field, y, (None, None, None), h, (slice(2 * n, 3 * n), rate))[0])
    for _ in range(steps):
        y = step(y)
    want = np.array([3.0, -2.0]) * np.exp(-np.asarray(rate) * h * steps)
    np.testing.assert_allclose(np.asarray(y[2 * n :]), want, rtol=1e-12)
    assert float(jnp.abs(y[0] - 0.4)) > 1e-3  # the arm moved


def _cfg(**over):
    base = {"simulation.duration": 0.2, "simulation.integrator": "etd4", "simulation.save_every": 10}
    return load_config("configs/circle.toml", {**base, **over})


@pytest.mark.slow
@pytest.mark.parametrize("over", [
    {"proposed.Kc": [1000.0, 700.0], "payload.mass": 2.0, "payload.t_on": 0.05, "payload.t_off": 0.12},
    # the standard law under etd4: exhaustive (its fast path equals the straightforward one under rk4 in
    # tests/test_performance_guards.py, and etd4's stages here are the controller-independent part)
    pytest.param({"controller.kind": "standard", "standard.Kc": [1000.0, 1000.0], "simulation.duration": 0.35},
                 marks=[pytest.mark.slow, pytest.mark.exhaustive]),
])
def test_fast_formulation_equals_straightforward_under_etd4(over):
    params, static = build(_cfg(**over), save_every=0)
    fast, ref = rollout(params, static), rollout_reference(params, static)
    assert_rollouts_agree(fast, ref, 1e-12)
    assert not bool(fast.metrics.diverged)


@pytest.mark.slow
def test_large_kc_runs_beyond_the_rk4_limit_with_etd4():
    # Kc = 1000: (R + Kc)/L = 40,040 1/s, RK4 stable only below 7e-5 s; etd4 on 4e-4 s steps stays
    # bounded and its mse_task is that of a fine RK4 run to 1e-4 (the uniform grid does not resolve
    # the initial current transient, which a graded grid does).
    over = {"proposed.Kc": [1000.0, 1000.0], "simulation.grid": "uniform", "simulation.dt": 4e-4}
    params, static = build(_cfg(**over), save_every=0)
    m = rollout(params, static).metrics
    fine = load_config("configs/circle.toml", {"simulation.duration": 0.2, "proposed.Kc": [1000.0, 1000.0], "simulation.dt": 2e-5})
    m_ref = rollout(*build(fine, save_every=0)).metrics
    assert not bool(m.diverged)
    assert abs(float(m.mse_task) / float(m_ref.mse_task) - 1.0) < 1e-4
    with pytest.raises(Exception, match="stability limit"):
        load_config("configs/circle.toml", {**over, "simulation.duration": 0.2})  # rk4 refuses the step


@pytest.mark.slow
def test_closed_loop_converges_at_fourth_order_under_etd4():
    # 0.25 s of the paper's circle at Kc = 1000 (before the wall), payload switch at 0.1 s.
    base = {"simulation.duration": 0.25, "payload.mass": 4.0, "payload.t_on": 0.1, "payload.t_off": 0.2, "proposed.Kc": [1000.0, 1000.0]}

    def mse(lv):
        over = {**base, "simulation.grid": "graded", "simulation.dt_max": 1e-4 / 2**lv, "simulation.dt_min": 4e-6 / 2**lv,
                "simulation.growth": 1.2 ** (0.5**lv)}
        m = rollout(*build(_cfg(**over), save_every=0)).metrics
        return np.array([float(m.mse_task), float(m.mse_current)])

    vals = [mse(lv) for lv in range(4)]
    ref = vals[-1] + (vals[-1] - vals[-2]) / 15.0  # Richardson at order 4
    errs = np.array([np.abs(v - ref) for v in vals[:-1]])
    orders = np.log2(errs[:-1] / errs[1:])
    # Pre-asymptotic at the coarsest pair (measured 3.27 and 3.47), rising toward 4 (3.60, 3.80 at the finest):
    # a lower-order scheme or a wrong coefficient would show about 1 or 2.
    assert np.all(orders > 3.2) and np.all(orders[-1] > 3.5), (errs, orders)


@pytest.mark.slow
def test_gradients_through_etd4_match_finite_differences():
    # Kc, R and L set the exact decay's rate: their derivatives go through the phi functions.
    params, static = build(_cfg(**{"simulation.duration": 0.02, "proposed.Kc": [400.0, 400.0]}), save_every=0)

    def loss(x):
        p = replace(params, {"proposed.Kc": x["Kc"], "motor.inductance": x["L"], "proposed.Kp": x["Kp"]})
        return rollout(p, static).metrics.mse_current

    fd_check(loss, {"Kc": params.controller.gains.Kc, "L": params.plant.motor.inductance, "Kp": params.controller.gains.Kp}, rtol=2e-4)


# rk4's rollout is checked jit against eager and vmap against a loop in tests/test_rollout.py.
@pytest.mark.slow
@pytest.mark.exhaustive
def test_etd4_jit_equals_eager_and_vmap_equals_loop():
    params, static = build(_cfg(**{"simulation.duration": 0.01, "proposed.Kc": [1000.0, 1000.0]}), save_every=0)
    short = static.truncated(1)
    jitted = rollout(params, short)
    with jax.disable_jit():
        eager = rollout(params, short)
    np.testing.assert_allclose(np.asarray(jitted.final_state), np.asarray(eager.final_state), rtol=1e-12, atol=1e-14)
    kcs = jnp.array([[100.0, 100.0], [1000.0, 500.0], [3000.0, 3000.0]])
    batched = jax.vmap(lambda kc: rollout(replace(params, {"proposed.Kc": kc}), static).metrics)(kcs)
    for i in range(3):
        single = rollout(replace(params, {"proposed.Kc": kcs[i]}), static).metrics
        for name in single._fields:
            np.testing.assert_allclose(np.asarray(getattr(batched, name)[i], float), np.asarray(getattr(single, name), float), rtol=1e-10, err_msg=name)
