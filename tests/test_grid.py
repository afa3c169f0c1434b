"""fatjax.sim.grid: the static time grid, its closed forms, RK4's order on it, and the accuracy of
the shipped configs' default grids against a converged run."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cases import passive_arm

from fatjax.config.load import CONVERGED_GRID, ConfigError, build, load_config
from fatjax.sim.grid import TimeGrid
from fatjax.sim.integrator import rk4
from fatjax.sim.rollout import rollout

GRADED = TimeGrid(duration=2.0, dt_max=1e-3, dt_min=1e-6, growth=1.05, anchors=(0.0, 0.8, 1.5))
# A converged run: 40x finer in the flat parts, 10x finer at the anchors, half the growth rate.
FINE = CONVERGED_GRID


def test_uniform_grid_is_k_dt():
    g = TimeGrid.uniform(1e-4, 2.0)
    k = np.arange(g.n_steps + 1)
    assert g.n_steps == 20000 and g.is_uniform
    np.testing.assert_array_equal(np.asarray(g.times(k)), k * 1e-4)
    np.testing.assert_array_equal(np.asarray(g.steps(k[:-1])), np.full(20000, 1e-4))


def test_graded_grid_closed_forms():
    g = GRADED
    k = np.arange(g.n_steps + 1)
    t, h = np.asarray(g.times(k)), np.asarray(g.steps(k[:-1]))
    assert t[0] == 0.0 and abs(t[-1] - 2.0) < 1e-14
    np.testing.assert_allclose(np.diff(t), h, rtol=0, atol=1e-15)  # h_k = t_(k+1) - t_k
    np.testing.assert_allclose(t, g.numpy_times(), rtol=0, atol=1e-15)
    assert np.all(h > 0) and h.max() <= 1e-3 * (1 + 1e-12)
    for a in (0.0, 0.8, 1.5):  # a node on every anchor, followed by the smallest step
        i = int(np.argmin(np.abs(t - a)))
        assert abs(t[i] - a) < 1e-14 and abs(h[i] - 1e-6) < 1e-18
    # Consecutive steps grow by at most the growth factor.
    assert np.max(h[1:] / h[:-1]) <= 1.05 * (1 + 1e-9)
    # A tenth of the uniform grid's steps.
    assert g.n_steps < 2500


def test_truncated_grid_keeps_its_first_steps():
    g = GRADED.truncated(100)
    assert g.n_steps == 100
    np.testing.assert_allclose(np.asarray(g.times(np.arange(101))), GRADED.numpy_times()[:101], atol=1e-18)
    assert abs(g.end_time - GRADED.numpy_times()[100]) < 1e-18


def _integrate_on(g: TimeGrid) -> jax.Array:
    f = passive_arm()
    y0 = jnp.array([0.3, 0.5, 0.0, 0.0])
    h = g.steps(jnp.arange(g.n_steps))
    return jax.lax.scan(lambda y, hk: (rk4(f, y, (None, None, None), hk)[0], None), y0, h)[0]


@pytest.mark.slow
def test_rk4_is_fourth_order_on_a_graded_grid():
    # Halving every step of the schedule (dt_min, dt_max halved, growth square-rooted, so the
    # steps double in number) must cut the error 16-fold.
    def grid(level: int) -> TimeGrid:
        return TimeGrid(duration=0.5, dt_max=0.02 / 2**level, dt_min=2e-3 / 2**level, growth=1.5 ** (0.5**level), anchors=(0.0, 0.2))

    ref = _integrate_on(TimeGrid.uniform(1e-4, 0.5))
    errs = [float(jnp.linalg.norm(_integrate_on(grid(lv)) - ref)) for lv in range(4)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.6) & (orders < 4.5)), (errs, orders)


def _metrics(path: str, over: dict) -> dict[str, float]:
    params, static = build(load_config(path, over), save_every=0)
    m = rollout(params, static).metrics
    return {k: float(getattr(m, k)) for k in ("mse_task", "mse_current", "diverged")}


@pytest.mark.slow
def test_closed_loop_converges_at_fourth_order_on_graded_grids():
    # 0.25 s of the paper's circle (before the wall) with a payload switch at 0.1 s.
    base = {"simulation.duration": 0.25, "payload.mass": 4.0, "payload.t_on": 0.1, "payload.t_off": 0.2}
    ref = _metrics("configs/circle.toml", {**base, **FINE})

    def level(lv: int) -> dict:
        return {**base, "simulation.grid": "graded", "simulation.dt_max": 8e-4 / 2**lv, "simulation.dt_min": 8e-6 / 2**lv,
                "simulation.growth": 1.2 ** (0.5**lv)}

    errs = [abs(_metrics("configs/circle.toml", level(lv))["mse_current"] - ref["mse_current"]) for lv in range(3)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 3.3), (errs, orders)


# The shipped configs at their defaults, with the controllers `fatjax reproduce` runs on them.
# circle.toml and square.toml are their _payload twins without the payload, on the same grids;
# `fatjax bench` prints every (config, registered controller) row, the suite keeps these six for its time.
# Four of the six are exhaustive (--exhaustive; `fatjax bench` prints every row): the standard law on
# both tasks (its fast path is checked against the straightforward one in tests/test_performance_guards.py),
# the nominal one (tests/test_nominal.py) and the 3-link arm (below); the full run keeps the proposed law
# on the two 2-link tasks.
SHIPPED = [
    ("configs/circle_payload.toml", "proposed"),
    pytest.param("configs/circle_payload.toml", "standard", marks=pytest.mark.exhaustive),
    ("configs/square_payload.toml", "proposed"),
    pytest.param("configs/square_payload.toml", "standard", marks=pytest.mark.exhaustive),
    # The 3-link arm's grid is fitted to its simulation.tolerance (finer than REFERENCE at the anchors):
    # tests/test_tolerance.py holds it against the converged grid in the full run; `fatjax bench` prints it.
    pytest.param("configs/circle_3link.toml", "proposed", marks=pytest.mark.exhaustive),
    pytest.param("configs/circle_payload.toml", "nominal", marks=pytest.mark.exhaustive),
]


# Converged enough for a 1e-4 bound and cheaper than FINE (dt_max 1e-4: a 2.5x finer flat part than the
# defaults, about 40x smaller errors at fourth order): graded dt_max 2.5e-4 is already
# within 1e-6 on the circle (`fatjax convergence configs/circle_payload.toml`).
REFERENCE = {"simulation.grid": "graded", "simulation.dt_max": 1e-4, "simulation.growth": 1.03, "simulation.dt_min": 3e-7}


@pytest.mark.slow
@pytest.mark.parametrize("path,kind", SHIPPED)
def test_default_grid_is_within_1e4_of_a_converged_run(path, kind):
    default = _metrics(path, {"controller.kind": kind})
    ref = _metrics(path, {"controller.kind": kind, **REFERENCE})
    assert not default["diverged"] and not ref["diverged"]
    for key in ("mse_task", "mse_current"):
        rel = abs(default[key] / ref[key] - 1.0)
        assert rel < 1e-4, (key, rel)


@pytest.mark.slow
def test_payload_carried_by_the_steps_inside_the_window():
    # Forward Euler: the payload flag's steps are under test, not the integrator (the graded grid stays).
    cfg = load_config("configs/circle_payload.toml", {"simulation.duration": 1.0, "simulation.save_every": 1, "simulation.integrator": "euler"})
    params, static = build(cfg)
    tr = rollout(params, static).trajectory
    t, on = np.asarray(tr.t), np.asarray(tr.payload_on)
    h = np.asarray(static.grid.steps(np.arange(static.n_steps)))
    mid = t + 0.5 * h
    np.testing.assert_array_equal(on, (mid >= 0.8) & (mid < 1.5))
    i = int(np.argmin(np.abs(t - 0.8)))
    assert abs(t[i] - 0.8) < 1e-14 and on[i] and not on[i - 1]  # the switch falls on a node


@pytest.mark.slow
def test_save_every_that_does_not_divide_the_steps_records_whole_blocks():
    # Forward Euler: the recording's blocks are under test, not the integrator (the graded grid stays).
    cfg = load_config("configs/circle.toml", {"simulation.duration": 0.05, "simulation.save_every": 7, "simulation.integrator": "euler"})
    params, static = build(cfg)
    res = rollout(params, static)
    assert res.trajectory.t.shape == (static.n_steps // 7,)
    full = rollout(params, static.__class__(**{**static.__dict__, "save_every": 0}))
    # The unrecorded remainder still runs: the final state is the same as without recording.
    np.testing.assert_allclose(np.asarray(res.final_state), np.asarray(full.final_state), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize(
    "over,message",
    [
        ({"simulation.grid": "graded", "simulation.dt": 1e-4}, "simulation.dt: sets a uniform step"),
        ({"simulation.growth": 1.0}, "simulation.growth: must lie in (1, 2]"),
        ({"simulation.growth": 3.0}, "simulation.growth: must lie in (1, 2]"),
        ({"simulation.dt_min": 2e-3, "simulation.dt_max": 1e-3}, "simulation.dt_min: 0.002 exceeds simulation.dt_max"),
        ({"simulation.dt_max": 5e-3}, "simulation.dt_max: 0.005 s is beyond the rk4 stability limit"),
        ({"simulation.dt_max": -1e-3}, "simulation.dt_max: must be positive"),
        ({"simulation.grid": "adaptive"}, "simulation.grid: 'adaptive' is not one of graded, uniform"),
    ],
)
def test_bad_grid_keys(over, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)").replace(".", r"\.")):
        load_config("configs/circle.toml", over)


def test_dt_alone_means_a_uniform_grid():
    cfg = load_config("configs/circle.toml", {"simulation.dt": 2e-4})  # the file says grid = "graded"
    assert cfg["simulation"]["grid"] == "uniform"
    assert build(cfg)[1].grid == TimeGrid.uniform(2e-4, 2.0)
    back = cfg.with_values({"simulation.grid": "graded"})
    assert back["simulation"]["dt"] is None and not build(back)[1].grid.is_uniform
    assert load_config(None)["simulation"]["grid"] == "graded"
