"""Performance regression guards that are not timings: one trace for repeated calls of
the same shapes, and the optimised rollout equal to the straightforward one to 1e-12."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cases import assert_close_to_scale, assert_rollouts_agree

from fatjax import build, load_config, replace
from fatjax.sim.rollout import rollout, rollout_reference

R = sys.modules["fatjax.sim.rollout"]  # the module (fatjax.sim.rollout is also the function's name)

CASES = {
    # reading B, payload window, sigma-modification, another wall: the wall is reached
    "proposed-exact": {
        "proposed.reference": "exact", "proposed.sigma_xi": 0.3, "proposed.sigma_f": 0.05,
        "proposed.Kp": [900.0, 1400.0], "payload.mass": 2.5, "payload.t_on": 0.12, "payload.t_off": 0.31,
        "wall.position": 0.9, "wall.stiffness": 8000.0,
    },
    # the standard law, recorded every 20 steps (the recording path of the scan)
    "standard-recorded": {
        "controller.kind": "standard", "standard.sigma": 0.02, "standard.Lam": [12.0, 8.0],
        "payload.mass": 3.0, "payload.t_on": 0.2, "payload.t_off": 0.3, "wall.position": 0.88,
    },
    # an adaptation rate of 1e300 (gamma_f = 1e-300, set below past the config's checks):
    # weights and currents blow up in the first steps; both paths must flag the same step
    "proposed-weights-overflow": {"simulation.duration": 0.01},
}


# Full run only: each case compiles both formulations (the fast tier keeps the trace-count guard).
@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_optimised_rollout_equals_straightforward(case):
    over = {"simulation.duration": 0.3, **CASES[case]}
    params, static = build(load_config("configs/circle.toml", over), save_every=20 if case == "standard-recorded" else 0)
    if case == "proposed-weights-overflow":
        params = replace(params, {"proposed.gamma_f": 1e-300})
    fast, ref = rollout(params, static), rollout_reference(params, static)
    assert_rollouts_agree(fast, ref, 1e-12)
    if static.save_every:
        for name in fast.trajectory._fields:
            assert_close_to_scale(getattr(fast.trajectory, name), getattr(ref.trajectory, name), 1e-12, name)
    if case == "proposed-weights-overflow":
        assert bool(fast.metrics.diverged) and 0.0 <= float(fast.metrics.divergence_time) < 0.01
        assert np.all(np.isfinite(np.asarray(fast.final_state)))
    else:
        assert float(fast.metrics.peak_force) > 0  # the case reaches its wall
        assert not bool(fast.metrics.diverged)


def test_rollout_traces_once_per_shape(monkeypatch, short_cfg):
    traces = []
    real = R._rollout_fast

    def counted(params, static):
        traces.append(static)
        return real(params, static)

    monkeypatch.setattr(R, "_rollout_fast", counted)
    params, static = build(short_cfg(**{"simulation.duration": 0.004}), save_every=0)  # a Static no other test uses
    a = rollout(params, static).metrics.mse_task
    g = params.controller.gains
    b = rollout(replace(params, {"proposed.Kp": g.Kp * 1.1, "proposed.gamma_f": g.gamma_f * 2.0}), static).metrics.mse_task
    assert len(traces) == 1
    assert float(a) != float(b)  # the second call did run, with the new values


@pytest.mark.slow
def test_vmapped_batch_traces_once(short_cfg):
    # Forward Euler: the trace count is under test, not the integrator (a quarter of RK4's compile).
    params, static = build(short_cfg(**{"simulation.duration": 0.003, "simulation.integrator": "euler"}), save_every=0)
    traces = []

    def one(mass):
        traces.append(1)
        return rollout(replace(params, {"payload.mass": mass, "payload.t_on": 0.0, "payload.t_off": 0.002}), static).metrics.mse_task

    batch = jax.jit(jax.vmap(one))
    first = batch(jnp.array([0.0, 1.0, 2.0, 3.0]))
    second = batch(jnp.array([4.0, 0.5, 1.5, 2.5]))
    jax.block_until_ready(second)
    assert len(traces) == 1 and batch._cache_size() == 1
    assert not np.allclose(np.asarray(first), np.asarray(second))


@pytest.mark.slow
def test_gradient_traces_once(short_cfg):
    # Lowering only (tracing is what a recompile needs); compiling reverse mode twice would be slow.
    params, static = build(short_cfg(**{"simulation.duration": 0.002}), save_every=0)
    static = static.truncated(7)
    traces = []

    def loss(kp):
        traces.append(1)
        return rollout(replace(params, {"proposed.Kp": kp}), static).metrics.mse_task

    grad = jax.jit(jax.grad(loss))
    kp = params.controller.gains.Kp
    grad.lower(kp)
    grad.lower(kp * 1.3)
    assert len(traces) == 1


def test_a_stage_evaluates_few_sincos(monkeypatch, short_cfg):
    # The program-size guard (not a timing): each sincos under vmap is a ~40-operation polynomial, and
    # computed per kinematic function they were 62% of the tuning loss's program. One closed-loop
    # evaluation now takes them twice: once for the plant (arm.link_trig: measure and derivative) and
    # once in the controller's Jacobian (plus the time-only trajectory and basis signals, outside it).
    from fatjax.physics import trig
    from fatjax.sim.loop import closed_loop, reference_at

    params, static = build(short_cfg(), save_every=0)
    y0, field, _ = closed_loop(params, static)
    calls = []
    real = trig._sincos_dispatch

    def counted(x):
        calls.append(jnp.shape(x))
        return real(x)

    ref = reference_at(params, static, 0.1)
    monkeypatch.setattr(trig, "_sincos_dispatch", counted)
    jax.make_jaxpr(lambda y: field(y, ref, jnp.asarray(True))[0])(y0)
    assert len(calls) == 2, calls  # the straightforward formulation's field: 24 before link_trig


def test_a_fast_rollout_evaluates_few_sincos(monkeypatch, short_cfg):
    # The same guard on the fast formulation (the one values come from): its stages run on 0-d lanes,
    # so link_trig takes one sincos per angle, 3 each for measure, the controller's Jacobian and
    # derivative (n = 2; derivative's after the stage's barrier). The whole trace (setup, time-only
    # signals, the scan body's four stages): 45 now, 112 before.
    from fatjax.physics import trig
    from fatjax.sim import fast

    params, static = build(short_cfg(**{"simulation.duration": 0.01}), save_every=0)
    calls = []
    real = trig._sincos_dispatch

    def counted(x):
        calls.append(jnp.shape(x))
        return real(x)

    monkeypatch.setattr(trig, "_sincos_dispatch", counted)
    jax.make_jaxpr(lambda p: fast.rollout_fast(p, static).metrics.mse_task)(params)
    assert len(calls) <= 48, (len(calls), calls)


def test_a_rollouts_gradient_linearises_its_scan_body_once(monkeypatch, short_cfg):
    # The tracing-time guard for reverse mode: lax.scan's linearisation linearises the loop body once more
    # for every carry leaf it finds with a tangent only after a step. The closed loop's carry starts with
    # one wherever the parameters have one (fatjax.sim.loop.batched_as), so the gradient's time loop is
    # linearised once, in both stage layouts (the rolled tuning gradient's tracing 12% shorter, the job's setup
    # 0.9-1.3 s shorter: docs/performance.md). Counted against the same trace with batched_as replaced by the
    # identity, through the unjitted formulation (a jitted one would reuse its first trace).
    import dataclasses

    from cases import scan_linearizations

    import fatjax.sim.reference as reference

    params, static = build(short_cfg(**{"simulation.duration": 0.003}), save_every=0)
    calls = scan_linearizations(monkeypatch)
    kp = params.controller.gains.Kp
    counts, variants = {}, (("batched_as", reference.batched_as), ("identity", lambda tree, w: tree))
    for stages in ("inline", "rolled"):
        st = dataclasses.replace(static, stages=stages)
        for name, witness in variants:
            monkeypatch.setattr(reference, "batched_as", witness)
            calls.clear()
            jax.make_jaxpr(jax.grad(lambda k, st=st: reference.rollout_straightforward(replace(params, {"proposed.Kp": k}), st).metrics.mse_task))(kp)
            counts[stages, name] = len(calls)
    for stages in ("inline", "rolled"):
        assert counts[stages, "batched_as"] == counts[stages, "identity"] - 1, counts


def test_a_vmapped_rollout_batches_its_scan_body_once(monkeypatch, short_cfg):
    # The tracing-time guard (not a timing): lax.scan's batching rule batches the loop body once more
    # for every carry leaf it finds batched only after a step. The closed loop's carry starts batched
    # (fatjax.sim.loop.batched_as), so a vmapped rollout's body is batched once, in each formulation:
    # a third of the tuning loss's forward tracing (docs/performance.md).
    from jax._src.interpreters import batching

    params, static = build(short_cfg(**{"simulation.duration": 0.003}), save_every=0)
    calls = []
    real = batching.batch_jaxpr

    def counted(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(batching, "batch_jaxpr", counted)
    masses = jnp.array([0.0, 1.0, 2.0])
    for fn in (rollout, rollout_reference):
        calls.clear()
        jax.make_jaxpr(jax.vmap(lambda m, fn=fn: fn(replace(params, {"payload.mass": m}), static).metrics.mse_task))(masses)
        assert len(calls) == 1, (fn.__name__, len(calls))
