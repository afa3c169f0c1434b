"""Figures that overlay both controllers on one scenario (like the paper's Figs 15 and 24), and the
reproduction summary (ours against the paper's numbers). matplotlib, Agg backend; one PNG per figure."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fatjax.studies.plots import Traj, _shade_payload, path_figure, plt, save_figure, time_figure

Runs = Sequence[tuple[str, Traj]]


def norm_figure(runs: Runs, pairs: Sequence[tuple[str, str, str]], title: str, path: Path) -> Path:
    """One panel per (key_a, key_b, label): |a - b| (Euclidean over axes) against time for each run, log y."""
    fig, axs = plt.subplots(len(pairs), 1, figsize=(7, 2.6 * len(pairs)), sharex=True, squeeze=False)
    for ax, (ka, kb, label) in zip(axs[:, 0], pairs, strict=True):
        _shade_payload(ax, runs[0][1])
        for name, tr in runs:
            err = np.linalg.norm(np.asarray(tr[ka]) - np.asarray(tr[kb]), axis=-1)
            ax.semilogy(tr["t"], np.maximum(err, 1e-12), lw=1.1, label=name)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="best")
    axs[-1, 0].set_xlabel("t [s]")
    axs[0, 0].set_title(title)
    return save_figure(fig, path)


COMPARISON_PARTS = ("path", "errors", "force", "voltage")


def comparison_figure_names(name: str) -> list[str]:
    """The file names comparison_figures writes for scenario `name`."""
    return [f"{name}_compare_{p}.png" for p in COMPARISON_PARTS]


def comparison_figures(runs: Runs, wall_x: float, name: str, title: str, out: str | Path) -> list[Path]:
    """Both controllers on scenario `name` (`title` is its printed name): path, tracking and current
    errors, contact force, voltages. Files out/<name>_compare_*.png."""
    from fatjax.util.io import check_output_dir

    out = check_output_dir(out, "out", comparison_figure_names(name))
    out.mkdir(parents=True, exist_ok=True)
    f = {p: out / n for p, n in zip(COMPARISON_PARTS, comparison_figure_names(name), strict=True)}
    who = " vs ".join(label for label, _ in runs)
    case = f"\n{title}: {who}"
    return [
        path_figure(runs, wall_x, f"Task-space tracking{case}", f["path"]),
        norm_figure(
            runs,
            [("h", "h_target", "|h - h_t| [m]"), ("current", "current_ref", "|I - I_d| [A]")],
            f"Task and current tracking errors{case}",
            f["errors"],
        ),
        time_figure(runs, [("force", "$F_{ext}$")], "force [N], axis", f"Contact force{case}", f["force"], axes=1),
        time_figure(runs, [("voltage", "$u$")], "voltage [V], motor", f"Motor voltages{case}", f["voltage"]),
    ]


_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown")


def _controller_index(rows: Sequence[Mapping[str, Any]]) -> list[int]:
    """Each row's controller as an index in order of first appearance (one colour per controller)."""
    order = list(dict.fromkeys(r["controller"] for r in rows))
    return [order.index(r["controller"]) for r in rows]


def summary_figure(rows: Sequence[Mapping[str, Any]], path: str | Path) -> Path:
    """Bars of mse_task per case: the paper's (hatched) beside ours, log scale.

    rows: the `cases` of fatjax.studies.reproduce.build_report (scenario, controller, paper, ours).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    labels = [f"{r['scenario']}\n{r['controller']}" for r in rows]
    paper = [r["paper"]["mse_task"] if r["paper"]["mse_task"] is not None else np.nan for r in rows]
    ours = [r["ours"]["mse_task"] for r in rows]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(rows)), 4.2))
    ax.bar(x - 0.2, paper, 0.4, label="paper", color="0.75", hatch="//", edgecolor="0.3")
    ax.bar(x + 0.2, ours, 0.4, label="ours", color=[_COLORS[i % len(_COLORS)] for i in _controller_index(rows)])
    ax.set_yscale("log")
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_ylabel(r"mse_task = $\frac{1}{2}\int |h - h_t|^2 dt$ [m$^2$ s]")
    ax.set_title("mse_task per case, paper vs ours\n(the standard controller is a reconstruction, docs/model.md §11)")
    ax.grid(alpha=0.3, axis="y", which="both")
    ax.legend(fontsize=8)
    return save_figure(fig, path)
