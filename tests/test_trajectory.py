"""Desired trajectories (docs/model.md §7): the square's h_d is continuous with continuous h_d' and h_d'';
every returned derivative is the time derivative of the one before (autodiff and differences)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fatjax import build, load_config
from fatjax.physics.trajectory import desired as desired_eager

desired = jax.jit(desired_eager, static_argnums=1)


def _params(config, **over):
    return build(load_config(config, over), save_every=0)[0].trajectory


def _chain(p, kind, t):
    """(pos, vel, acc, jerk) at times t and the autodiff time derivatives of (pos, vel, acc)."""
    d = desired(p, kind, t)
    ddt = jax.jit(lambda t: [jax.vmap(jax.jacfwd(lambda s, i=i: desired_eager(p, kind, s)[i]))(t) for i in range(3)])(t)
    return d, ddt


@pytest.mark.parametrize("config,kind", [pytest.param("configs/square.toml", "square", marks=pytest.mark.slow), ("configs/circle.toml", "circle")])
def test_derivatives_are_derivatives(config, kind):
    p = _params(config)
    t = jnp.linspace(0.0, 4.5, 4501)  # past the square's end, where it rests at its first corner
    d, ddt = _chain(p, kind, t)
    # Off the corner instants t = k * side_time, where clip's derivative is a one-sided tie (1/2);
    # the returned derivatives there are the one-sided ones (checked in the corner test).
    off = np.abs(np.asarray(t) - np.round(np.asarray(t))) > 1e-9
    for i, name in enumerate(("vel", "acc", "jerk")):
        np.testing.assert_allclose(d[i + 1][off], ddt[i][off], atol=1e-9 * float(jnp.max(jnp.abs(d[i + 1]))), err_msg=name)
    # and against central differences on a fine grid (independent of autodiff through floor/clip)
    h = 1e-6
    for i in range(3):
        fd = (desired(p, kind, t + h)[i] - desired(p, kind, t - h)[i]) / (2 * h)
        scale = float(jnp.max(jnp.abs(d[i + 1])))
        # the square's jerk jumps at the corners, so acc's difference quotient is only checked off them
        ok = np.ones(t.shape, bool) if (kind == "circle" or i < 2) else np.abs(t - jnp.round(t)) > 2 * h
        np.testing.assert_allclose(fd[ok], d[i + 1][ok], atol=1e-5 * scale)


def test_square_continuous_through_corners():
    p = _params("configs/square.toml")
    corners = np.asarray(p.corners)
    ts = float(p.side_time)
    eps = 1e-9
    for k in range(5):  # the four corners and the end (back at the first corner)
        tk = k * ts
        before, at, after = (desired(p, "square", jnp.asarray(tk + s)) for s in (-eps, 0.0, eps))
        np.testing.assert_allclose(at.pos, corners[k % 4], atol=1e-12)
        for i, name in enumerate(("pos", "vel", "acc")):
            # continuous: values either side of the corner agree to O(eps) (a jump would be O(1))
            np.testing.assert_allclose(before[i], after[i], atol=1e-6, err_msg=f"{name} at corner {k}")
        # rest-to-rest with zero accelerations at each corner (quintic s(tau))
        np.testing.assert_allclose(at.vel, 0.0, atol=1e-12)
        np.testing.assert_allclose(at.acc, 0.0, atol=1e-12)


def test_square_sampled_path_has_no_jumps():
    p = _params("configs/square.toml")
    dt = 1e-4
    t = jnp.arange(0.0, 4.2, dt)
    d = desired(p, "square", t)
    for i, name in enumerate(("pos", "vel", "acc")):
        step = np.max(np.abs(np.diff(np.asarray(d[i]), axis=0)))
        bound = np.max(np.abs(np.asarray(d[i + 1]))) * dt * 1.01  # mean-value theorem
        assert step <= bound, name
    # the sides are straight: each side moves along one axis only
    pos = np.asarray(d.pos)
    for k in range(4):
        side = pos[(t >= k) & (t < k + 1)]
        moving_axis = np.argmax(np.ptp(side, axis=0))
        assert np.ptp(side[:, 1 - moving_axis]) < 1e-12


def test_circle_matches_spec_geometry():
    p = _params("configs/circle.toml")
    d = desired(p, "circle", jnp.asarray(0.0))
    np.testing.assert_allclose(d.pos, [0.8, 0.8], atol=1e-15)  # starts at the bottom
    # first crosses the wall x = 0.95 at t = asin(0.75)/pi = 0.26995 s (docs/model.md §7.1; paper: contact at 0.271 s)
    t = jnp.linspace(0.0, 0.5, 50001)
    x = np.asarray(desired(p, "circle", t).pos[:, 0])
    t_cross = float(t[np.argmax(x >= 0.95)])
    assert abs(t_cross - np.arcsin(0.75) / np.pi) < 2e-5
