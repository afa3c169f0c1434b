"""A sweep's outputs: the statistics (summarize, summary, format_summary), scenarios.csv, summary.json
and the figures (write_outputs; output_names, the files it writes)."""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fatjax.runs.batch import INFEASIBLE
from fatjax.sim.metrics import METRIC_NAMES
from fatjax.studies.sweep.run import SweepResult
from fatjax.studies.sweep.spec import SweepSpec

# The metrics summarize reports statistics of (the divergence flag and time are counted instead).
SUMMARY_METRICS = tuple(m for m in METRIC_NAMES if m not in ("diverged", "divergence_time"))


def value_columns(values: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Flatten sampled values into CSV columns: "key" for scalar draws, "key[i]" per entry otherwise."""
    cols = {}
    for key in sorted(values):
        a = values[key]
        if a.ndim == 1:
            cols[key] = a
        else:
            for i in range(a.shape[1]):
                cols[f"{key}[{i}]"] = a[:, i]
    return cols


def summarize(metrics: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Per-metric statistics over the scenarios that neither diverged nor were infeasible (and finite values only).

    Returns {"scenarios", "diverged", "fraction_diverged", "infeasible", "fraction_infeasible",
    "metrics": {name: {"count", "mean", "std", "p5", "p50", "p95", "max"} or None when no value
    qualifies}}. std is the population std.
    """
    div = np.asarray(metrics["diverged"], bool)
    inf = np.asarray(metrics.get(INFEASIBLE, np.zeros_like(div)), bool)
    n = int(div.size)
    out: dict[str, Any] = {
        "scenarios": n, "diverged": int(div.sum()), "fraction_diverged": float(div.mean()) if n else 0.0,
        "infeasible": int(inf.sum()), "fraction_infeasible": float(inf.mean()) if n else 0.0,
    }
    stats = {}
    for name in SUMMARY_METRICS:
        v = np.asarray(metrics[name], float)[~(div | inf)]
        v = v[np.isfinite(v)]
        if v.size == 0:
            stats[name] = None
            continue
        p5, p50, p95 = np.percentile(v, [5, 50, 95])
        stats[name] = {
            "count": int(v.size), "mean": float(v.mean()), "std": float(v.std()),
            "p5": float(p5), "p50": float(p50), "p95": float(p95), "max": float(v.max()),
        }
    out["metrics"] = stats
    return out


def _fmt(x: Any) -> str:
    if isinstance(x, (bool, np.bool_)):
        return "True" if x else "False"
    return repr(float(x))


def write_csv(result: SweepResult, path: Path) -> Path:
    """One row per (controller, scenario): its sampled values and its metrics (floats in repr form)."""
    import io

    from fatjax.util.io import atomic_write_text

    cols = value_columns(result.values)
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    names = (*METRIC_NAMES, INFEASIBLE)
    w.writerow(["controller", "scenario", *cols, *names])
    for kind, m in result.metrics.items():
        m = {INFEASIBLE: np.zeros(result.spec.samples, bool), **m}
        for i in range(result.spec.samples):
            w.writerow([kind, i, *(_fmt(c[i]) for c in cols.values()), *(_fmt(m[name][i]) for name in names)])
    return atomic_write_text(path, fh.getvalue())


def summary(result: SweepResult) -> dict[str, Any]:
    s = result.spec
    return {
        "config": result.config.source,
        "samples": s.samples,
        "seed": s.seed,
        "chunk": result.chunk,
        "devices": result.devices,
        "duration": result.config["simulation"]["duration"],
        "distributions": {k: d.describe() for k, d in sorted(s.dists.items())},
        "controllers": {kind: summarize(m) for kind, m in result.metrics.items()},
    }


def _safe_name(col: str) -> str:
    return col.replace("[", "_").replace("]", "").replace(".", "_")


def _counted(m: Mapping[str, np.ndarray]) -> np.ndarray:
    """The scenarios the statistics and figures count: neither diverged nor infeasible."""
    div = np.asarray(m["diverged"], bool)
    return ~(div | np.asarray(m.get(INFEASIBLE, np.zeros_like(div)), bool))


def write_plots(result: SweepResult, out: Path) -> list[Path]:
    """Histograms of mse_task and peak_voltage; mse_task against each sampled column (non-diverged only)."""
    from fatjax.studies.plots import plt, save_figure

    name = Path(result.config.source).stem
    files = []
    for metric, unit in (("mse_task", "m$^2$ s"), ("peak_voltage", "V")):
        fig, ax = plt.subplots(figsize=(6, 4))
        ok = {k: np.asarray(m[metric])[_counted(m)] for k, m in result.metrics.items()}
        allv = np.concatenate([v[np.isfinite(v)] for v in ok.values()])
        bins = np.linspace(allv.min(), allv.max(), 31) if allv.size and allv.max() > allv.min() else 30
        for kind, v in ok.items():
            nd = int((~_counted(result.metrics[kind])).sum())
            ax.hist(v[np.isfinite(v)], bins=bins, alpha=0.55, label=f"{kind} ({nd} diverged or infeasible, excluded)")
        ax.set_xlabel(f"{metric} [{unit}]")
        ax.set_ylabel("scenarios")
        ax.set_title(f"{metric} over {result.spec.samples} scenarios — {name}")
        ax.legend(fontsize=8)
        files.append(save_figure(fig, out / f"hist_{metric}.png"))
    for col, x in value_columns(result.values).items():
        fig, ax = plt.subplots(figsize=(6, 4))
        for kind, m in result.metrics.items():
            ok = _counted(m)
            ax.scatter(x[ok], m["mse_task"][ok], s=8, alpha=0.6, label=kind)
        ax.set_xlabel(col)
        ax.set_ylabel("mse_task [m$^2$ s]")
        ax.set_title(f"mse_task against {col} — {name}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        files.append(save_figure(fig, out / f"mse_task_vs_{_safe_name(col)}.png"))
    return files


def output_names(spec: SweepSpec, plots: bool = True) -> list[str]:
    """The file names write_outputs writes (checked before the sweep runs: fatjax.util.io.check_output_dir)."""
    names = ["scenarios.csv", "summary.json"]
    if plots:
        names += [f"hist_{m}.png" for m in ("mse_task", "peak_voltage")]
        for key in sorted(spec.dists):
            shape = spec.dists[key].shape
            cols = [key] if not shape else [f"{key}[{i}]" for i in range(shape[0])]
            names += [f"mse_task_vs_{_safe_name(c)}.png" for c in cols]
    return names


def write_outputs(result: SweepResult, out: str | Path, plots: bool = True) -> list[Path]:
    """DIR/scenarios.csv, DIR/summary.json and (plots) the figures; returns the paths."""
    from fatjax.util.io import atomic_write_text, check_output_dir, json_safe

    out = check_output_dir(out, "out", output_names(result.spec, plots))
    out.mkdir(parents=True, exist_ok=True)
    files = [write_csv(result, out / "scenarios.csv")]
    files.append(atomic_write_text(out / "summary.json", json.dumps(json_safe(summary(result)), indent=2) + "\n"))
    if plots:
        files += write_plots(result, out)
    return files


def format_summary(summ: Mapping[str, Any], metrics: tuple[str, ...] = ("mse_task", "mse_desired", "peak_voltage", "rms_voltage", "peak_force", "energy")) -> str:
    """A plain-text table per controller of the summary's statistics."""
    lines = []
    head = f"  {'metric':<14}" + "".join(f"{h:>12}" for h in ("mean", "std", "p5", "p50", "p95", "max"))
    for kind, s in summ["controllers"].items():
        infeasible = f", {s['infeasible']} infeasible ({100 * s['fraction_infeasible']:.1f}%)" if s.get("infeasible") else ""
        lines.append(f"{kind}: {s['scenarios']} scenarios, {s['diverged']} diverged ({100 * s['fraction_diverged']:.1f}%){infeasible}, excluded from the statistics")
        lines.append(head)
        for name in metrics:
            st = s["metrics"].get(name)
            if st is None:
                lines.append(f"  {name:<14}" + f"{'-':>12}" * 6)
            else:
                lines.append(f"  {name:<14}" + "".join(f"{st[k]:>12.4g}" for k in ("mean", "std", "p5", "p50", "p95", "max")))
    return "\n".join(lines)
