"""The outputs of `fatjax-identify`: fitted.toml, report.md, report.json, residuals.png (all atomic)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from fatjax.config.load import Config
from fatjax.identify.run import Identification, column_labels, summary
from fatjax.studies.sweep.distributions import combination_text
from fatjax.util.io import atomic_savefig, atomic_write_text, json_safe

OUTPUT_FILES = ("fitted.toml", "report.md", "report.json", "residuals.png")


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.6g}"


def fitted_toml(cfg: Config, ident: Identification, source: str) -> str:
    """A config fragment with the fitted values (vectors completed from the config). Keys with
    an unidentified entry are written as comments: the data do not determine them."""
    spec = ident.problem.spec
    lines = [f"# Fitted by fatjax-identify from {source} (config {cfg.source}); include it in a config:", "#   include = [\"fitted.toml\"]"]
    by_table: dict[str, list[str]] = {}
    for key in spec.keys:
        table, field = key.split(".")
        value: Any = cfg.get(key)
        ok = True
        if isinstance(value, list):
            value = list(value)
            for i, (k, idx) in enumerate(spec.entries):
                if k == key:
                    value[idx] = float(ident.fitted[i])
                    ok &= bool(ident.unc.identified[i])
            text = "[" + ", ".join(f"{v:.12g}" for v in value) + "]"
        else:
            i = spec.entries.index((key, None))
            ok = bool(ident.unc.identified[i])
            text = f"{float(ident.fitted[i]):.12g}"
        line = f"{field} = {text}" if ok else f"# {field} = {text}   # not identified by this record (report.md)"
        by_table.setdefault(table, []).append(line)
    for table, body in by_table.items():
        lines += ["", f"[{table}]", *body]
    return "\n".join(lines) + "\n"


def report_markdown(s: dict[str, Any], source: str, config: str) -> str:
    lines = [
        "# Plant identification", "",
        f"Config `{config}`, data `{source}`: {s['windows']['count']} windows of {s['windows']['length_s']:g} s "
        f"({s['n_residuals']} residuals), {s['iterations']} Levenberg-Marquardt iterations "
        f"({'converged' if s['converged'] else 'iteration limit'}), cost {s['cost']['initial']:.6g} -> {s['cost']['final']:.6g}, "
        f"s = {np.sqrt(s['s2']):.4g} (residual RMS over the stated noise).", "",
        *[f"**{note}**\n" for note in s.get("quality", {}).get("notes", [])],
        "| parameter | config | initial | fitted | standard error | rel. s.e. |", "|---|---|---|---|---|---|",
    ]
    for p in s["parameters"]:
        if p["identified"]:
            lines.append(f"| {p['name']} | {_fmt(p['config'])} | {_fmt(p['initial'])} | {_fmt(p['fitted'])} | "
                         f"{_fmt(p['standard_error'])} | {_fmt(p['relative_standard_error'])} |")
        else:
            lines.append(f"| {p['name']} | {_fmt(p['config'])} | {_fmt(p['initial'])} | not identified ({_fmt(p['fitted'])}) | - | - |")
    lines += ["", "## Identifiability", "",
              "Singular values of the weighted sensitivity matrix d r / d log p (window states eliminated), "
              f"relative to the largest; threshold {s['sv_threshold']:g}:", "",
              "| # | singular value | relative |", "|---|---|---|"]
    for i, (a, b) in enumerate(zip(s["singular_values"], s["singular_values_relative"], strict=True)):
        lines.append(f"| {i} | {a:.4g} | {b:.3g} |")
    lines.append("")
    if s["unidentified_combinations"]:
        lines.append("Combinations the data cannot tell apart (sum of weight x log parameter is undetermined):")
        lines.append("")
        for c in s["unidentified_combinations"]:
            terms = combination_text(c)
            lines.append(f"- relative singular value {c['relative']:.2e}: {terms}")
        lines += ["", "Combinations the data determine (right-singular vectors of the singular values above the threshold; "
                  "standard error of sum of weight x log parameter):", ""]
        for c in s["determined_combinations"]:
            terms = combination_text(c)
            lines.append(f"- s.e. {c['standard_error']:.2e}: {terms}")
    elif all(p["identified"] for p in s["parameters"]):
        lines.append("Every fitted parameter is identified (no singular value below the threshold).")
    else:
        lines.append("No singular value is below the threshold, but the fit is not trusted (see the notes at the top).")
    lines += ["", "## Residual RMS per channel", "", "| channel | RMS | RMS / noise |", "|---|---|---|"]
    for k, v in s["residual_rms"].items():
        lines.append(f"| {k} | {v:.4g} | {s['residual_rms_over_noise'][k]:.4g} |")
    t = s["timing"]
    lines += ["", f"Fit time {t['total_fit_s']:.2f} s (first Jacobian including compilation {t['first_jacobian_incl_compile_s']:.2f} s).", ""]
    return "\n".join(lines)


def residual_figure(ident: Identification, t: np.ndarray):
    """Per matched channel: measured (grey) against replayed (one colour per window), and beside
    it the residual replayed - measured, in the channel's units (where a misfit shows: the two
    traces of the left column overlap at plotting resolution when the fit is good)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    win = ident.problem.windows
    labels = column_labels(ident.problem.spec.channels, ident.problem.n)
    fig, axes = plt.subplots(len(labels), 2, figsize=(13, 1.8 * len(labels)), sharex=True, squeeze=False)
    for j, label in enumerate(labels):
        ax, rax = axes[j, 0], axes[j, 1]
        for w in range(win.t0.size):
            ok = win.index[w] >= 0
            tw = t[win.index[w][ok]]
            color = "C0" if w % 2 == 0 else "C1"
            ax.plot(tw, win.meas[w, ok, j], color="0.6", lw=2.5)
            ax.plot(tw, ident.sim[w, ok, j], lw=1.0, color=color)
            rax.plot(tw, ident.sim[w, ok, j] - win.meas[w, ok, j], lw=0.8, color=color)
        ax.set_ylabel(label, fontsize=8)
        rax.axhline(0.0, color="0.5", lw=0.5)
    axes[0, 0].set_title("measured (grey) and replayed per window (blue/orange)", fontsize=9)
    axes[0, 1].set_title("residual: replayed - measured", fontsize=9)
    axes[-1, 0].set_xlabel("t (s)")
    axes[-1, 1].set_xlabel("t (s)")
    fig.tight_layout()
    return fig


def write_outputs(cfg: Config, ident: Identification, out: Path, data_source: str, t: np.ndarray, extra: dict | None = None) -> dict[str, Any]:
    """Write the four outputs into `out` (checked before the fit); returns report.json's content."""
    import matplotlib.pyplot as plt

    s = summary(ident)
    s["config"], s["data"] = cfg.source, data_source
    if extra:
        s.update(extra)
    # Everything is rendered before the first file is written, so a failure leaves no mix of new
    # and old outputs; each file is then written atomically.
    texts = {
        "fitted.toml": fitted_toml(cfg, ident, data_source),
        "report.json": json.dumps(json_safe(s), indent=2) + "\n",
        "report.md": report_markdown(s, data_source, cfg.source),
    }
    fig = residual_figure(ident, t)
    out.mkdir(parents=True, exist_ok=True)
    try:
        for name, text in texts.items():
            atomic_write_text(out / name, text)
        atomic_savefig(fig, out / "residuals.png", dpi=110)
    finally:
        plt.close(fig)
    return s
