"""Physical plausibility of a scenario, one function for a single run and for every scenario of a batch.

`load_config` refuses the first implausible value of a config (a one-line ConfigError naming
the key); `fatjax.runs.batch.infeasible_scenarios` (sweeps, simulate_batch) flags each
implausible scenario `infeasible` instead (not simulated, not in the statistics, counted by
reason). Both call `implausible(cfg, scenarios, size)` below, and `reach` for the arm's
workspace, so the rules are written once:

- the start is outside the wall (trajectory.start x <= wall.position: a start inside the wall
  would press ke x penetration newtons at t = 0);
- each centre of mass lies on its link (0 <= robot.link_com <= robot.link_lengths);
- a payload (payload.mass > 0) rides a non-empty window that starts inside the run
  (payload.t_on < payload.t_off, payload.t_on < simulation.duration);
- sane magnitudes (PLAUSIBLE_RANGE): values far outside anything a bench-top arm could have
  (a 1e-12 H winding, a 1e6 kg link) are input errors, named by their key, not "the step is
  too small" three derived quantities later;
- the start is reachable elbow up and at least simulation.singularity_margin from a singular
  pose (`reach`).

Pure numpy, no JAX (config stays importable without it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

__all__ = ["PLAUSIBLE_RANGE", "Flag", "implausible", "mode_keys", "reach"]

# key: (low, high), inclusive, in the key's units: a value outside is refused (load_config) or
# flagged infeasible (batches). Generous on purpose: they catch typos and unit slips (mH for H,
# g for kg), not unusual designs.
PLAUSIBLE_RANGE: dict[str, tuple[float, float]] = {
    "robot.link_lengths": (1e-3, 100.0),  # m
    "robot.link_masses": (1e-4, 1e4),  # kg
    "robot.link_inertias": (1e-9, 1e4),  # kg m^2
    "motor.torque_constant": (1e-4, 1e4),  # N m / A
    "motor.resistance": (1e-4, 1e4),  # ohm
    "motor.inductance": (1e-7, 10.0),  # H
    "motor.back_emf": (0.0, 1e4),  # V s / rad
    "wall.stiffness": (1e-3, 1e9),  # N / m
    "payload.mass": (0.0, 1e4),  # kg
    "trajectory.period": (1e-3, 1e6),  # s (a 1e-300 s circle is a typo, not a fast task)
    "impedance.inertia": (1e-6, 1e6),  # Mt, kg
    "impedance.damping": (1e-6, 1e9),  # Bt, N s / m
    "impedance.stiffness": (1e-6, 1e9),  # Kt, N / m
    "proposed.basis_period": (1e-3, 1e6),  # s, the Fourier basis' period (the paper's: the task's, 2 s)
    "standard.basis_period": (1e-3, 1e6),  # s
}


class Flag(NamedTuple):
    """mask (B,): the scenarios this rule rejects; key: the input to change; reason: one line."""

    mask: np.ndarray
    key: str
    reason: str


def reach(points: np.ndarray, lengths: np.ndarray, phi: float, margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 2-link (or 3-link wrist-point) workspace test, elbow up.

    points (B, P, 2) m, lengths (B, n) m, phi: trajectory.orientation (n = 3: the wrist point is
    h - l3 (cos phi, sin phi)), margin: simulation.singularity_margin. Returns (c2 (B, P): cos q2,
    unreachable (B, P): |c2| > 1, singular (B, P): reachable but |sin q2| < margin).
    """
    points = np.asarray(points, float)
    lengths = np.asarray(lengths, float)
    if lengths.shape[1] == 3:
        points = points - lengths[:, None, 2:3] * np.array([math.cos(phi), math.sin(phi)])
    l1, l2 = lengths[:, None, 0], lengths[:, None, 1]
    c2 = (np.sum(points**2, axis=-1) - l1**2 - l2**2) / (2 * l1 * l2)
    out = np.abs(c2) > 1.0
    s2 = np.sqrt(np.clip(1.0 - c2**2, 0.0, None))
    return c2, out, ~out & (s2 < margin)


def implausible(cfg: Any, scenarios: Mapping[str, Any] | None = None, size: int = 1, window_in_run: bool = True) -> list[Flag]:
    """The plausibility rules (module docstring) for `size` scenarios of `cfg`, each key taken from
    `scenarios` ({dotted key: (B,) or (B, k)}) where given, else from the config. Returns the
    rules that reject at least one scenario, in the order a single run reports them.

    window_in_run: apply the rule "a payload starts inside the run". Batches pass False: a sweep
    shortened below its base config's payload window is a payload-free sweep, which the sweep
    says in a warning line (its extreme-value check runs load_config's rules) rather than by
    flagging every scenario."""
    scenarios = scenarios or {}
    n = cfg.n_links

    def per(key: str, width: int) -> np.ndarray:
        if key in scenarios:
            a = np.asarray(scenarios[key], float).reshape(size, -1)
            return np.broadcast_to(a, (size, width)) if a.shape[1] == 1 else a
        return np.broadcast_to(np.asarray(cfg.get(key), float).reshape(1, -1), (size, width))

    flags: list[Flag] = []

    def rule(mask: np.ndarray, key: str, reason: str) -> None:
        mask = np.asarray(mask, bool).reshape(size)
        if mask.any():
            flags.append(Flag(mask, key, reason))

    for key, (lo, hi) in PLAUSIBLE_RANGE.items():
        width = int(np.size(cfg.get(key)))  # a scalar key 1, a per-joint key n
        v = per(key, width)
        rule(((v < lo) | (v > hi)).any(axis=1), key, f"outside the plausible range [{lo:g}, {hi:g}] (a unit slip or a typo?)")
    mass, t_on, t_off = per("payload.mass", 1)[:, 0], per("payload.t_on", 1)[:, 0], per("payload.t_off", 1)[:, 0]
    duration = float(cfg["simulation"]["duration"])
    rule(t_off < t_on, "payload.t_off", "before payload.t_on")
    rule((mass > 0) & (t_off == t_on), "payload.t_off", "the same as payload.t_on: the payload window is empty")
    rule((mass > 0) & (t_on >= duration) & (t_off > t_on) & window_in_run, "payload.t_on", f"at or after the end of the run (simulation.duration = {duration:g} s): the payload never rides")
    com, lengths = per("robot.link_com", n), per("robot.link_lengths", n)
    rule((com < 0).any(axis=1), "robot.link_com", "negative: the centre of mass must lie on its link")
    rule((com > lengths).any(axis=1), "robot.link_com", "beyond its link (robot.link_lengths): the centre of mass must lie on its link")
    start, wall = per("trajectory.start", 2), per("wall.position", 1)[:, 0]
    margin = float(cfg["simulation"]["singularity_margin"])
    _, unreachable, singular = reach(start[:, None, :], lengths, float(cfg["trajectory"]["orientation"]), margin)
    rule(unreachable[:, 0], "trajectory.start", "out of the arm's reach")
    rule(singular[:, 0], "trajectory.start", "within simulation.singularity_margin of a singular pose")
    rule(start[:, 0] > wall, "trajectory.start",
         "inside the wall (x beyond wall.position): the contact force at t = 0 would be wall.stiffness x the penetration")
    return flags


def mode_keys(what: str, kind: str) -> str:
    """The input keys behind a fastest-mode description of fatjax.config.load.fastest_mode."""
    if what == "wall stiffness":
        return "wall.stiffness (against the lightest robot.link_masses)"
    if what.startswith("current loop"):
        return f"motor.inductance / motor.resistance (with {kind}.Kc)"
    if what.startswith("velocity loop"):
        return f"{kind}.Kd against the last link's robot.link_inertias / robot.link_masses (with {kind}.Kc)"
    return f"the {kind} gains ({what})"
