"""fatjax.sim.tolerance: the graded grid fitted to simulation.tolerance by two pilot rollouts (the
scaled grid family, Richardson's estimate, the choice of scale), its config keys, and the fitted
grids against converged runs (the 3-link arm with no hand-set step)."""

import math

import numpy as np
import pytest

from fatjax.config.load import CONVERGED_GRID, ConfigError, build, grid_fit, load_config, time_grid
from fatjax.runs.memory import n_steps
from fatjax.sim import tolerance
from fatjax.sim.grid import TimeGrid
from fatjax.sim.rollout import rollout

GRADED = TimeGrid(duration=2.0, dt_max=1e-3, dt_min=1e-6, growth=1.05, anchors=(0.0, 0.8, 1.5))
FINE = {**CONVERGED_GRID, "simulation.tolerance": None}


def test_scaled_grid_halves_every_step_at_the_same_time():
    """TimeGrid.scaled(s): the step in force at any time is about s times the original's (exactly s
    times dt_min on every anchor and at most s dt_max in the flat parts), anchors kept."""
    half = GRADED.scaled(0.5)
    assert (half.dt_min, half.dt_max, half.growth, half.anchors) == (5e-7, 5e-4, 1.025, GRADED.anchors)
    assert 1.9 < half.n_steps / GRADED.n_steps < 2.1
    t, h = GRADED.numpy_times()[:-1], np.diff(GRADED.numpy_times())
    th, hh = half.numpy_times()[:-1], np.diff(half.numpy_times())
    # the step in force at each of the original grid's nodes, on the half grid
    at = hh[np.clip(np.searchsorted(th, t, side="right") - 1, 0, len(hh) - 1)]
    ratio = at / h
    assert np.all((ratio > 0.45) & (ratio < 0.55)), (ratio.min(), ratio.max())
    assert hh.max() <= 5e-4 * (1 + 1e-12)
    with pytest.raises(ValueError, match="uniform"):
        TimeGrid.uniform(1e-4, 2.0).scaled(0.5)
    with pytest.raises(ValueError, match="positive"):
        GRADED.scaled(0.0)


def test_richardson_recovers_a_fourth_order_error():
    """m(s) = m* (1 + C s^4): the estimate of the s = 1 run's error is C / (1 + C / 16) ~ C, for
    either metric, and absolute where the finer run's value is 0."""
    for c in (1e-3, -2e-5):
        m1 = {"mse_task": 2.0 * (1 + c), "mse_current": 1.0}
        m2 = {"mse_task": 2.0 * (1 + c / 16), "mse_current": 1.0}
        est = tolerance.richardson(m1, m2, 4)
        assert math.isclose(est, abs(c) / (1 + c / 16), rel_tol=1e-9)
        m1["mse_current"], m2["mse_current"] = 3e-3, 0.0
        assert tolerance.richardson(m1, m2, 4) == pytest.approx(3e-3 / (1 - 1 / 16))
    assert tolerance.richardson({"mse_task": 1.5, "mse_current": 1.0}, {"mse_task": 1.0, "mse_current": 1.0}, 1) == pytest.approx(1.0)
    # a non-finite metric gives no estimate (max() would have dropped the NaN)
    assert math.isnan(tolerance.richardson({"mse_task": float("nan"), "mse_current": 1.0}, {"mse_task": 1.0, "mse_current": 1.0}, 4))


def test_choose_scale():
    p = 4
    assert tolerance.choose_scale(1e-6, 1e-5, p) == 1.0  # already within: the default grid
    s = tolerance.choose_scale(1.6e-4, 1e-5, p)
    assert s == pytest.approx(tolerance.SAFETY * (1e-5 / 1.6e-4) ** 0.25) and tolerance.MIN_SCALE < s < 0.5
    assert tolerance.choose_scale(1.0, 1e-10, p) == tolerance.MIN_SCALE  # never finer than MIN_SCALE
    assert tolerance.choose_scale(float("nan"), 1e-5, p) == tolerance.MIN_SCALE  # a pilot diverged
    with pytest.raises(ValueError, match="simulation.integrator"):
        tolerance.order_of("leapfrog")


@pytest.mark.parametrize(
    "over, message",
    [
        ({"simulation.tolerance": 0.0}, r"^simulation\.tolerance: must be positive"),
        ({"simulation.tolerance": 0.5}, r"^simulation\.tolerance: must lie in \[1e-07, 0\.01\]"),
        ({"simulation.tolerance": 1e-8}, r"^simulation\.tolerance: must lie in"),
        ({"simulation.tolerance": "tight"}, r"^simulation\.tolerance: expected a number"),
        ({"simulation.tolerance": 1e-5, "simulation.dt_max": 1e-4}, r"^simulation\.tolerance: sets dt_max from an error estimate"),
        ({"simulation.tolerance": 1e-5, "simulation.dt": 1e-4}, r"^simulation\.tolerance: fits a graded grid's steps; this grid is uniform"),
    ],
)
def test_bad_tolerance_is_refused_at_load(over, message):
    with pytest.raises(ConfigError, match=message):
        load_config("configs/circle.toml", over)


def test_later_layer_decides_between_tolerance_and_a_step(tmp_path):
    """A step (dt_max, a uniform dt) and a tolerance are two ways of setting the steps: an override,
    an including file or with_values that sets one drops the other from the layer below; a None
    sets nothing."""
    def sim(cfg):
        s = cfg["simulation"]
        return s["grid"], s["dt"], s["dt_max"], s["tolerance"]

    assert sim(load_config("configs/circle_3link.toml", {"simulation.dt_max": 2e-4})) == ("graded", None, 2e-4, None)
    assert sim(load_config("configs/circle_3link.toml", {"simulation.dt": 1e-4})) == ("uniform", 1e-4, None, None)
    assert sim(load_config("configs/circle.toml", {"simulation.dt": 1e-4}).with_values({"simulation.tolerance": 1e-5})) == ("graded", None, None, 1e-5)
    hand = load_config("configs/circle.toml", {"simulation.dt_max": 2e-4})
    assert sim(hand.with_values({"simulation.tolerance": None, "simulation.growth": 1.1})) == ("graded", None, 2e-4, None)
    assert sim(load_config("configs/circle_3link.toml").with_values({"simulation.dt_max": None})) == ("graded", None, None, 5e-5)
    top = tmp_path / "top.toml"
    top.write_text('include = "base.toml"\n[simulation]\ntolerance = 1e-5\n')
    (tmp_path / "base.toml").write_text("[simulation]\ndt_max = 2e-4\n")
    assert sim(load_config(top)) == ("graded", None, None, 1e-5)


def test_budget_bounds_the_fit_before_any_pilot_runs(monkeypatch):
    """fatjax.runs.memory counts the finest grid the fit may choose, without running anything."""
    def boom(*a, **k):
        raise AssertionError("a pilot ran")

    monkeypatch.setattr(tolerance, "fit_grid", boom)
    cfg = load_config("configs/circle_3link.toml")
    bound = n_steps(cfg)
    default = time_grid(cfg, fitted=False)
    assert bound == default.scaled(tolerance.MIN_SCALE).n_steps and bound > 15 * default.n_steps
    build(cfg, fitted=False)  # the field, a budget: no pilot


def _rel_errors(cfg, ref_cfg) -> dict[str, float]:
    m = rollout(*build(cfg, save_every=0)).metrics
    r = rollout(*build(ref_cfg, save_every=0)).metrics
    return {k: abs(float(getattr(m, k)) / float(getattr(r, k)) - 1.0) for k in tolerance.METRICS}


@pytest.mark.slow
def test_fitted_grid_meets_its_tolerance_on_the_payload_circle(monkeypatch):
    """1 s of the paper's circle with a payload window, fitted to 1e-6 (the default grid's estimated
    error is above it): the fit refines, and the measured errors against a converged run are within
    the tolerance; the fit is memoised (asked again, by grid_fit or build, no pilot runs)."""
    over = {"simulation.duration": 1.0, "payload.t_on": 0.4, "payload.t_off": 0.7, "payload.mass": 4.0}
    cfg = load_config("configs/circle_payload.toml", {**over, "simulation.tolerance": 1e-6})
    fit = grid_fit(cfg)
    default = time_grid(cfg, fitted=False)
    assert fit.pilot_error > 1e-6 and fit.scale < 1.0 and fit.met and fit.error <= 1e-6
    assert fit.grid.n_steps > default.n_steps and fit.pilot_steps == (default.n_steps, default.scaled(0.5).n_steps)
    import fatjax.sim.rollout as rollout_mod

    def no_pilot(*a, **k):
        raise AssertionError("a pilot ran again")

    with monkeypatch.context() as mp:
        mp.setattr(rollout_mod, "rollout", no_pilot)
        assert grid_fit(cfg) is fit and build(cfg)[1].grid == fit.grid
    errs = _rel_errors(cfg, cfg.with_values(FINE))
    assert max(errs.values()) <= 1e-6, errs
    assert "estimated error" in fit.describe()


@pytest.mark.slow
def test_three_link_arm_needs_no_hand_set_step():
    """configs/circle_3link.toml sets simulation.tolerance, no dt_max: its fitted grid is within 1e-4
    (the shipped configs' bound, tests/test_grid.py) of a converged run on both metrics, in fewer steps
    than the hand-set dt_max = 1e-4 s it replaces (20,225)."""
    cfg = load_config("configs/circle_3link.toml")
    assert cfg["simulation"]["dt_max"] is None and cfg["simulation"]["tolerance"] is not None
    fit = grid_fit(cfg)
    assert fit.met and fit.grid.n_steps < 20225
    errs = _rel_errors(cfg, cfg.with_values(FINE))
    assert max(errs.values()) < 1e-4, errs
    assert max(errs.values()) <= cfg["simulation"]["tolerance"], errs
