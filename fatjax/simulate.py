"""One scenario from a Config to plain numbers and arrays: the user-facing wrapper of rollout."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import jax
import numpy as np

from fatjax.config import Config, build
from fatjax.metrics import METRIC_NAMES
from fatjax.rollout import rollout


def use_precision(cfg: Config) -> None:
    """Switch JAX to float64 when the config asks for it (simulation.precision, default float64).

    This flips JAX's global x64 flag once; arrays built afterwards are float64.
    """
    if cfg["simulation"]["precision"] == "float64" and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)


@dataclasses.dataclass(frozen=True)
class SimResult:
    """metrics: {name: float | bool}; trajectory: {name: ndarray with leading time axis}."""

    metrics: dict[str, Any]
    trajectory: dict[str, np.ndarray]
    config: Config

    def save(self, out: str | Path) -> list[Path]:
        """Write metrics.json and trajectory.npz into directory `out`; returns the paths."""
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        mpath, tpath = out / "metrics.json", out / "trajectory.npz"
        mpath.write_text(json.dumps(json_safe(self.metrics), indent=2) + "\n")
        np.savez_compressed(tpath, **self.trajectory)
        return [mpath, tpath]


def json_safe(obj: Any) -> Any:
    """Replace non-finite floats with None (JSON has no inf/NaN)."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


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
    use_precision(config)
    params, static = build(config)
    res = rollout(params, static)
    traj = {k: np.asarray(v) for k, v in res.trajectory._asdict().items()}
    m = config["motor"]
    t = traj["t"]
    did = np.gradient(traj["current_ref"], t, axis=0) if t.size > 1 else np.zeros_like(traj["current_ref"])
    traj["f_true"] = np.asarray(m["inductance"]) * did + np.asarray(m["resistance"]) * traj["current"] + np.asarray(m["back_emf"]) * traj["qd"]
    return SimResult(metrics_dict(res.metrics), traj, config)
