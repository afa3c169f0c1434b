"""fatjax.studies.peers: diffrax and scipy integrate fatjax's own closed-loop vector field, so on a
converged setting they agree with the rollout (the premise of the bench's comparisons)."""

import jax
import numpy as np
import pytest

from fatjax import build, load_config, rollout
from fatjax.config.load import CONVERGED_GRID
from fatjax.studies.peers import diffrax_solve, ode, scipy_solve

# 0.35 s of the paper's circle with a payload window and the first wall contact.
OVER = {"simulation.duration": 0.35, "payload.mass": 4.0, "payload.t_on": 0.1, "payload.t_off": 0.2}
FINE = CONVERGED_GRID


@pytest.fixture(scope="module")
def case():
    params, static = build(load_config("configs/circle.toml", OVER), save_every=0)
    fine = rollout(*build(load_config("configs/circle.toml", {**OVER, **FINE}), save_every=0)).metrics
    assert float(fine.peak_force) > 0  # the wall is reached
    return params, static, {"mse_task": float(fine.mse_task), "mse_current": float(fine.mse_current)}


def test_vector_field_is_the_rollouts():
    # One forward-Euler step of the rollout is y0 + h0 f(0, y0), with f the peers' field (no need
    # of the module's converged run: this test stays in the fast tier).
    params, static = build(load_config("configs/circle.toml", {**OVER, "simulation.integrator": "euler", "simulation.dt_max": 1e-5}), save_every=0)
    y0, f, _ = ode(params, static)
    h0 = float(static.grid.steps(0))
    y1 = np.asarray(rollout(params, static.truncated(1)).final_state)
    np.testing.assert_allclose((y1 - np.asarray(y0)) / h0, np.asarray(f(0.0, y0)), rtol=1e-9, atol=1e-9)


@pytest.mark.slow
def test_diffrax_agrees_with_the_converged_rollout(case):
    params, static, ref = case
    m, steps = jax.jit(lambda p: diffrax_solve(p, static, 1e-10, 1e-12, "dopri8"))(params)
    for k in ref:
        assert abs(float(m[k]) / ref[k] - 1) < 1e-7, (k, float(m[k]), ref[k])
    assert int(steps) > 10


@pytest.mark.slow
def test_scipy_agrees_with_the_converged_rollout(case):
    params, static, ref = case
    m, nfev = scipy_solve(params, static, "DOP853", 1e-10, 1e-12)
    for k in ref:
        assert abs(m[k] / ref[k] - 1) < 1e-7, (k, m[k], ref[k])
    assert nfev > 100
