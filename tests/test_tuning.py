"""Gain tuning: objective gradients, descent, bounds, NaN skipping, exact resume, bad configs."""

import math
import subprocess
import sys
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cases import assert_close_to_scale, short_tune
from fdcheck import fd_check

from fatjax.config.load import ConfigError, load_config
from tuning.methods import apply_update, make_optimizer, skipped_steps
from tuning.objective import initial_theta, make_batch_loss
from tuning.spec import parse_tune
from tuning.train import setup, train


@pytest.fixture(scope="module")
def problem():
    return setup(short_tune())


@pytest.mark.slow
def test_objective_gradient_matches_finite_differences_in_both_modes():
    """Reverse mode against central differences, then forward mode (jacfwd) against reverse, then
    gauss_newton's residuals: their squares sum to the loss to rounding, and 2 J^T r (J by forward
    mode, in box coordinates) is the reverse gradient x the box width."""
    from jax.flatten_util import ravel_pytree

    from tuning.methods import Box, normal_equations
    from tuning.objective import make_value_and_grad
    from tuning.train import objective_of

    # voltage_margin 0.8 keeps the effort penalty active, away from its kink at the limit.
    # Forward Euler (TUNE_SHORT): the objective's assembly is under test, not the integrator.
    pb = setup(short_tune(**{"tune.voltage_margin": 0.8, "tune.weight_current": 0.3}))
    loss_fn = make_batch_loss(pb.static, pb.spec)
    theta = initial_theta(pb.params, pb.spec)
    args = (pb.params, pb.train, pb.train_limits)
    rev, rev_loss = fd_check(lambda th: loss_fn(th, *args)[0], theta, rel=1e-4, rtol=1e-4, value=True)
    fwd_spec = parse_tune(short_tune(**{"tune.voltage_margin": 0.8, "tune.weight_current": 0.3, "tune.mode": "forward"}))
    loss, fwd = jax.jit(make_value_and_grad(pb.static, fwd_spec))(theta, *args)
    np.testing.assert_allclose(float(loss), float(rev_loss), rtol=1e-13)
    # Two exact modes, rounding apart: 1e-9 relative per entry, with an absolute floor of 1e-12 of the
    # largest entry for components that cancel to ~1e-6 of it (rounding there is relative to the large terms).
    scale = max(float(np.max(np.abs(np.asarray(v)))) for v in rev.values())
    for k in theta:
        np.testing.assert_allclose(fwd[k], rev[k], rtol=1e-9, atol=1e-12 * scale, err_msg=k)
    obj = objective_of(pb)
    r = obj.residuals(theta, obj.data)
    np.testing.assert_allclose(float(r @ r), float(loss), rtol=1e-12)
    box = Box(dict(pb.spec.bounds), theta)
    cost, g, _ = normal_equations(obj, box)(box.from_theta(theta), obj.data)
    np.testing.assert_allclose(float(cost), float(loss), rtol=1e-12)
    rev_z = np.asarray(ravel_pytree(rev)[0]) * box.width
    np.testing.assert_allclose(2.0 * g, rev_z, rtol=1e-9, atol=1e-12 * float(np.max(np.abs(rev_z))))
    # sqp's parts: loss = smooth + (w_e / B) sum relu(c_i)^2, and their per-scenario Jacobian (reverse
    # mode under "auto", and forward mode) assembles the reverse gradient checked above.
    from tuning.objective import make_batch_parts_jacobian

    rev_flat = np.asarray(ravel_pytree(rev)[0])
    w, n = pb.spec.weight_effort, pb.spec.train_samples
    for sp in (pb.spec, fwd_spec):
        u, jac = (np.asarray(x) for x in jax.jit(make_batch_parts_jacobian(pb.static, sp))(theta, *args))
        hinge = np.maximum(u[1:], 0.0)
        assert np.any(hinge > 0)  # the penalty is active (voltage_margin 0.8): its rows are under test
        np.testing.assert_allclose(u[0] + w / n * float(hinge @ hinge), float(loss), rtol=1e-12)
        assembled = jac[0] + 2.0 * w / n * (jac[1:].T @ hinge)
        np.testing.assert_allclose(assembled, rev_flat, rtol=1e-9, atol=1e-12 * float(np.max(np.abs(rev_flat))), err_msg=sp.mode)
    # sqp's Gauss-Newton matrix (tune.sqp.hessian = "gauss_newton"), from the same forward pass: u and J as
    # above, and A = (1 / B) sum R_i^T R_i of the step-start residuals sqrt(h_k / 2) (h - h_t), sqrt(w_c h_k / 2)
    # (I - I_d), built here again from `rollout`'s recorded trajectory; under forward Euler (one stage at the
    # step start) their squares sum to the smooth part exactly, so the residuals are the loss's own.
    import dataclasses

    from fatjax.runs.batch import replace as replace_scenario
    from fatjax.sim.rollout import rollout
    from tuning.objective import with_gains

    u_g, jac_g, a_g = (np.asarray(x) for x in jax.jit(make_batch_parts_jacobian(pb.static, pb.spec, gauss_newton=True))(theta, *args))
    np.testing.assert_allclose(u_g, u, rtol=1e-12)
    np.testing.assert_allclose(jac_g, jac, rtol=1e-9, atol=1e-12 * float(np.max(np.abs(jac))))
    recorded = dataclasses.replace(pb.static, save_every=1)
    root_w = np.sqrt(0.5 * np.diff(recorded.grid.numpy_times()))[:, None]
    flat, unravel = ravel_pytree(theta)

    def residuals(x, i):
        th = unravel(x)
        scenario = {k: v[i] for k, v in pb.train.items()}
        tr = rollout(replace_scenario(with_gains(pb.params, th, pb.static.controller), scenario), recorded).trajectory
        return jnp.concatenate([(root_w * (tr.h - tr.h_target)).ravel(),
                                (np.sqrt(0.3) * root_w * (tr.current - tr.current_ref)).ravel()])

    rjs = [np.asarray(jax.jacfwd(residuals)(flat, i)) for i in range(n)]
    total = sum(float(r @ r) for r in (residuals(flat, i) for i in range(n))) / n
    want = sum(rj.T @ rj for rj in rjs) / n
    np.testing.assert_allclose(total, u[0], rtol=1e-12)
    np.testing.assert_allclose(a_g, want, rtol=1e-9, atol=1e-12 * float(np.max(np.abs(want))))
    # With candidate peaks (the shipped combination) the candidate rows are picked from the voltage samples
    # alone and A is the same; without the current's weight A is the tracking part alone.
    u_p, jac_p = (np.asarray(x) for x in jax.jit(make_batch_parts_jacobian(pb.static, fwd_spec, peaks=2))(theta, *args))
    u_pg, jac_pg, a_pg = (np.asarray(x) for x in jax.jit(make_batch_parts_jacobian(pb.static, pb.spec, peaks=2, gauss_newton=True))(theta, *args))
    np.testing.assert_allclose(u_pg, u_p, rtol=1e-12)
    np.testing.assert_allclose(jac_pg, jac_p, rtol=1e-9, atol=1e-12 * float(np.max(np.abs(jac_p))))
    np.testing.assert_allclose(a_pg, want, rtol=1e-9, atol=1e-12 * float(np.max(np.abs(want))))
    no_current = dataclasses.replace(pb.spec, weight_current=0.0)
    a_t = np.asarray(jax.jit(make_batch_parts_jacobian(pb.static, no_current, gauss_newton=True))(theta, *args)[2])
    n_task = recorded.n_steps * pb.static.n_links
    want_t = sum(rj[:n_task].T @ rj[:n_task] for rj in rjs) / n
    np.testing.assert_allclose(a_t, want_t, rtol=1e-9, atol=1e-12 * float(np.max(np.abs(want_t))))


@pytest.mark.slow
def test_candidate_peaks_are_the_other_local_maxima_with_rows_matching_central_differences():
    """make_batch_parts_jacobian with peaks = 2 (tune.sqp.peaks): its first 1 + B rows are those of
    peaks = 0; each scenario's candidates are local maxima in time of the step-start samples
    |u_j| / limit - 1, the two highest below its c_i (the largest sample); forward and reverse modes
    agree to 1e-9; a candidate's row is the gradient of its sample, checked by central differences."""
    import dataclasses

    from jax.flatten_util import ravel_pytree

    from fatjax.runs.batch import replace
    from fatjax.sim.rollout import rollout
    from tuning.objective import make_batch_parts_jacobian, with_gains

    pb = setup(short_tune())
    theta = initial_theta(pb.params, pb.spec)
    args = (pb.params, pb.train, pb.train_limits)
    b, k = pb.spec.train_samples, 2
    fwd_spec = parse_tune(short_tune(**{"tune.mode": "forward"}))
    u0, j0 = (np.asarray(x) for x in jax.jit(make_batch_parts_jacobian(pb.static, pb.spec))(theta, *args))
    u, jac = (np.asarray(x) for x in jax.jit(make_batch_parts_jacobian(pb.static, pb.spec, k))(theta, *args))
    uf, jf = (np.asarray(x) for x in jax.jit(make_batch_parts_jacobian(pb.static, fwd_spec, k))(theta, *args))
    assert u.shape == (1 + b + b * k,) and jac.shape == (1 + b + b * k, j0.shape[1])
    np.testing.assert_allclose(u[:1 + b], u0, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(jac[:1 + b], j0, rtol=1e-12, atol=1e-14 * np.abs(j0).max())
    np.testing.assert_allclose(uf, u, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(jf, jac, rtol=1e-9, atol=1e-12 * np.abs(jac).max())

    recorded = dataclasses.replace(pb.static, save_every=1)

    def samples(th, i):
        p = replace(with_gains(pb.params, th, pb.static.controller), {key: v[i] for key, v in pb.train.items()})
        return jnp.abs(rollout(p, recorded).trajectory.voltage) / pb.train_limits[i] - 1.0  # (N, n)

    for i in (0, b - 1):
        v = np.asarray(samples(theta, i))
        assert float(v.max()) == pytest.approx(float(u[1 + i]), abs=1e-15)  # c_i is the largest sample
        is_max = (v >= np.vstack([np.full((1, v.shape[1]), -np.inf), v[:-1]])) & (v >= np.vstack([v[1:], np.full((1, v.shape[1]), -np.inf)]))
        expect = np.sort(v[is_max])[::-1][1:1 + k]  # the highest local maxima after the largest
        cand = u[1 + b + i * k:1 + b + (i + 1) * k]
        np.testing.assert_allclose(cand, expect, rtol=0, atol=1e-15)
        assert np.all(cand <= u[1 + i])
        where = np.unravel_index(int(np.argmin(np.abs(v - cand[0]))), v.shape)
        x0, unravel = ravel_pytree(theta)
        one = jax.jit(lambda x, i=i, where=where, unravel=unravel: samples(unravel(x), i)[where])
        fd = []
        for e in np.eye(x0.size):
            h = 1e-5 * max(abs(float(x0 @ e)), 1.0)
            fd.append((float(one(x0 + h * e)) - float(one(x0 - h * e))) / (2 * h))
        row = jac[1 + b + i * k]
        assert np.abs(row).max() > 0  # the candidate moves with the gains: the check is not vacuous
        np.testing.assert_allclose(row, fd, rtol=1e-5, atol=1e-7 * np.abs(row).max())


@pytest.mark.slow
def test_a_few_steps_lower_the_loss(problem, tmp_path):
    res = train(problem.config, tmp_path, progress=False, problem=problem)
    losses = [r["loss"] for r in res.history if r["step"] > 0]
    assert losses[-1] < losses[0]
    assert res.history[-1]["best_val_loss"] <= res.history[0]["val_loss"]


@pytest.mark.slow
def test_bounds_hold_after_any_step(problem):
    spec = problem.spec
    opt = make_optimizer(spec)
    theta = initial_theta(problem.params, spec)
    state = opt.init(theta)
    huge = {k: jnp.full_like(v, 1e6) for k, v in theta.items()}  # clip_by_global_norm + adam still move
    update = jax.jit(lambda th, g, st: apply_update(opt, spec, th, g, st))
    for sign in (1.0, -1.0) * 20:
        theta, state = update(theta, {k: sign * g for k, g in huge.items()}, state)
        for k, v in theta.items():
            lo, hi = spec.bounds[k]
            assert np.all(np.exp(np.asarray(v)) >= lo * (1 - 1e-12)) and np.all(np.exp(np.asarray(v)) <= hi * (1 + 1e-12)), k


@pytest.mark.slow
def test_nan_gradient_step_is_skipped(problem):
    spec = problem.spec
    opt = make_optimizer(spec)
    theta = initial_theta(problem.params, spec)
    state = opt.init(theta)
    good = {k: jnp.ones_like(v) for k, v in theta.items()}
    theta1, state = apply_update(opt, spec, theta, good, state)
    bad = {**good, "Kp": jnp.array([jnp.nan, 1.0])}
    theta2, state = apply_update(opt, spec, theta1, bad, state)
    assert skipped_steps(state) == 1
    for k in theta:
        np.testing.assert_array_equal(theta2[k], theta1[k])
        assert not np.array_equal(theta1[k], theta[k])  # the good step did move


@pytest.mark.slow
def test_resume_equals_uninterrupted(problem, tmp_path):
    full = train(problem.config, tmp_path / "full", progress=False, problem=problem)
    train(problem.config, tmp_path / "cut", stop_after=2, progress=False, problem=problem)
    resumed = train(problem.config, tmp_path / "cut", resume=True, progress=False, problem=problem)
    for k in full.theta:
        np.testing.assert_array_equal(np.asarray(full.theta[k]), np.asarray(resumed.theta[k]))
        np.testing.assert_array_equal(np.asarray(full.best_theta[k]), np.asarray(resumed.best_theta[k]))
    assert [r["loss"] for r in full.history] == pytest.approx([r["loss"] for r in resumed.history], nan_ok=True, rel=0, abs=0)


BAD = [
    ({"tune.gains": ["Kp", "Kq"]}, "tune.gains: 'Kq' is not a tunable gain"),
    ({"tune.bounds": {"Kp": [5000.0, 100.0]}}, "tune.bounds.Kp: lower bound 5000.0 is not below upper bound 100.0"),
    ({"tune.iterations": 0}, "tune.iterations: must be a positive integer"),
    ({"tune.validation_seed": 0}, "tune.validation_seed: must differ from tune.seed"),
    ({"tune.learnig_rate": 0.1}, "tune.learnig_rate: unknown key; did you mean 'learning_rate'"),
    ({"tune.hinge": "smooth"}, "tune.hinge: "),
    ({"tune.hinge_sharpness": 0.0}, "tune.hinge_sharpness: "),
    ({"tune.hinge_sharpness": float("inf")}, "tune.hinge_sharpness: "),
]


@pytest.mark.parametrize("over, message", BAD, ids=[next(iter(o)) for o, _ in BAD])
def test_bad_tune_config(over, message):
    with pytest.raises(ConfigError) as err:
        parse_tune(load_config("configs/tune_proposed.toml", over))
    assert message in str(err.value)


@pytest.mark.slow
def test_cli_bad_tune_config_exits_2(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "tuning", "configs/tune_proposed.toml", "--out", str(tmp_path), "--set", "tune.iterations=0"],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()]
    assert "tune.iterations: must be a positive integer" in proc.stderr


def test_softplus_hinge_is_smooth_above_relu_and_within_ln2_over_s():
    """tune.hinge = "softplus": softplus(s x) / s lies on or above relu(x) (to rounding), within ln 2 / s of it (the gap
    is largest at the limit, x = 0), with slope 1/2 there (relu's is 0: the kink a start at the
    limit sits on) and a finite gradient everywhere; "relu" is relu."""
    from tuning.objective import hinge

    x = jnp.linspace(-0.5, 0.5, 2001)
    for s in (10.0, 100.0, 1000.0):
        spec = parse_tune(load_config("configs/tune_proposed.toml", {"tune.hinge": "softplus", "tune.hinge_sharpness": s}))
        h = np.asarray(hinge(x, spec))
        gap = h - np.maximum(np.asarray(x), 0.0)
        assert np.all(gap >= -1e-15) and np.max(gap) <= np.log(2.0) / s * (1 + 1e-12)
        np.testing.assert_allclose(gap[1000], np.log(2.0) / s, rtol=1e-12)
        slope = jax.grad(lambda v, sp=spec: hinge(v, sp))
        assert np.all(np.isfinite(np.asarray(jax.vmap(slope)(x))))
        np.testing.assert_allclose(float(slope(0.0)), 0.5, rtol=1e-12)
    relu_spec = parse_tune(load_config("configs/tune_proposed.toml"))
    np.testing.assert_array_equal(np.asarray(hinge(x, relu_spec)), np.maximum(np.asarray(x), 0.0))


def test_held_out_scenarios_are_in_no_config():
    """`fatjax-tune evaluate` judges on scenarios that no shipped tune config samples: it varies the payload
    window, which none does, and its mass and stiffness ranges reach beyond every config's."""
    import glob

    from tuning.evaluate import HELD_OUT

    for path in sorted(glob.glob("configs/tune_*.toml")):
        dist = load_config(path)["tune"]["dist"]
        assert "payload.t_on" not in dist and "payload.t_off" not in dist, path
        for key in ("payload.mass", "wall.stiffness"):
            d = dist[key]
            assert HELD_OUT[key]["high"] > d["high"] or HELD_OUT[key]["low"] < d["low"], (path, key)


@pytest.mark.slow
def test_held_out_counts_only_the_divergences_of_the_tuned_gains():
    """diverged_only_tuned counts the scenarios that diverge with the tuned gains and not with the config's:
    tuned gains that diverge everywhere count every scenario, each listed with its time and values, and
    config gains that diverge where the tuned ones run count none."""
    from tuning.evaluate import HELD_OUT, held_out

    paper = {"Kp": [1200.0, 1200.0], "Kd": [70.0, 70.0], "Kc": [100.0, 100.0], "gamma_xi": 1e-4, "gamma_f": 1e-4}
    wild = dict(paper, Kp=[1e7, 1e7])  # forward Euler on the short run: diverges within milliseconds
    r = held_out(short_tune(), wild, samples=2)
    assert (r["diverged_initial"], r["diverged_tuned"], r["diverged_only_tuned"]) == (0, 2, 2)
    listed = r["diverged_only_tuned_scenarios"]
    assert len(listed) == 2 and all(set(d) == {"divergence_time_s", *HELD_OUT} for d in listed)
    assert all(0.0 < d["divergence_time_s"] < 0.05 for d in listed)
    assert listed[0]["payload.mass"] != listed[1]["payload.mass"]  # each scenario its own values
    fine = r["fine"]  # the finer grid counts its own divergences the same way
    assert (fine["diverged_initial"], fine["diverged_tuned"], fine["diverged_only_tuned"]) == (0, 2, 2)
    assert math.isnan(r["grid_change_tuned"]) and 0.0 < r["grid_change_initial"] < 0.1  # no tuned scenario survives
    flipped = held_out(short_tune(**{"proposed.Kp": [1e7, 1e7], "tune.bounds.Kp": [300.0, 2e7]}), paper, samples=2, fine_scale=None)
    assert (flipped["diverged_initial"], flipped["diverged_tuned"], flipped["diverged_only_tuned"]) == (2, 0, 0)
    assert flipped["diverged_only_tuned_scenarios"] == [] and "fine" not in flipped


@pytest.mark.slow
def test_held_out_ratio_of_the_config_gains_is_one():
    """The held-out judgement is a ratio against the config's gains: those gains score exactly 1 and a
    gain change moves it."""
    from tuning.evaluate import held_out

    cfg = short_tune()
    same = held_out(cfg, {"Kp": [1200.0, 1200.0], "Kd": [70.0, 70.0], "Kc": [100.0, 100.0], "gamma_xi": 1e-4, "gamma_f": 1e-4}, samples=2)
    assert same["mse_task_ratio"] == 1.0 and same["max_peak_voltage_ratio"] == 1.0
    assert same["diverged_only_tuned"] == 0 and same["diverged_only_tuned_scenarios"] == []
    # the check on the finer grid: the same ratio of 1, on 8x the steps, and both sets' mse_task moved alike
    fine = same["fine"]
    assert fine["mse_task_ratio"] == 1.0 and fine["scale"] == 0.125 and fine["steps"] >= 7 * same["steps"]
    assert same["grid_change_tuned"] == same["grid_change_initial"] and 0.0 < same["grid_change_tuned"] < 0.1
    assert "fine" not in held_out(cfg, {"Kp": [1200.0, 1200.0], "Kd": [70.0, 70.0], "Kc": [100.0, 100.0], "gamma_xi": 1e-4,
                                        "gamma_f": 1e-4}, samples=2, fine_scale=None)
    other = held_out(cfg, {"Kp": [2400.0, 1200.0], "Kd": [70.0, 70.0], "Kc": [100.0, 100.0], "gamma_xi": 1e-4, "gamma_f": 1e-4}, samples=2)
    assert other["mse_task_ratio"] != 1.0
    # other gains, other grids: each set's change is its own (a mispaired grid change would be of order one)
    assert 0.0 < other["grid_change_tuned"] < 0.1 and other["grid_change_tuned"] != other["grid_change_initial"]
    assert other["fine"]["mse_task_ratio"] != other["mse_task_ratio"]
    assert other["fine"]["mse_task_ratio"] == pytest.approx(other["mse_task_ratio"], rel=0.1)


def test_report_timing_splits_the_run_into_setup_compiling_iterations_and_the_rest():
    """report.json's timing: the iterations that compiled (over 4x the median iteration: here the first and
    the fifth, as sqp's CMA-ES generation and Jacobian) apart from the others, the parts summing to the
    run's wall time; timing_line prints each."""
    from tuning.report import timing, timing_line
    from tuning.train import TuneResult

    steps = [7.5, 1.0, 1.2, 0.9, 6.0, 1.1]
    history = [{"wall_s": float(x)} for x in np.concatenate([[0.0], np.cumsum(steps)])]
    t = timing(TuneResult(None, {}, {}, history, 0, 30.0, "sqp", setup_s=6.0))
    assert t["compiling_iterations"] == 2 and t["compiling_iterations_s"] == pytest.approx(13.5)
    assert t["other_iterations_s"] == pytest.approx(4.2) and t["other_s"] == pytest.approx(30.0 - 6.0 - sum(steps))
    assert t["setup_s"] + t["compiling_iterations_s"] + t["other_iterations_s"] + t["other_s"] == pytest.approx(t["total_s"])
    line = timing_line(t)
    assert "setup 6 s" in line and "2 compiling iteration(s) 14 s" in line and "30 s" in line


def test_compare_states_each_controllers_voltage_limit_and_when_they_differ():
    """compare.md names the effort limit each controller was tuned under (report.json "voltage_limit",
    from the validation set's limits) and says when the two differ: with voltage_limit = "initial" the
    proposed controller's paper gains allow it 4.6x the standard's voltage."""
    from types import SimpleNamespace

    from tuning.cli import compare_markdown
    from tuning.report import voltage_limits

    spec = SimpleNamespace(voltage_limit="initial", effort="peak", voltage_margin=1.0)
    v_p = voltage_limits(spec, jnp.array([480.0, 479.0, 481.0]))
    assert v_p == {"setting": "initial", "effort": "peak", "margin": 1.0, "mean": 480.0, "min": 479.0, "max": 481.0}
    v_s = voltage_limits(SimpleNamespace(voltage_limit=104.7, effort="peak", voltage_margin=1.0), jnp.full((3,), 104.7))
    stats = {"mean": 1e-3, "p95": 1e-3}
    val = {k: stats for k in ("mse_task", "mse_current", "peak_voltage", "rms_voltage")} | {"diverged": {"count": 0, "of": 3}}

    def report(controller, limit):
        return {"controller": controller, "method": "lbfgsb", "budget": {"method": "lbfgsb"}, "validation": {"initial": val, "tuned": val},
                "mse_task_ratio": 0.5, "max_peak_voltage_ratio": 1.0, "wall_time_s": 10.0, "on_bounds": [], "voltage_limit": limit}

    text = compare_markdown([report("proposed", v_p), report("standard", v_s)])
    assert "- proposed: peak voltage limit 480 V on average over the validation scenarios (479-481 V; its initial gains' own" in text
    assert "- standard: peak voltage limit 104.7 V" in text and "tune.voltage_limit = 104.7" in text
    assert "**the limits differ**: the proposed controller was tuned with 4.58x the standard controller's voltage" in text
    same = compare_markdown([report("proposed", v_s), report("standard", v_s)])
    assert "limits differ" not in same and "- proposed: peak voltage limit 104.7 V" in same
    zero = voltage_limits(SimpleNamespace(voltage_limit="initial", effort="rms", voltage_margin=1.0), jnp.zeros(3))
    assert "a positive limit against 0 V for the standard controller's voltage" in compare_markdown(
        [report("proposed", v_p), report("standard", zero)])
    older = compare_markdown([report("proposed", None), report("standard", None)])  # reports without the field
    assert "voltage limit" not in older


def test_evaluate_writes_evaluate_json_and_prints_the_jobs_time_split(tmp_path, monkeypatch, capsys):
    """evaluate() with the job and the held-out judgement stubbed: evaluate.json is written (it once failed
    on a stale import after the job had run), with the job's own timing from report.json, and the printed
    lines give met / NOT met and the time split."""
    import json

    import tuning.evaluate as ev

    out = tmp_path / "job"
    out.mkdir()
    (out / "best_gains.toml").write_text("[proposed]\nKp = [1200.0, 1200.0]\n")
    timing = {"setup_s": 5.0, "compiling_iterations_s": 4.0, "compiling_iterations": 1, "other_iterations_s": 3.0, "other_s": 1.0, "total_s": 13.0}
    (out / "report.json").write_text(json.dumps({"method": "lbfgsb", "timing": timing}))
    monkeypatch.setattr(ev, "run_shipped_job", lambda *a: 25.0)
    fake = {"samples": 16, "seed": 2019, "mse_task_ratio": 0.05, "max_peak_voltage_ratio": 1.2, "diverged_tuned": 0, "diverged_initial": 0,
            "diverged_only_tuned": 0, "diverged_only_tuned_scenarios": []}
    monkeypatch.setattr(ev, "held_out", lambda cfg, gains: dict(fake, gains=gains))
    r = ev.evaluate({"controller": {"kind": "proposed"}}, "C.toml", out, [])
    progress = capsys.readouterr().err  # what the user sees while the job and the judgement run
    assert "evaluate: running the shipped job" in progress and "the job took 25.0 s; judging its gains on 16 held-out" in progress
    saved = json.loads((out / "evaluate.json").read_text())
    assert saved["job_timing"] == timing and saved["held_out"]["gains"] == {"Kp": [1200.0, 1200.0]} and saved["wall_s"] == 25.0
    text = "\n".join(ev.evaluate_lines(r))
    assert "25.0 s wall" in text and "(target ≤ 20 s: NOT met)" in text and "(target ≤ 0.1: met)" in text
    assert "(target ≤ 1.1: NOT met)" in text and "setup 5 s" in text and "imports and outputs 12 s" in text
    assert "0 with the tuned gains only (target ≤ 0: met)" in text
    # a scenario that diverges with the tuned gains only fails the judgement, named with its time
    bad = dict(fake, diverged_tuned=1, diverged_only_tuned=1,
               diverged_only_tuned_scenarios=[{"divergence_time_s": 0.4945, "payload.mass": 4.3, "wall.stiffness": 28126.0}])
    text = "\n".join(ev.evaluate_lines(dict(r, held_out=bad)))
    assert "diverged 1 tuned, 0 config gains, 1 with the tuned gains only (target ≤ 0: NOT met)" in text
    assert "at t = 0.4945 s: payload.mass = 4.3, wall.stiffness = 28126" in text
    # the finer grid's check, when held_out took it, on lines of its own
    checked = dict(bad, steps=4037, grid_change_tuned=1.1e-3, grid_change_initial=5.3e-4,
                   fine=dict(bad, scale=0.125, steps=32218, mse_task_ratio=0.0612, max_peak_voltage_ratio=1.095, diverged_tuned=2,
                             diverged_only_tuned_scenarios=[{"divergence_time_s": 0.4948, "payload.mass": 4.3}]))
    text = "\n".join(ev.evaluate_lines(dict(r, held_out=checked)))
    assert ("check, no verdict: the same scenarios on a grid 8x finer (32218 steps against 4037): mse_task ratio 0.0612, "
            "largest peak-voltage ratio 1.095, diverged 2 tuned") in text  # the finer grid's figures, not the job grid's
    assert "relative difference of a scenario's mse_task between the grids 1.1e-03 (tuned), 5.3e-04 (config gains)" in text
    assert "on the finer grid, diverged with the tuned gains only, at t = 0.4948 s: payload.mass = 4.3" in text
    skipped = dict(bad, steps=4037, fine=None, fine_skipped="160000000 steps, beyond the limit 2e+07 on steps")
    assert "check on a finer grid skipped: 160000000 steps" in "\n".join(ev.evaluate_lines(dict(r, held_out=skipped)))


@pytest.mark.slow  # two traces of the value-and-gradient (~15 s)
def test_each_gradient_mode_runs_through_its_rollout(problem):
    """Forward mode differentiates the fast formulation (rollout_direct), reverse mode goes through
    rollout's custom_jvp (the straightforward formulation): in the traced programs, not only by name."""
    import dataclasses
    import re

    from fatjax.sim.rollout import rollout, rollout_direct
    from tuning.objective import make_value_and_grad, rollout_for

    theta = initial_theta(problem.params, problem.spec)
    args = (problem.params, problem.train, problem.train_limits)
    programs = {}
    for mode in ("forward", "reverse"):
        spec = dataclasses.replace(problem.spec, mode=mode)
        assert rollout_for(theta, spec) is (rollout_direct if mode == "forward" else rollout)
        text = str(jax.make_jaxpr(make_value_and_grad(problem.static, spec))(theta, *args))
        programs[mode] = set(re.findall(r"name=(\w+)", text))  # the jitted functions the program calls
    assert "_rollout_direct" in programs["forward"] and "_rollout" not in programs["forward"]
    assert "_rollout" in programs["reverse"] and "_rollout_direct" not in programs["reverse"]


_BACKEND_COMPILES: list[tuple[str, str]] = []  # (event, the compiling thread's name)
jax.monitoring.register_event_duration_secs_listener(
    lambda event, duration, **kw: _BACKEND_COMPILES.append((event, threading.current_thread().name))
    if event == "/jax/core/compile/backend_compile_duration" else None
)


@pytest.mark.slow  # the method's programs compiled for a short loss (a shape no other test compiles)
@pytest.mark.parametrize("method", ["lbfgsb", "sqp", "adam"])
def test_setup_compiles_the_methods_programs_beside_the_initial_gains_and_changes_nothing(method):
    """setup(config, warm=method): the method's programs compile in a second thread while the initial
    gains are evaluated, on placeholder limits; the problem is the same as without, and the method's first
    round then compiles nothing (its programs are the run's own: the limits are data). lbfgsb is the
    shipped default, sqp the race's method (CMA-ES generations, then its Jacobian), adam the default warm-up."""
    from tuning.train import problem_method

    cfg = short_tune(**{"simulation.duration": 0.042})
    plain = setup(cfg)  # compiles the forward evaluator of this shape
    before = len(_BACKEND_COMPILES)
    pb = setup(cfg, warm=method)
    assert any(name == "fatjax-compile-ahead" for _, name in _BACKEND_COMPILES[before:])  # compiled in the thread
    for a, b in ((plain.train_limits, pb.train_limits), (plain.val_limits, pb.val_limits), (plain.initial_val_metrics.mse_task, pb.initial_val_metrics.mse_task)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    m = problem_method(pb, method)
    before = len(_BACKEND_COMPILES)
    _, info = m.step(m.init(initial_theta(pb.params, pb.spec)), 0)
    assert _BACKEND_COMPILES[before:] == [] and np.isfinite(info.loss)
    # a warm-up that fails is raised in the caller's thread, not lost in the other
    with pytest.raises(KeyError, match="no-such-method"):
        setup(cfg, warm="no-such-method")


@pytest.mark.slow  # 12-16 s: compiles (docs/testing.md, the nineteenth session's fast-tier row)
def test_the_split_loss_is_the_batch_loss_and_its_gradient():
    """tuning.train.SplitLoss (rolled stages in reverse mode for lbfgsb: fatjax-tune's training): its forward
    gives the batch loss and metrics of jit(batch_loss), its value_and_grad jit(value_and_grad(loss))'s, and
    it is what the training's evaluator (whole sets and chunked ones) and its methods' full-set gradient run."""
    import dataclasses

    from tuning.methods import full_value_and_grad
    from tuning.train import evaluator_of, objective_of, split_loss, uses_split_loss

    pb = setup(short_tune(**{"simulation.duration": 0.03}), warm="lbfgsb", auto_stages="rolled")
    assert pb.static.stages == "rolled" and pb.spec.mode == "reverse" and pb.split
    assert uses_split_loss(pb.static, pb.spec, "lbfgsb") and uses_split_loss(pb.static, pb.spec, "lbfgs")
    assert not uses_split_loss(dataclasses.replace(pb.static, stages="inline"), pb.spec, "lbfgsb")
    assert not uses_split_loss(pb.static, dataclasses.replace(pb.spec, mode="forward"), "lbfgsb")
    assert not uses_split_loss(pb.static, pb.spec, "cmaes")  # no gradient: the forward alone
    assert not uses_split_loss(pb.static, dataclasses.replace(pb.spec, batch=1), "adam")  # minibatches: another shape
    starts = dataclasses.replace(pb.spec, options={**pb.spec.options, "lbfgsb": {**pb.spec.opts("lbfgsb"), "starts": 2}})
    assert not uses_split_loss(pb.static, starts, "lbfgsb")  # K starts: a vmapped program of its own
    assert not setup(short_tune(**{"simulation.duration": 0.03}), auto_stages="rolled").split  # nothing warmed: the race's
    theta = {k: v * 1.1 for k, v in initial_theta(pb.params, pb.spec).items()}  # not the start
    args = (pb.params, pb.train, pb.train_limits)
    batch_loss = make_batch_loss(pb.static, pb.spec)
    loss, (losses, metrics) = jax.jit(batch_loss)(theta, *args)
    value, grad = jax.jit(jax.value_and_grad(lambda th: batch_loss(th, *args)[0]))(theta)
    split = split_loss(pb.static, pb.spec)
    s_loss, _, (s_losses, s_metrics) = split.forward(theta, *args)
    np.testing.assert_allclose(float(s_loss), float(loss), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(s_losses), np.asarray(losses), rtol=1e-12)
    for name in ("mse_task", "peak_voltage", "rms_voltage"):
        np.testing.assert_allclose(np.asarray(getattr(s_metrics, name)), np.asarray(getattr(metrics, name)), rtol=1e-12, err_msg=name)
    obj = objective_of(pb)
    assert full_value_and_grad(obj, pb.spec.mode) == split.value_and_grad  # the methods' full-set gradient
    v2, g2 = full_value_and_grad(obj, pb.spec.mode)(theta, obj.data)
    np.testing.assert_allclose(float(v2), float(value), rtol=1e-13)
    flat = np.concatenate([np.ravel(grad[k]) for k in sorted(grad)])  # components span 13 decades: to the largest's scale
    assert_close_to_scale(np.concatenate([np.ravel(g2[k]) for k in sorted(grad)]), flat, 1e-12, "the gradient")
    evaluate = evaluator_of(pb)
    before = len(_BACKEND_COMPILES)
    e_loss, (e_losses, _) = evaluate(theta, *args)  # the split's forward: compiled already, nothing new
    assert _BACKEND_COMPILES[before:] == [] and float(e_loss) == float(s_loss)
    assert np.array_equal(np.asarray(e_losses), np.asarray(s_losses))
    three = {k: v[np.array([0, 1, 0])] for k, v in pb.train.items()}  # 3 scenarios: two chunks of train_samples = 2, padded
    _, (c_losses, _) = evaluate(theta, pb.params, three, pb.train_limits[np.array([0, 1, 0])])
    np.testing.assert_array_equal(np.asarray(c_losses), np.asarray(s_losses)[[0, 1, 0]])


def test_split_loss_compiles_once_for_two_callers():
    """SplitLoss.compile from two threads at once (setup's second thread and a method's warm-up): one job,
    each program compiled once, and the calls after it compile nothing."""
    from tuning.train import SplitLoss

    def loss(theta, x):
        return jnp.sum(jnp.sin(theta["a"] * x) ** 2), (jnp.cos(x),)

    def forward(theta, x):
        return jax.vjp(lambda th: loss(th, x), theta, has_aux=True)

    split = SplitLoss(jax.jit(forward), jax.jit(lambda pullback, value: pullback(jnp.ones_like(value))[0]))
    theta, x = {"a": jnp.asarray(1.3)}, jnp.linspace(0.0, 1.0, 37)
    before = len(_BACKEND_COMPILES)
    jobs, barrier = [], threading.Barrier(2)

    def call() -> None:
        barrier.wait()  # both callers at once
        jobs.append(split.compile(theta, (x,), wait=False))

    threads = [threading.Thread(target=call) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for job in jobs:
        job.join()
    assert len(jobs) == 2 and jobs[0] is jobs[1]  # SplitLoss's own: one job for both
    assert len(_BACKEND_COMPILES) - before == 2  # the backward and the forward, once each
    before = len(_BACKEND_COMPILES)
    value, grad = split.value_and_grad(theta, (x,))
    assert _BACKEND_COMPILES[before:] == []
    np.testing.assert_allclose(float(grad["a"]), float(jax.grad(lambda th: loss(th, x)[0])(theta)["a"]), rtol=1e-13)



@pytest.mark.slow  # a rolled setup's programs for a short loss
def test_a_rolled_setup_compiles_the_split_loss_beside_the_initial_gains():
    """Under rolled stages (fatjax-tune's training) setup(config, warm="lbfgsb") decides for a SplitLoss,
    compiles its backward in a thread of its own (one job) while the initial gains are evaluated through its
    forward in the main one, calls `idle` meanwhile; lbfgsb's first round then compiles nothing."""
    from tuning.train import problem_method, split_loss

    cfg = short_tune(**{"simulation.duration": 0.036})
    calls = []
    before = len(_BACKEND_COMPILES)
    pb = setup(cfg, warm="lbfgsb", auto_stages="rolled", idle=lambda: calls.append(threading.current_thread().name))
    assert pb.split and calls == ["MainThread"]
    assert len(split_loss(pb.static, pb.spec)._jobs) == 1  # the backward's job, started by the second thread
    threads = {name for _, name in _BACKEND_COMPILES[before:]}
    assert threads == {"MainThread", "fatjax-compile-ahead"}  # the forward here; the backward in the job (a thread of that name)
    m = problem_method(pb)
    before = len(_BACKEND_COMPILES)
    _, info = m.step(m.init(initial_theta(pb.params, pb.spec)), 0)
    assert _BACKEND_COMPILES[before:] == [] and np.isfinite(info.loss)


@pytest.mark.slow  # a short tuning run (its programs may be cached by the tests before)
def test_train_says_what_its_setup_is_doing(tmp_path, capsys):
    """The setup (sampling, the initial gains, the compilations: ~20 s of a cold job) is announced and timed on
    stderr before the progress bar starts, so a cold job's terminal is never silent."""
    train(short_tune(**{"tune.iterations": 1}), tmp_path / "o", progress=True)
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("tuning (lbfgsb): sampling the scenarios, evaluating the initial gains and compiling")
    assert err[1].startswith("tuning (lbfgsb): set up in ") and err[1].endswith(" s")
