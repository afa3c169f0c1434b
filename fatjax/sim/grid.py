"""The time grid of a rollout: static step sizes shared by every scenario of a batch.

Why a graded grid: the motor current loop has a time constant L/(R + Kc) of about
0.25 ms and starts from I(0) = 0 against a large I_d(0); the payload switches kick it
again. Those transients need steps of microseconds for a few milliseconds, while the
rest of the run is set by the mechanics and allows a step of about 1e-3 s (where the
f-adaptation's ~2,200 rad/s current-loop oscillation bounds RK4's stability). A grid
that is fine right after each known transient and grows geometrically from there
reaches the same accuracy in a tenth of the uniform grid's steps
(`fatjax bench` prints the work-precision table).

The grid is static (a frozen, hashable dataclass): the batch steps together, vmap and
gradients see a plain scan, and step k's time and size are closed-form functions of k
(`times`, `steps`), so the fast rollout evaluates them in its loop body without
reading a per-step input array.

Segments: the anchors a_0 = 0 < a_1 < ... (0 and, by default, the payload switch
times) cut [0, T] into segments. In each segment the steps are
dt_min, dt_min r, dt_min r^2, ... (r = growth) while they are below dt_max, then
uniform steps of at most dt_max that end exactly on the next anchor. A uniform grid
is the special case dt_min = dt_max with the single anchor 0: t_k = k dt.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array


class _Segment(NamedTuple):
    start: float  # s, the anchor
    k0: int  # index of the segment's first step
    n_grow: int  # geometric steps dt_min r^i, i < n_grow
    grown: float  # s, their total
    n_flat: int  # uniform steps after them
    flat: float  # s, the uniform step


@dataclasses.dataclass(frozen=True)
class TimeGrid:
    """Static step schedule on [0, duration] (seconds throughout).

    duration: T; dt_max: the largest step (the step of a uniform grid); dt_min: the
    first step after each anchor; growth: step ratio r >= 1 of the geometric part;
    anchors: times where the grid restarts at dt_min (0 is always one); limit: run only
    the first `limit` steps (None: all), for short test runs of the same grid.
    """

    duration: float = 2.0
    dt_max: float = 1e-4
    dt_min: float = 1e-4
    growth: float = 1.0
    anchors: tuple[float, ...] = (0.0,)
    limit: int | None = None

    @classmethod
    def uniform(cls, dt: float, duration: float) -> TimeGrid:
        return cls(duration=duration, dt_max=dt, dt_min=dt, growth=1.0, anchors=(0.0,))

    @property
    def is_uniform(self) -> bool:
        return self.dt_min == self.dt_max and len(self.anchors) == 1

    @property
    def n_steps(self) -> int:
        return self.n_steps_full if self.limit is None else min(self.n_steps_full, self.limit)

    @property
    def n_steps_full(self) -> int:
        s = _segments(self)[-1]
        return s.k0 + s.n_grow + s.n_flat

    @property
    def end_time(self) -> float:
        """s, the time reached after n_steps steps (duration unless `limit` cuts the run)."""
        if self.n_steps == self.n_steps_full:
            return self.duration
        return float(self._times(np.asarray(self.n_steps), np))

    def scaled(self, s: float) -> TimeGrid:
        """The graded grid with every step about s times as long at the same time: dt_min and dt_max
        times s, growth 1 + s (growth - 1) (the geometric part's step grows at rate growth - 1 per
        unit of elapsed time, so its step at time t scales by s too). fatjax.sim.tolerance halves
        it to estimate its error. A uniform grid has no such family: ValueError."""
        if self.is_uniform:
            raise ValueError("TimeGrid.scaled: a uniform grid (scale simulation.dt instead)")
        if self.limit is not None:
            raise ValueError("TimeGrid.scaled: a truncated grid (scale the full grid, then truncate it)")
        if not s > 0:
            raise ValueError(f"TimeGrid.scaled: the scale must be positive, got {s}")
        return dataclasses.replace(self, dt_max=self.dt_max * s, dt_min=self.dt_min * s, growth=1.0 + s * (self.growth - 1.0))

    def steps_after_anchor(self) -> int:
        """The geometric steps a segment starts with (dt_min growing to dt_max), as after t = 0."""
        return _segments(dataclasses.replace(self, anchors=(0.0,), limit=None))[0].n_grow

    def truncated(self, n_steps: int) -> TimeGrid:
        """The same grid, run for its first n_steps steps only."""
        return dataclasses.replace(self, limit=n_steps)

    def times(self, k: Array) -> Array:
        """t_k (s) for integer step indices k (any shape; k beyond the end extrapolates uniformly)."""
        return self._times(jnp.asarray(k), jnp)

    def steps(self, k: Array) -> Array:
        """h_k = t_(k+1) - t_k (s) in closed form, for integer k (any shape)."""
        i, _, n_grow, flat = self._select(jnp.asarray(k), jnp)
        if self.is_uniform:
            return flat
        return jnp.where(i < n_grow, self.dt_min * jnp.exp(jnp.minimum(i, n_grow) * math.log(self.growth)), flat)

    def numpy_times(self) -> np.ndarray:
        """(n_steps + 1,) the grid's node times in numpy float64 (the same closed form as `times`)."""
        return self._times(np.arange(self.n_steps + 1), np)

    def _select(self, k: Any, xp: Any) -> tuple[Any, Any, Any, Any]:
        """Per entry of k: (index within its segment, segment start, geometric step count, uniform step);
        xp is numpy or jax.numpy."""
        fdt = jnp.result_type(float) if xp is jnp else np.float64
        segs = _segments(self)
        start, k0, n_grow, flat = (xp.full(k.shape, v, fdt) for v in (segs[0].start, segs[0].k0, segs[0].n_grow, segs[0].flat))
        for seg in segs[1:]:
            later = k >= seg.k0
            start = xp.where(later, seg.start, start)
            k0 = xp.where(later, float(seg.k0), k0)
            n_grow = xp.where(later, float(seg.n_grow), n_grow)
            flat = xp.where(later, seg.flat, flat)
        return k.astype(fdt) - k0, start, n_grow, flat

    def _times(self, k: Any, xp: Any) -> Any:
        i, start, n_grow, flat = self._select(k, xp)
        if self.is_uniform:
            return i * flat
        log_r = math.log(self.growth)
        # dt_min (r^j - 1) / (r - 1) for the j = min(i, n_grow) geometric steps, through expm1
        # so that small j keep their digits.
        j = xp.minimum(i, n_grow)
        grown = (self.dt_min / math.expm1(log_r)) * xp.expm1(j * log_r)
        return start + grown + (i - j) * flat

    def describe(self) -> str:
        if self.is_uniform:
            return f"uniform dt {self.dt_max:g} s, {self.n_steps} steps"
        return (f"graded grid, {self.n_steps} steps (dt {self.dt_min:g} s growing x{self.growth:g} to {self.dt_max:g} s "
                f"after t = {', '.join(f'{a:g}' for a in self.anchors)} s)")


@functools.lru_cache(maxsize=256)
def _segments_cached(duration: float, dt_max: float, dt_min: float, growth: float, anchors: tuple[float, ...]) -> tuple[_Segment, ...]:
    starts = sorted({0.0, *(a for a in anchors if 0.0 < a < duration)})
    ends = starts[1:] + [duration]
    segs, k0 = [], 0
    for start, end in zip(starts, ends, strict=True):
        length = end - start
        n_grow, grown = 0, 0.0
        if growth > 1.0 and dt_min < dt_max:
            # Geometric steps below dt_max, as long as they leave room in the segment.
            while dt_min * growth**n_grow < dt_max:
                nxt = grown + dt_min * growth**n_grow
                if nxt >= length * (1 - 1e-9):
                    break
                grown, n_grow = nxt, n_grow + 1
            # The closed form's sum (what `times` evaluates), not the loop's running sum.
            grown = dt_min * math.expm1(n_grow * math.log(growth)) / math.expm1(math.log(growth)) if n_grow else 0.0
        rest = length - grown
        n_flat = max(1, math.ceil(rest / dt_max * (1 - 1e-12)))
        segs.append(_Segment(start, k0, n_grow, grown, n_flat, rest / n_flat))
        k0 += n_grow + n_flat
    return tuple(segs)


def _segments(g: TimeGrid) -> tuple[_Segment, ...]:
    return _segments_cached(g.duration, g.dt_max, g.dt_min, g.growth, tuple(g.anchors))
