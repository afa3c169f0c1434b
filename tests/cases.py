"""Small cases shared by several test modules (imported like fdcheck)."""

import jax.numpy as jnp
import numpy as np

from fatjax.config.load import load_config
from fatjax.physics import arm
from fatjax.physics.arm import ArmParams

# A short tuning job: 0.05 s horizon, 4 iterations on 2 + 2 scenarios. Forward Euler: these tests
# check the tuner (methods, counters, checkpoints, resume, outputs), not the integrator, and a
# one-stage step compiles in about a quarter of etd4's time (the integrators have their own tests).
TUNE_SHORT = {
    "simulation.duration": 0.05,
    "simulation.integrator": "euler",
    "tune.iterations": 4,
    "tune.batch": 2,
    "tune.train_samples": 2,
    "tune.validation_samples": 2,
    "tune.validate_every": 2,
    "tune.checkpoint_every": 2,
    "tune.learning_rate": 0.2,
    "tune.sqp.explore": 2,  # two CMA-ES generations, then SQP: 4 iterations see both phases (the shipped peaks, exact_model kept)
}


def short_tune(**over):
    """configs/tune_proposed.toml cut to TUNE_SHORT, with dotted-key overrides."""
    base = {k: v for k, v in TUNE_SHORT.items() if not any(k.startswith(f"{o}.") for o in over)}  # a table in `over` replaces its keys
    return load_config("configs/tune_proposed.toml", {**base, **over})


def passive_arm():
    """The paper's 2-link arm without motors or gravity compensation, as f(y, _) -> (y', None), y = (q, q')."""
    p = ArmParams(jnp.array([0.75, 0.75]), jnp.array([0.375, 0.375]), jnp.array([0.5, 0.5]), jnp.array([0.0234, 0.0234]), jnp.array(9.81))

    def f(y, _):
        q, qd = y[:2], y[2:]
        return jnp.concatenate([qd, arm.small_solve(arm.mass_matrix(p, q), -arm.bias_forces(p, q, qd))]), None

    return f


def assert_close_to_scale(a, b, rtol, name):
    """|a - b| <= rtol * max |b| entrywise (a tolerance relative to b's largest entry)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    np.testing.assert_allclose(a, b, rtol=0, atol=rtol * max(float(np.max(np.abs(b))), 1e-300), err_msg=name)


def assert_rollouts_agree(fast, ref, rtol=1e-12):
    """Two RolloutResults of one scenario agree: every finite metric to rtol, every other metric
    exactly, the final state to rtol of its largest entry."""
    for name in fast.metrics._fields:
        a, b = float(getattr(fast.metrics, name)), float(getattr(ref.metrics, name))
        if np.isfinite(b):
            np.testing.assert_allclose(a, b, rtol=rtol, atol=0, err_msg=name)
        else:
            assert a == b, name
    assert_close_to_scale(fast.final_state, ref.final_state, rtol, "final_state")


def scan_linearizations(monkeypatch):
    """A list that grows by one for every loop body lax.scan's linearisation rule linearises (jax.grad)."""
    import jax._src.lax.control_flow.loops as loops

    calls = []
    real = loops.ad.linearize_jaxpr

    def counted(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(loops.ad, "linearize_jaxpr", counted)
    return calls
