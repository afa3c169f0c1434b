"""Figures like the paper's Figs 1-6, from recorded trajectories (matplotlib, Agg backend)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

Traj = Mapping[str, np.ndarray]


def save_figure(fig: plt.Figure, path: Path) -> Path:
    """tight_layout, write `path` as PNG at 110 dpi (atomically: fatjax.util.io), close the figure; returns path
    (every figure of fatjax goes through here)."""
    from fatjax.util.io import atomic_savefig

    try:
        fig.tight_layout()
        atomic_savefig(fig, path, dpi=110, format="png")
    finally:
        plt.close(fig)
    return Path(path)


def _shade_payload(ax: plt.Axes, traj: Traj) -> None:
    on = traj["payload_on"].astype(bool)
    if on.any():
        t = traj["t"]
        ax.axvspan(t[on][0], t[on][-1], color="0.9", zorder=0, label="payload on")


def path_figure(runs: Sequence[tuple[str, Traj]], wall_x: float, title: str, path: Path) -> Path:
    """Fig 1 style: end-effector path h against h_d and the target impedance h_t, with the wall."""
    fig, ax = plt.subplots(figsize=(5.5, 5))
    first = runs[0][1]
    ax.plot(first["h_desired"][:, 0], first["h_desired"][:, 1], "k--", lw=1, label="desired $h_d$")
    for label, tr in runs:
        ax.plot(tr["h_target"][:, 0], tr["h_target"][:, 1], ":", lw=1.2, label=f"target $h_t$ ({label})")
        ax.plot(tr["h"][:, 0], tr["h"][:, 1], lw=1.4, label=f"actual $h$ ({label})")
    ax.axvline(wall_x, color="tab:brown", lw=3, alpha=0.6, label="wall")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title)
    ax.legend(fontsize=7, loc="best")
    return save_figure(fig, path)


def time_figure(
    runs: Sequence[tuple[str, Traj]], keys: Sequence[tuple[str, str]], ylabel: str, title: str, path: Path, axes: int = 2
) -> Path:
    """One panel per axis/joint: for each run, each (key, label) of keys against time."""
    fig, axs = plt.subplots(axes, 1, figsize=(7, 2.4 * axes), sharex=True, squeeze=False)
    for i in range(axes):
        ax = axs[i, 0]
        _shade_payload(ax, runs[0][1])
        for label, tr in runs:
            for key, klabel in keys:
                y = tr[key]
                y = y[:, i] if y.ndim == 2 else y
                ax.plot(tr["t"], y, lw=1.1, label=f"{klabel} ({label})" if len(runs) > 1 else klabel)
        ax.set_ylabel(f"{ylabel} {i + 1}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    axs[-1, 0].set_xlabel("t [s]")
    axs[0, 0].set_title(title)
    return save_figure(fig, path)


def simulation_figure_names(name: str, controller: str) -> list[str]:
    """The file names simulation_figures writes (checked before a run: fatjax.util.io.check_output_dir)."""
    return [f"{name}_{controller}_{p}.png" for p in _figure_parts(controller)]


def _figure_parts(controller: str) -> list[str]:
    from fatjax.controllers import registry

    estimates = registry.get(controller).estimates if controller in registry.REGISTRY else ()
    return ["path", "force", "current", "voltage", *(e for e in ("xi", "f") if e in estimates)]


def simulation_figures(traj: Traj, wall_x: float, name: str, out: Path, controller: str) -> list[Path]:
    """The six figures of one run (Figs 1-6 of the paper); `name` goes into titles and file names
    (simulation_figure_names)."""
    from fatjax.util.io import check_output_dir

    out = check_output_dir(out, "out", simulation_figure_names(name, controller))
    out.mkdir(parents=True, exist_ok=True)
    runs = [(controller, traj)]
    f = {p: out / n for p, n in zip(_figure_parts(controller), simulation_figure_names(name, controller), strict=True)}
    files = [
        path_figure(runs, wall_x, f"Task-space tracking — {name}, {controller}", f["path"]),
        time_figure(runs, [("force", "$F_{ext}$")], "force [N], axis", f"Contact force — {name}, {controller}", f["force"], axes=1),
        time_figure(runs, [("current", "$I$"), ("current_ref", "$I_d$")], "current [A], motor", f"Current tracking — {name}, {controller}", f["current"]),
        time_figure(runs, [("voltage", "$u$")], "voltage [V], motor", f"Motor voltages — {name}, {controller}", f["voltage"]),
    ]
    if "xi" in f:
        files.append(time_figure(runs, [("xi_true", r"true $\Xi$"), ("xi_hat", r"estimate $\hat\Xi$")], r"$\Xi$ [m/s$^2$], axis", f"Lumped uncertainty Xi — {name}, {controller}", f["xi"]))
    if "f" in f:
        files.append(time_figure(runs, [("f_true", "true $f$"), ("f_hat", r"estimate $\hat f$")], "f [V], motor", f"Current-loop term f — {name}, {controller}", f["f"]))
    return files
