"""Contact events on a static grid (`simulation.events = "contact"`): the graded grid restarts at
the wall contacts, located by a pilot rollout.

Why: the wall force f = ke max(0, hx - xe) has a kink where the end effector meets or leaves the
wall, at a time that depends on the state. A step that straddles the kink loses RK4's order, and
where the kink falls inside its step decides the error, so on a static grid the error is not
monotone in the step: under the standard controller the paper's payload circle measured 1.1e-5 at
the default dt_max 2.52e-4 s and 1.3e-4 at 2.5e-4 s (docs/performance.md). The grid is shared by a
batch and is a plain scan to vmap and gradients, so the steps cannot follow the state at run time;
they can restart where a pilot run saw the state cross the wall.

What it does: one pilot rollout of the config's own scenario on its (unrefined) grid records the
penetration hx - xe at every step start; each sign change is located by the secant between its two
samples (the penetration is smooth there: its error is O(h^2) in position, ~1e-7 s in time on the
default grids); every located time minus LEAD becomes an anchor of the graded grid, which restarts
there at dt_min and grows again (fatjax.sim.grid), as after a payload switch. The kink then falls in
one of the ramp's first steps (about 1.5e-6 s at the defaults) whatever dt_max is.

What it does not do: the anchors are the config's scenario's. A batch over walls, payloads or
gains shares them, so its other scenarios, whose contacts fall elsewhere, get no refinement (and
lose nothing but the ramps' extra steps); a tuning job keeps its initial gains' anchors. At most
MAX_EVENTS crossings are taken (a chattering contact would otherwise add a ramp per bounce).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from fatjax.sim.grid import TimeGrid
from fatjax.sim.types import Params, Static

LEAD = 1e-5  # s: the anchor this long before the located crossing, so that an error in its time of up to
# LEAD still leaves the kink inside the ramp's fine steps after the anchor, not in the uniform step before it
MAX_EVENTS = 32


class ContactFit(NamedTuple):
    """grid: the grid with the contact anchors; crossings: (k,) s, the located crossing times (entry
    and exit alternate; all of them, even beyond MAX_EVENTS); taken: how many were used (the first
    MAX_EVENTS; one within LEAD of t = 0 adds no anchor); diverged: the pilot diverged (its crossings
    before the divergence are used)."""

    grid: TimeGrid
    crossings: tuple[float, ...]
    taken: int
    diverged: bool

    def describe(self) -> str:
        """One line for a terminal."""
        if self.diverged and not self.crossings:
            return "simulation.events contact: the pilot run diverged before any wall contact (grid unchanged)"
        if not self.crossings:
            return "simulation.events contact: no wall contact in the pilot run (grid unchanged)"
        shown = ", ".join(f"{t:.6g}" for t in self.crossings[:6]) + (", ..." if len(self.crossings) > 6 else "")
        more = f" (the first {self.taken} taken)" if self.taken < len(self.crossings) else ""
        more += " (the pilot diverged after them)" if self.diverged else ""
        return f"simulation.events contact: the grid restarts before the wall crossings at t = {shown} s{more}"


def crossings(t: np.ndarray, penetration: np.ndarray) -> np.ndarray:
    """(k,) s: where a sampled penetration (m, (N,) at the increasing times t, (N,) s) changes sign
    (entering, > 0 after; leaving, <= 0 after), each by the secant between the two samples around it."""
    t, p = np.asarray(t, float), np.asarray(penetration, float)
    inside = p > 0.0
    i = np.nonzero(inside[1:] != inside[:-1])[0]
    # p[i] and p[i + 1] differ in sign (or one is 0), so the denominator is nonzero
    return t[i] + (t[i + 1] - t[i]) * p[i] / (p[i] - p[i + 1])


def anchored(grid: TimeGrid, times: np.ndarray, lead: float = LEAD) -> TimeGrid:
    """The graded grid with an anchor at each of times - lead inside (0, duration) (ValueError for a uniform one)."""
    if grid.is_uniform:
        raise ValueError("simulation.events: anchors refine a graded grid; this one is uniform")
    extra = {float(a) for a in np.asarray(times, float) - lead if 0.0 < a < grid.duration}
    return dataclasses.replace(grid, anchors=tuple(sorted({*grid.anchors, *extra})))


def contact_fit(params: Params, static: Static) -> ContactFit:
    """Run the pilot (static's grid, recording every step) and return the grid with the contact
    anchors (this module's docstring). Memoised on the inputs (fatjax.sim.tolerance.memo)."""
    from fatjax.sim.tolerance import memo

    def compute() -> ContactFit:
        from fatjax.sim.rollout import rollout

        res = rollout(params, dataclasses.replace(static, save_every=1))
        tr = res.trajectory
        t, pen = np.asarray(tr.t), np.asarray(tr.h)[:, 0] - float(np.asarray(params.plant.wall.position))
        diverged = bool(res.metrics.diverged)
        if diverged:  # the crossings before the divergence stand; after it the recorded state is frozen
            keep = t < float(res.metrics.divergence_time)
            t, pen = t[keep], pen[keep]
        found = crossings(t, pen)
        taken = found[:MAX_EVENTS]
        return ContactFit(anchored(static.grid, taken) if len(taken) else static.grid, tuple(float(x) for x in found), len(taken), diverged)

    return memo("contact", params, static, (), compute)
