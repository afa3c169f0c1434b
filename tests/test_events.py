"""fatjax.sim.events: the wall contacts located by a pilot rollout and the graded grid restarted there
(simulation.events = "contact"): the secant's location, the anchors, the config key, and the error it
removes under the standard controller."""

import numpy as np
import pytest

from fatjax.config.load import CONVERGED_GRID, ConfigError, build, load_config, time_grid
from fatjax.runs.memory import n_steps
from fatjax.sim import events
from fatjax.sim.grid import TimeGrid
from fatjax.sim.rollout import rollout

GRADED = TimeGrid(duration=2.0, dt_max=2.5e-4, dt_min=1e-6, growth=1.05, anchors=(0.0, 0.8, 1.5))


def test_secant_locates_the_crossings_of_a_smooth_penetration():
    """On a sampled smooth penetration (2.5e-4 s samples) the secant finds every sign change, entering
    and leaving alternately, to O(h^2): within 1e-8 s here."""
    t = np.arange(0.0, 2.0, 2.5e-4)
    t0 = 0.30013  # off the samples: a formula returning either neighbouring sample is 1.2e-4 s off
    pen = 0.01 * np.sin(2 * np.pi * (t - t0) / 1.2)  # crossings at t0 + 0.6 k: entering, leaving, entering
    found = events.crossings(t, pen)
    np.testing.assert_allclose(found, [t0, t0 + 0.6, t0 + 1.2], atol=1e-8)
    after = np.interp(found + 1e-6, t, pen)
    assert after[0] > 0 > after[1] and after[2] > 0  # entries and exits alternate
    assert events.crossings(t, -1.0 - t).size == 0  # never touching: none
    assert events.crossings(np.array([0.0, 1.0]), np.array([-1.0, 3.0]))[0] == 0.25


def test_anchors_sit_lead_before_each_crossing_inside_the_run():
    g = events.anchored(GRADED, np.array([0.33, 0.67, 2.5]))
    assert g.anchors == (0.0, 0.33 - events.LEAD, 0.67 - events.LEAD, 0.8, 1.5)
    k = np.arange(g.n_steps)
    t, h = np.asarray(g.times(k)), np.asarray(g.steps(k))
    for c in (0.33, 0.67):  # the step holding the crossing is one of the ramp's first, whatever dt_max
        i = np.searchsorted(t, c, side="right") - 1
        assert t[i] <= c < t[i] + h[i] and h[i] < 2e-6, (c, h[i])
    assert events.anchored(GRADED, np.array([])) == GRADED
    with pytest.raises(ValueError, match="uniform"):
        events.anchored(TimeGrid.uniform(1e-4, 2.0), np.array([0.3]))


def test_events_key_is_checked_at_load_and_bounds_the_budget():
    with pytest.raises(ConfigError, match=r"^simulation\.events: refines a graded grid"):
        load_config("configs/circle.toml", {"simulation.events": "contact", "simulation.dt": 1e-4})
    with pytest.raises(ConfigError, match=r"^simulation\.events"):
        load_config("configs/circle.toml", {"simulation.events": "walls"})
    cfg = load_config("configs/circle.toml", {"simulation.events": "contact"})
    plain = time_grid(cfg, fitted=False)
    # the bound, known before any pilot, holds the most anchors a pilot may add, wherever they fall
    spread = np.linspace(0.05, 1.95, events.MAX_EVENTS) + events.LEAD
    assert n_steps(cfg) >= events.anchored(plain, spread).n_steps > plain.n_steps


def test_a_batch_runs_on_the_contact_grid(monkeypatch):
    """simulate_batch (and so every sweep) takes the anchored grid, as one rollout does (the pilot
    replaced by a fixed answer, the batch by a probe of its static)."""
    import fatjax.runs.batch as batch

    cfg = load_config("configs/circle.toml", {"simulation.events": "contact"})
    want = events.anchored(time_grid(cfg, fitted=False), np.array([0.3]))
    monkeypatch.setattr(events, "contact_fit", lambda params, static: events.ContactFit(want, (0.3,), 1, False))
    seen = []

    def probe(params, static, *a, **k):
        seen.append(static.grid)
        raise RuntimeError("probed")

    monkeypatch.setattr(batch, "batched_metrics", probe)
    with pytest.raises(RuntimeError, match="probed"):
        batch.simulate_batch(cfg, {"payload.mass": [0.0, 1.0]})
    assert seen == [want]


@pytest.mark.slow
def test_contact_anchors_remove_the_standard_laws_step_sensitivity():
    """The standard controller on the payload circle: its mse_current error against a converged run
    is 1.3e-4 at dt_max 2.5e-4 s on the plain grid (docs/performance.md); with the grid restarted at
    the two located contacts it falls below 1e-5 at both dt_max 2.5e-4 and 1.7e-4, for under 3% more
    steps, and the located crossings agree with the converged run's first contact (a step start,
    within one of its steps, 2e-5 s, after the crossing)."""
    over = {"controller.kind": "standard"}
    ref_cfg = load_config("configs/circle_payload.toml", {**over, **CONVERGED_GRID})
    ref_p, ref_s = build(ref_cfg, save_every=0)
    ref = rollout(ref_p, ref_s).metrics
    for dt_max in (2.5e-4, 1.7e-4):
        plain = load_config("configs/circle_payload.toml", {**over, "simulation.dt_max": dt_max})
        cfg = plain.with_values({"simulation.events": "contact"})
        params, static = build(cfg, save_every=0)
        fit = events.contact_fit(*build(cfg, save_every=0, fitted=False))
        assert not fit.diverged and fit.taken == len(fit.crossings) == 2, fit
        assert 0.0 <= float(ref.first_contact_time) - fit.crossings[0] < 2.5e-5  # the converged run's steps there: 2e-5 s
        steps_plain = build(plain, save_every=0)[1].n_steps
        assert steps_plain < static.n_steps < 1.03 * steps_plain
        m = rollout(params, static).metrics
        err = abs(float(m.mse_current) / float(ref.mse_current) - 1.0)
        assert err < 1e-5, (dt_max, err)
    p, s = build(load_config("configs/circle_payload.toml", {**over, "simulation.dt_max": 2.5e-4}), save_every=0)
    err_plain = abs(float(rollout(p, s).metrics.mse_current) / float(ref.mse_current) - 1.0)
    assert err_plain > 5e-5, err_plain  # what the anchors removed (the measurement above would otherwise prove nothing)


@pytest.mark.slow
def test_gradient_on_the_contact_grid_matches_central_differences():
    """The standard controller pressing on the wall (0.5 s: the contact begins at 0.274 s and lasts),
    on the grid restarted at the located contact: jax.grad of mse_task with respect to its gains Lam
    and Kd against central differences (the grid is static: the anchors stay where the pilot put them)."""
    from fdcheck import fd_check

    from fatjax import replace

    cfg = load_config("configs/circle_payload.toml", {"controller.kind": "standard", "simulation.duration": 0.5,
                                                       "payload.t_on": 0.1, "payload.t_off": 0.2, "simulation.events": "contact"})
    params, static = build(cfg, save_every=0)
    fit = events.contact_fit(*build(cfg, save_every=0, fitted=False))
    assert fit.taken == 1 and static.grid.anchors == tuple(sorted((0.0, 0.1, 0.2, fit.crossings[0] - events.LEAD)))
    gains = params.controller.gains

    def loss(x):
        return rollout(replace(params, {f"standard.{k}": v for k, v in x.items()}), static).metrics.mse_task

    fd_check(loss, {"Lam": gains.Lam, "Kd": gains.Kd})
