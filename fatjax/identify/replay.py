"""Open-loop multiple-shooting replay of a record: the plant driven by the recorded voltages.

The record is cut into windows of `window` seconds. Each window starts from a state x0 (the
measured (q, q', I) at its first instant, or a fitted nuisance state) and is integrated with RK4
between consecutive recorded instants (`substeps` equal RK4 steps per interval, so that no step
exceeds identify.max_step), the voltage linearly interpolated between instants (the simulator's
voltage varies within its step; a zero-order hold would be a first-order error in it), the
payload on for the steps whose midpoint lies in the config's [t_on, t_off) (plant.payload_on).

Windows have different sample counts on a non-uniform record (the graded grid is dense after
t = 0 and each payload switch), so all are padded to the longest with zero-length intervals
(an RK4 step of length 0 is the identity) whose residuals have weight 0; one compiled program
serves every window (jax.vmap). A window ends one sample before the next one starts, so every
sample is matched once. A tail shorter than half a window is dropped.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from fatjax.config.load import ConfigError
from fatjax.identify.data import Record
from fatjax.identify.spec import MIN_WINDOW_SAMPLES
from fatjax.physics import arm, contact
from fatjax.physics import plant as plant_mod
from fatjax.physics.plant import PlantParams, PlantState
from fatjax.sim.integrator import rk4


class Windows(NamedTuple):
    """The record cut into W windows of K + 1 samples (padded). Arrays (float64):

    t0: (W,) s, each window's first instant; h: (W, K) s, interval lengths (0 = padding);
    u: (W, K + 1, n) V, voltages at the instants; meas: (W, K + 1, C) the matched channels
    (q, qd, current per joint, force's x component), in their units; weight: (W, K + 1, C)
    1/sigma, 0 on padding; x0: (W, 3n) the measured (q, q', I) at each window's start;
    index: (W, K + 1) the sample index into the record (-1 on padding).
    """

    t0: np.ndarray
    h: np.ndarray
    u: np.ndarray
    meas: np.ndarray
    weight: np.ndarray
    x0: np.ndarray
    index: np.ndarray


def channel_columns(channels: tuple[str, ...], n: int) -> list[tuple[str, int]]:
    """(channel, component) per residual column: q, qd and current have n, force has 1 (x)."""
    return [(c, j) for c in channels for j in range(1 if c == "force" else n)]


def cut_windows(rec: Record, channels: tuple[str, ...], noise: dict[str, np.ndarray], window: float, n: int) -> Windows:
    """Cut a validated record into padded windows; ConfigError if a window holds too few samples."""
    t = rec.t
    span = t[-1] - t[0]
    if window > span * (1.0 + 1e-9):
        raise ConfigError(f"identify.window: {window:g} s is longer than the record {rec.source} ({span:.6g} s)")
    ratio = float(span) / float(window)  # Python floats: inf for a subnormal window, without numpy's overflow warning
    if not ratio <= len(t):  # more windows than samples, or inf (a subnormal window): before the edges, one per window
        raise ConfigError(
            f"identify.window: {window:g} s cuts {rec.source} ({len(t)} samples over {span:.6g} s) into {ratio:.3g} windows; "
            f"each needs at least {MIN_WINDOW_SAMPLES} samples (lengthen the window)"
        )
    n_win = max(1, int(math.floor(ratio + 0.5)))  # a tail under half a window is dropped
    if ratio < 0.5:
        n_win = 1
    edges = t[0] + window * np.arange(n_win + 1)
    starts = [int(np.searchsorted(t, e - 1e-12 * max(1.0, abs(e)), side="left")) for e in edges[:-1]]
    ends = starts[1:] + [int(np.searchsorted(t, edges[-1] + 1e-9 * window, side="right"))]
    counts = [e - s for s, e in zip(starts, ends, strict=True)]
    if min(counts) < MIN_WINDOW_SAMPLES:
        w = int(np.argmin(counts))
        raise ConfigError(
            f"identify.window: window {w} ({edges[w]:.4g} s to {edges[w] + window:.4g} s) holds {counts[w]} samples of "
            f"{rec.source}; at least {MIN_WINDOW_SAMPLES} are needed (lengthen the window)"
        )
    k1 = max(counts)
    cols = channel_columns(channels, n)
    full = np.concatenate([rec.channels[c][:, j : j + 1] for c, j in cols], axis=1)  # (N, C)
    sig = np.array([noise[c][j if c != "force" else 0] for c, j in cols])
    W, C = n_win, len(cols)
    index = -np.ones((W, k1), dtype=np.int64)
    for w, (s, e) in enumerate(zip(starts, ends, strict=True)):
        index[w, : e - s] = np.arange(s, e)
        index[w, e - s :] = e - 1  # padding repeats the last sample
    valid = np.zeros((W, k1), bool)
    for w, c in enumerate(counts):
        valid[w, :c] = True
    tt = t[index]
    h = np.diff(tt, axis=1)
    u = rec.channels["voltage"][index]
    meas = full[index]
    weight = np.where(valid[:, :, None], 1.0 / sig[None, None, :], 0.0) * np.ones((W, k1, C))
    st = np.concatenate([rec.channels[c] for c in ("q", "qd", "current")], axis=1)
    x0 = st[index[:, 0]]
    index = np.where(valid, index, -1)
    return Windows(tt[:, 0], h, u, meas, weight, x0, index)


def substeps_for(win: Windows, max_step: float) -> int:
    """RK4 steps per recorded interval so that none exceeds max_step (static: one for all)."""
    return max(1, int(math.ceil(float(np.max(win.h)) / max_step - 1e-9)))


def outputs(p: PlantParams, x: PlantState, channels: tuple[str, ...]) -> Array:
    """The matched channels of state x, (C,): q, qd, current (n each), the wall force's x component."""
    parts = []
    for c in channels:
        if c == "q":
            parts.append(x.q)
        elif c == "qd":
            parts.append(x.qd)
        elif c == "current":
            parts.append(x.current)
        else:
            h = arm.forward_kinematics(p.arm.link_lengths, x.q)
            parts.append(contact.wall_force(p.wall, h)[:1])
    return jnp.concatenate(parts)


def _field(p: PlantParams, x: PlantState, u: Array, on: Array) -> PlantState:
    tr = arm.link_trig(x.q)  # once for measure and derivative
    return plant_mod.derivative(p, x, u, on, plant_mod.measure(p, x, tr), tr)[0]


def replay_window(
    p: PlantParams, x0: Array, t0: Array, h: Array, u: Array, channels: tuple[str, ...], substeps: int, voltage: str = "linear",
) -> Array:
    """Simulated channels at a window's K + 1 instants, (K + 1, C).

    x0: (3n,) (q rad, q' rad/s, I A) at t0 (s); h: (K,) s; u: (K + 1, n) V. Between instants,
    `substeps` RK4 steps with the voltage linear in time (voltage = "linear") or held at its value
    at the interval's start (voltage = "hold", a zero-order hold).
    """
    n = u.shape[1]

    def split(v: Array) -> PlantState:
        return PlantState(v[:n], v[n : 2 * n], v[2 * n :])

    def interval(carry: tuple[Array, Array], xs: tuple[Array, Array, Array]) -> tuple[tuple[Array, Array], Array]:
        y, t = carry
        hk, ua, ub = xs
        hs = hk / substeps
        for s in range(substeps):  # unrolled: substeps is small and static

            def volt(frac: float, s: int = s) -> Array:
                if voltage == "hold":
                    return ua
                a = (s + frac) / substeps
                return ua + (ub - ua) * a

            on = plant_mod.payload_on(p.payload, t + s * hs, hs)

            def field(v: Array, volts: Array, on: Array = on) -> tuple[Array, None]:
                return jnp.concatenate(_field(p, split(v), volts, on)), None

            y = rk4(field, y, (volt(0.0), volt(0.5), volt(1.0)), hs)[0]  # the rollout's RK4 step
        return (y, t + hk), outputs(p, split(y), channels)

    _, rest = jax.lax.scan(interval, (x0, t0), (h, u[:-1], u[1:]))
    first = outputs(p, split(x0), channels)
    return jnp.concatenate([first[None], rest], axis=0)
