"""One scenario from a Config to plain numbers and arrays: the user-facing wrapper of rollout."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from fatjax.config.load import Config, build, use_precision
from fatjax.sim.metrics import METRIC_NAMES
from fatjax.sim.rollout import rollout


@dataclasses.dataclass(frozen=True)
class SimResult:
    """metrics: {name: float | bool}; trajectory: {name: ndarray with leading time axis}."""

    metrics: dict[str, Any]
    trajectory: dict[str, np.ndarray]
    config: Config

    def save(self, out: str | Path) -> list[Path]:
        """Write metrics.json and trajectory.npz into directory `out` (each atomically); returns the paths."""
        from fatjax.util.io import atomic_savez, atomic_write_text, check_output_dir, json_safe

        out = check_output_dir(out, "out", OUTPUT_FILES)
        out.mkdir(parents=True, exist_ok=True)
        mpath, tpath = out / "metrics.json", out / "trajectory.npz"
        atomic_write_text(mpath, json.dumps(json_safe(self.metrics), indent=2) + "\n")
        atomic_savez(tpath, **self.trajectory)
        return [mpath, tpath]


OUTPUT_FILES = ("metrics.json", "trajectory.npz")
"""What SimResult.save writes into its directory."""


def metrics_dict(metrics: Any) -> dict[str, Any]:
    """Metrics NamedTuple of scalars -> {name: float}, with diverged as bool."""
    out: dict[str, Any] = {}
    for name in METRIC_NAMES:
        v = np.asarray(getattr(metrics, name))
        out[name] = bool(v) if name == "diverged" else float(v)
    return out


def simulate(config: Config) -> SimResult:
    """Run the configured scenario and record its trajectory every simulation.save_every steps.

    The trajectory also carries `f_true`, the true current-loop term f = L I_d' + R I + Kb q'
    (eq 20), with I_d' from a numerical derivative of the recorded I_d.
    """
    from fatjax.runs.memory import check_run, check_trajectory

    check_run(config)  # before any compile: the work budget (steps, basis terms) ...
    check_trajectory(config)  # ... and what will not fit in memory
    use_precision(config)
    params, static = build(config)
    res = rollout(params, static)
    traj = {k: np.asarray(v) for k, v in res.trajectory._asdict().items()}
    m = config["motor"]
    t = traj["t"]
    did = np.gradient(traj["current_ref"], t, axis=0) if t.size > 1 else np.zeros_like(traj["current_ref"])
    traj["f_true"] = np.asarray(m["inductance"]) * did + np.asarray(m["resistance"]) * traj["current"] + np.asarray(m["back_emf"]) * traj["qd"]
    return SimResult(metrics_dict(res.metrics), traj, config)
