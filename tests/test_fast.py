"""fatjax.sim.fast: the divergence guard of the fast formulation's step, entry by entry."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fatjax.config.load import build
from fatjax.sim import fast


@pytest.fixture(scope="module")
def fx_and_state():
    from fatjax.config.load import load_config

    cfg = load_config("configs/circle.toml", {"simulation.duration": 0.01})
    params, static = build(cfg, save_every=0)
    fx, (_, low, wt, proj, _) = fast._setup(params, static)
    return fx, low, wt, proj


def _poisoned(arrays, i, idx, value):
    out = list(arrays)
    out[i] = out[i].at[idx].set(value)
    return tuple(out)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_the_guard_flags_a_non_finite_entry_of_the_state_or_of_proj_and_keeps_the_old_state(fx_and_state, bad):
    fx, low, wt, proj = fx_and_state
    old = (low, wt)
    guard = jax.jit(lambda low_n, wt_n, proj_n: fast._guard(fx, jnp.asarray(False), old, (low_n, wt_n, proj_n)))
    # a finite step is taken
    (low_next, _, _), flag = guard(low, wt, proj + 1.0)
    assert not bool(flag)
    # every entry of every small-state chunk, and every entry of proj (non-finite weights show there)
    cases = [("low", i, j) for i, c in enumerate(low) for j in range(c.shape[0])]
    cases += [("proj", None, (r, x)) for r in range(proj.shape[0]) for x in range(proj.shape[1])]
    for where, i, idx in cases:
        low_n = _poisoned(low, i, idx, bad) if where == "low" else low
        proj_n = proj.at[idx].set(bad) if where == "proj" else proj
        (low_next, wt_next, _), flag = guard(low_n, wt, proj_n)
        assert bool(flag), (where, i, idx)
        for a, b in zip(low_next, low, strict=True):  # the step is refused: the old state goes on
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_guard_flags_a_plant_entry_beyond_the_threshold(fx_and_state):
    fx, low, wt, proj = fx_and_state
    big = 2.0 * fx.static.divergence_threshold
    _, flag = fast._guard(fx, jnp.asarray(False), (low, wt), (_poisoned(low, 0, 0, big), wt, proj))
    assert bool(flag)
    # a large but finite proj is not a divergence by itself (only the plant entries have a threshold)
    _, flag = fast._guard(fx, jnp.asarray(False), (low, wt), (low, wt, proj + 1e300))
    assert not bool(flag)
