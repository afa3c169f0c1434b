"""Rolled stages (simulation.stages = "rolled"): the RK step's stages as a lax.scan over one copy of the
vector field, equal to the inlined stages to rounding in every tableau (values, every stage's aux, the
exact decay of the exponential schemes), in the rollout (values, gradients, stage residuals, vmap), and
chosen by fatjax-tune's training only under whole-loop kernels."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from cases import assert_rollouts_agree, passive_arm, short_tune

from fatjax import build, load_config, replace
from fatjax.config.load import ConfigError
from fatjax.sim.integrator import INTEGRATORS, TABLEAUS
from fatjax.sim.reference import stage_residuals
from fatjax.sim.rollout import rollout, rollout_direct, rollout_reference


def _field_with_aux():
    """The passive arm plus a decaying 5th entry (the 'current'), aux = (y, input): every stage's is checked."""
    arm = passive_arm()

    def f(y, u):
        d, _ = arm(y[:4], None)
        return jnp.concatenate([d, jnp.stack([-30.0 * y[4] + jnp.sin(y[0]) + u])]), (y, u)

    return f


@pytest.mark.parametrize("name", list(TABLEAUS))
def test_rolled_step_equals_the_inlined_one_in_every_tableau(name):
    f = _field_with_aux()
    y = jnp.array([0.3, 0.5, 0.2, -0.1, 0.7])
    inputs = (jnp.array(0.1), jnp.array(0.2), jnp.array(0.3))  # distinct per node, so a wrong node index shows
    stiff = (slice(4, 5), jnp.array([4000.0])) if TABLEAUS[name].exponential else None
    h = 1e-2  # rate h = 40 for the exponential schemes: far past RK4's limit, the exact decay carries it
    inl, aux_i = INTEGRATORS[name](f, y, inputs, h, stiff, all_aux=True)
    rol, aux_r = INTEGRATORS[name](f, y, inputs, h, stiff, all_aux=True, rolled=True)
    np.testing.assert_allclose(np.asarray(rol), np.asarray(inl), rtol=1e-14, atol=1e-15)
    assert len(aux_r) == len(aux_i) == len(TABLEAUS[name].b)
    for a, b in zip(jax.tree_util.tree_leaves(aux_r), jax.tree_util.tree_leaves(aux_i), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-14, atol=1e-15)
    first = INTEGRATORS[name](f, y, inputs, h, stiff, rolled=True)[1]  # without all_aux: the first stage's
    np.testing.assert_allclose(np.asarray(first[0]), np.asarray(y), rtol=0, atol=0)


def _short(stages, **over):
    cfg = load_config("configs/circle.toml", {"simulation.duration": 0.1, "simulation.integrator": "etd4", "payload.mass": 2.0,
                                              "payload.t_on": 0.03, "payload.t_off": 0.07, "simulation.stages": stages, **over})
    return build(cfg, save_every=0)


# Slow (a 10-12 s compile of both layouts): the fast tier keeps every tableau's rolled step against its
# inlined one above. etd4 is a second integrator, so exhaustive too.
@pytest.mark.slow
@pytest.mark.parametrize("integrator", ["rk4", pytest.param("etd4", marks=[pytest.mark.exhaustive])])
def test_a_rolled_rollout_equals_the_inlined_one(integrator):
    params, rolled = _short("rolled", **{"simulation.integrator": integrator})
    inline = dataclasses.replace(rolled, stages="inline")
    assert_rollouts_agree(rollout_reference(params, rolled), rollout_reference(params, inline), 1e-12)
    # the values of rollout and rollout_direct stay the fast formulation's, equal to the straightforward ones
    assert_rollouts_agree(rollout(params, rolled), rollout_reference(params, rolled), 1e-12)
    assert_rollouts_agree(rollout_direct(params, rolled), rollout(params, inline), 0.0)


@pytest.mark.slow
def test_rolled_gradients_and_stage_residuals_equal_the_inlined_ones():
    params, rolled = _short("rolled", **{"simulation.duration": 0.04})
    inline = dataclasses.replace(rolled, stages="inline")
    g = {"Kp": params.controller.gains.Kp, "Kc": params.controller.gains.Kc}

    def loss(x, static):
        p = replace(params, {"proposed.Kp": x["Kp"], "proposed.Kc": x["Kc"]})
        m = rollout(p, static).metrics
        return m.mse_task + 1e-3 * m.mse_current

    for a, b in ((jax.grad(loss)(g, rolled), jax.grad(loss)(g, inline)),
                 (jax.jacfwd(loss)(g, rolled), jax.jacfwd(loss)(g, inline))):
        for k in g:
            np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b[k]), rtol=1e-9)
    residuals = jax.jit(stage_residuals, static_argnums=1)
    rows_r, rows_i = residuals(params, rolled, 0.5)[0], residuals(params, inline, 0.5)[0]
    np.testing.assert_allclose(np.asarray(rows_r), np.asarray(rows_i), rtol=1e-11, atol=1e-14)


def _scan_depth(jaxpr) -> int:
    """The deepest nesting of scans in a jaxpr (its sub-jaxprs searched through every equation's params)."""
    def subs(v):
        if hasattr(v, "eqns"):
            yield v
        elif hasattr(v, "jaxpr") and hasattr(v.jaxpr, "eqns"):
            yield v.jaxpr
        elif isinstance(v, (tuple, list)):
            for x in v:
                yield from subs(x)

    depth = 0
    for eqn in jaxpr.eqns:
        inner = max((_scan_depth(j) for v in eqn.params.values() for j in subs(v)), default=0)
        depth = max(depth, inner + (eqn.primitive.name == "scan"))
    return depth


def test_rolled_stages_are_the_ones_that_run():
    # Values equal to rounding cannot tell the layouts apart: the programs can. Inline: one scan over the
    # steps (the fast formulation's, or the straightforward one's with four copies of the field); rolled:
    # the stages' scan inside it, in the straightforward formulation and so in rollout's gradient; rollout's
    # and rollout_direct's values are the fast formulation's in either layout.
    params, rolled = _short("rolled", **{"simulation.duration": 0.02, "payload.t_on": 0.005, "payload.t_off": 0.01})
    inline = dataclasses.replace(rolled, stages="inline")
    auto = dataclasses.replace(rolled, stages="auto")

    def depth(fn, static):
        return _scan_depth(jax.make_jaxpr(lambda p: fn(p, static).metrics.mse_task)(params).jaxpr)

    assert depth(rollout_reference, rolled) == 2
    assert depth(rollout, rolled) == depth(rollout_direct, rolled) == 1
    assert depth(rollout, inline) == depth(rollout_reference, inline) == depth(rollout, auto) == 1
    grad = jax.make_jaxpr(jax.grad(lambda kp: rollout(replace(params, {"proposed.Kp": kp}), rolled).metrics.mse_task))
    assert _scan_depth(grad(params.controller.gains.Kp).jaxpr) == 2


def test_a_vmapped_rolled_rollout_equals_a_loop():
    params, rolled = _short("rolled", **{"simulation.duration": 0.03, "payload.t_on": 0.01, "payload.t_off": 0.02})
    masses = jnp.array([0.0, 1.5, 4.0])
    got = jax.jit(jax.vmap(lambda m: rollout(replace(params, {"payload.mass": m}), rolled).metrics.mse_task))(masses)
    loop = [float(rollout(replace(params, {"payload.mass": m}), rolled).metrics.mse_task) for m in masses]
    np.testing.assert_allclose(np.asarray(got), loop, rtol=1e-12)


def test_a_bad_stages_value_names_the_key():
    with pytest.raises(ConfigError, match="simulation.stages") as e:
        load_config("configs/circle.toml", {"simulation.stages": "unrolled"})
    assert "\n" not in str(e.value)


def test_training_takes_rolled_stages_only_under_whole_loop_kernels(monkeypatch):
    import tuning.train as tr
    from fatjax.util.xla import FLAG, LOOP_FLAG

    monkeypatch.setenv("XLA_FLAGS", f"{FLAG} {LOOP_FLAG}")  # read by training_stages (this process compiled long ago)
    assert tr.training_stages() == "rolled"
    monkeypatch.setenv("XLA_FLAGS", FLAG)
    assert tr.training_stages() == "inline"
    cfg = short_tune()
    assert tr.setup(cfg, auto_stages="rolled").static.stages == "rolled"  # "auto" in the config: the caller's choice
    assert tr.setup(cfg).static.stages == "inline"  # the race's and grad-cost's
    pinned = short_tune(**{"simulation.stages": "inline"})
    assert tr.setup(pinned, auto_stages="rolled").static.stages == "inline"  # the config's own value wins


@pytest.mark.slow
def test_training_with_rolled_stages_resumes_exactly_and_refuses_the_other_layout(monkeypatch, tmp_path):
    import tuning.train as tr
    from fatjax.cli.main import UsageError

    monkeypatch.setattr(tr, "training_stages", lambda: "rolled")  # what fatjax-tune's training takes under whole-loop kernels
    cfg = short_tune()
    full = tr.train(cfg, tmp_path / "full", progress=False)
    assert full.problem.static.stages == "rolled"  # train() resolved "auto" through training_stages
    tr.train(cfg, tmp_path / "cut", stop_after=2, progress=False)
    resumed = tr.train(cfg, tmp_path / "cut", resume=True, progress=False)
    for k in full.theta:
        np.testing.assert_array_equal(np.asarray(full.best_theta[k]), np.asarray(resumed.best_theta[k]), err_msg=k)
    assert [r["loss"] for r in full.history] == pytest.approx([r["loss"] for r in resumed.history], nan_ok=True, rel=0, abs=0)
    tr.train(cfg, tmp_path / "cut2", stop_after=2, progress=False)
    monkeypatch.setattr(tr, "training_stages", lambda: "inline")  # resumed under the thunk runtime, say
    with pytest.raises(UsageError, match="rolled stages") as e:
        tr.train(cfg, tmp_path / "cut2", resume=True, progress=False)
    assert "\n" not in str(e.value)
    pinned = short_tune(**{"simulation.stages": "rolled"})  # the config's own value: resumes whatever the setting
    tr.train(pinned, tmp_path / "cut3", stop_after=2, progress=False)
    assert tr.train(pinned, tmp_path / "cut3", resume=True, progress=False).problem.static.stages == "rolled"


def test_rolled_stages_take_reverse_mode_for_auto():
    # forward mode through the rolled formulation lost to reverse mode at 2, 4 and 8 tuned scalars
    # (fatjax-tune grad-cost under the training's setting, docs/tuning.md): "auto" is reverse there
    import tuning.train as tr

    two = {"tune.gains": ["gamma_xi", "gamma_f"], "tune.bounds": {"gamma_xi": [1e-6, 1e-2], "gamma_f": [2e-5, 1e-2]}}
    few = short_tune(**two)  # 2 scalars: forward mode inline
    assert tr.setup(few).spec.mode == "auto"
    assert tr.setup(few, auto_stages="rolled").spec.mode == "reverse"
    pinned = short_tune(**two, **{"tune.mode": "forward"})
    assert tr.setup(pinned, auto_stages="rolled").spec.mode == "forward"  # a chosen mode stays
