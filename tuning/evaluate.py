"""`fatjax-tune evaluate CONFIG --out DIR`: the shipped job's wall time and its held-out ratio.

It runs `python -m tuning CONFIG --out DIR` (the shipped job, its default method and budget) in a
fresh process with JAX's persistent compilation cache off (FATJAX_CACHE_DIR=off: a cold cache, so
the wall time includes every compilation), then evaluates the tuned gains (DIR/best_gains.toml)
and the config's own gains on HELD_OUT: a fixed, seeded set of scenarios that no config samples —
other payload windows, masses and wall stiffnesses — and prints

    held-out mean mse_task, tuned / config gains; largest per-scenario peak-voltage ratio; the scenarios
    that diverge with the tuned gains and not with the config's; job wall s

each against its target (TARGETS), met or NOT met. The ratios are taken over the scenarios that run
with both sets of gains, so a tuned set that diverges somewhere is judged by the divergence count
instead (no tuned-only divergence allowed). The judgement runs on the job's own grid, and its figures
are printed again, with no verdict, from a grid whose steps are FINE_SCALE times as long, with how far
each set's mse_task moved between the two: whether the grid or the controller decided. Writes
DIR/evaluate.json (atomically).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from fatjax.config.load import Config

# Held-out scenarios: wider than every shipped [tune.dist] (payload 0-4 kg on 0.8-1.5 s, stiffness
# 1e3-2e4 N/m) and with the payload window itself moved. Fixed here, so the judgement cannot drift with a config.
HELD_OUT: dict[str, Any] = {
    "payload.mass": {"kind": "uniform", "low": 0.5, "high": 5.0},
    "payload.t_on": {"kind": "uniform", "low": 0.4, "high": 1.0},
    "payload.t_off": {"kind": "uniform", "low": 1.2, "high": 1.8},
    "wall.stiffness": {"kind": "uniform", "low": 500.0, "high": 30000.0},
}
HELD_OUT_SAMPLES = 16
HELD_OUT_SEED = 2019
TARGETS = {"mse_task_ratio": 0.1, "max_peak_voltage_ratio": 1.1, "wall_s": 20.0, "diverged_only_tuned": 0}


FINE_SCALE = 0.125  # the check grid: every step of the job's grid about an eighth as long (TimeGrid.scaled)


def _judged(m0: Any, m1: Any, scen: dict[str, Any]) -> dict[str, Any]:
    """The held-out figures of one grid from the config gains' metrics m0 and the tuned gains' m1 (B,)."""
    d0, d1 = np.asarray(m0.diverged, bool), np.asarray(m1.diverged, bool)
    live = ~(d0 | d1)
    mse0, mse1 = np.asarray(m0.mse_task)[live], np.asarray(m1.mse_task)[live]
    with np.errstate(divide="ignore", invalid="ignore"):
        peak = np.asarray(m1.peak_voltage)[live] / np.asarray(m0.peak_voltage)[live]
    return {
        "mse_task_initial": float(mse0.mean()) if live.any() else math.nan,
        "mse_task_tuned": float(mse1.mean()) if live.any() else math.nan,
        "mse_task_ratio": float(mse1.mean() / mse0.mean()) if live.any() and mse0.mean() > 0 else math.nan,
        "max_peak_voltage_ratio": float(peak.max()) if peak.size else math.nan,
        "diverged_initial": int(d0.sum()), "diverged_tuned": int(d1.sum()),
        "diverged_only_tuned": int((d1 & ~d0).sum()),
        "diverged_only_tuned_scenarios": [
            {"divergence_time_s": float(np.asarray(m1.divergence_time)[i]), **{k: float(np.asarray(v)[i]) for k, v in scen.items()}}
            for i in np.flatnonzero(d1 & ~d0)
        ],
    }


def _grid_change(coarse: Any, fine: Any) -> float:
    """The largest relative change of mse_task between two grids' metrics, over the scenarios neither diverges on."""
    live = ~(np.asarray(coarse.diverged, bool) | np.asarray(fine.diverged, bool))
    a, b = np.asarray(coarse.mse_task)[live], np.asarray(fine.mse_task)[live]
    return float(np.max(np.abs(a / b - 1.0))) if live.any() else math.nan


def held_out(pb_config: Config, best_gains: dict[str, Any], samples: int = HELD_OUT_SAMPLES, seed: int = HELD_OUT_SEED,
             fine_scale: float | None = FINE_SCALE) -> dict[str, Any]:
    """The tuned gains against the config's gains on HELD_OUT: mean mse_task (and its ratio), the largest
    per-scenario peak-voltage ratio (both over the scenarios neither set diverges on), the diverged counts
    and those that diverge with the tuned gains only, with their times (s) and scenario values.
    best_gains: {gain: value(s)}.

    Every scenario runs on the config's grid, as the job's did, though the grid was made for the config's
    own plant and gains (its anchors at the config's payload switches and, with contact events, at the
    config's own contacts; its largest step from the config's fastest mode). So the same figures are taken
    again on the grid with every step fine_scale times as long ("fine", with its step count; each figure
    over the scenarios that survive on that grid), with the largest relative change of each set's mse_task
    between the two grids over the scenarios neither grid diverges on ("grid_change_initial",
    "grid_change_tuned"): what the grid, not the controller, decided. None skips it, and so does a finer
    grid beyond the step budget (fatjax.runs.memory's "steps": "fine" is then None, "fine_skipped" says why)."""
    import dataclasses

    import jax.numpy as jnp

    from fatjax.config.load import build, use_precision
    from fatjax.runs.memory import limit
    from fatjax.sim.grid import TimeGrid
    from fatjax.studies.sweep import parse_distributions, sample
    from tuning.objective import initial_theta
    from tuning.spec import parse_tune
    from tuning.train import make_evaluator

    use_precision(pb_config)
    spec = parse_tune(pb_config)
    params, static = build(pb_config, save_every=0)
    scen = {k: jnp.asarray(v) for k, v in sample(parse_distributions(HELD_OUT, where="held-out"), samples, seed).items()}
    ones = jnp.ones(samples)
    theta0 = initial_theta(params, spec)
    theta = {k: jnp.log(jnp.asarray(best_gains[k], dtype=float)).reshape(jnp.shape(theta0[k])) for k in spec.gains}

    def metrics(st: Any) -> tuple[Any, Any]:
        evaluate = make_evaluator(st, spec)
        return evaluate(theta0, params, scen, ones)[1][1], evaluate(theta, params, scen, ones)[1][1]

    m0, m1 = metrics(static)
    out = {"scenarios": HELD_OUT, "samples": samples, "seed": seed, "steps": static.n_steps, **_judged(m0, m1, scen)}
    if fine_scale is not None:
        g = static.grid
        grid = TimeGrid.uniform(g.dt_max * fine_scale, g.duration) if g.is_uniform else g.scaled(fine_scale)
        fine = dataclasses.replace(static, grid=grid)
        if fine.n_steps > limit("steps"):  # the job's grid passed the budget; its finer copy need not
            out["fine"], out["fine_skipped"] = None, f"{fine.n_steps} steps, beyond the limit {limit('steps'):.4g} on steps"
            return out
        f0, f1 = metrics(fine)
        out["fine"] = {"scale": fine_scale, "steps": fine.n_steps, **_judged(f0, f1, scen)}
        out["grid_change_initial"], out["grid_change_tuned"] = _grid_change(m0, f0), _grid_change(m1, f1)
    return out


def run_shipped_job(config_path: str, out: Path, overrides: list[str]) -> float:
    """Run `python -m tuning CONFIG --out OUT [--set ...]` with a cold compilation cache; its wall seconds
    (process start to exit, compilation and output writing included). A failure raises RuntimeError with its last line."""
    cmd = [sys.executable, "-m", "tuning", config_path, "--out", str(out)]
    for o in overrides:
        cmd += ["--set", o]
    env = {**os.environ, "FATJAX_CACHE_DIR": "off"}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise RuntimeError(f"the shipped job failed (exit {proc.returncode}): {tail}")
    return wall


def evaluate_lines(r: dict[str, Any]) -> list[str]:
    def verdict(ok: bool) -> str:
        return "met" if ok else "NOT met"

    from tuning.report import timing_line

    t = TARGETS
    job = r.get("job_timing")
    only = r["held_out"].get("diverged_only_tuned", 0)
    return [
        f"shipped job: {r['command']}: {r['wall_s']:.1f} s wall from a cold cache, compilation included "
        f"(target ≤ {t['wall_s']:g} s: {verdict(r['wall_s'] <= t['wall_s'])})",
        *([f"  of which, inside the job: {timing_line(job)}; imports and outputs {r['wall_s'] - job['total_s']:.0f} s"] if job else []),
        f"held-out ({r['held_out']['samples']} scenarios in no config, seed {r['held_out']['seed']}): mean mse_task tuned / config gains "
        f"{r['held_out']['mse_task_ratio']:.4g} (target ≤ {t['mse_task_ratio']:g}: {verdict(r['held_out']['mse_task_ratio'] <= t['mse_task_ratio'])}); "
        f"largest peak-voltage ratio {r['held_out']['max_peak_voltage_ratio']:.4g} (target ≤ {t['max_peak_voltage_ratio']:g}: "
        f"{verdict(r['held_out']['max_peak_voltage_ratio'] <= t['max_peak_voltage_ratio'])}); diverged "
        f"{r['held_out']['diverged_tuned']} tuned, {r['held_out']['diverged_initial']} config gains, "
        f"{only} with the tuned gains only (target ≤ {t['diverged_only_tuned']}: {verdict(only <= t['diverged_only_tuned'])})",
        *_divergence_lines(r["held_out"]),
        *_fine_lines(r["held_out"]),
    ]


def _divergence_lines(h: dict[str, Any], where: str = "") -> list[str]:
    """A line per scenario of h that diverged with the tuned gains only; `where` names the grid ("" the job's)."""
    return [f"  {where}diverged with the tuned gains only, at t = {d['divergence_time_s']:.4g} s: "
            + ", ".join(f"{k} = {v:.6g}" for k, v in d.items() if k != "divergence_time_s")
            for d in h.get("diverged_only_tuned_scenarios", [])]


def _fine_lines(h: dict[str, Any]) -> list[str]:
    """The check on the finer grid (held_out's "fine"): its figures, no verdict, and how far each set's mse_task moved."""
    f = h.get("fine")
    if f is None:
        return [f"  check on a finer grid skipped: {h['fine_skipped']}"] if h.get("fine_skipped") else []
    return [
        f"  check, no verdict: the same scenarios on a grid {1 / f['scale']:g}x finer ({f['steps']} steps against {h['steps']}): "
        f"mse_task ratio {f['mse_task_ratio']:.4g}, largest peak-voltage ratio {f['max_peak_voltage_ratio']:.4g}, diverged "
        f"{f['diverged_tuned']} tuned, {f['diverged_initial']} config gains, {f['diverged_only_tuned']} with the tuned gains only; "
        f"the largest relative difference of a scenario's mse_task between the grids {h['grid_change_tuned']:.1e} (tuned), "
        f"{h['grid_change_initial']:.1e} (config gains)",
        *_divergence_lines(f, "on the finer grid, "),
    ]


def evaluate(config: Config, config_path: str, out: Path, overrides: list[str]) -> dict[str, Any]:
    """Run the shipped job into `out`, judge its gains on HELD_OUT; returns (and writes) evaluate.json's dict."""
    import tomllib

    from fatjax.util.io import atomic_write_text, json_safe
    from fatjax.util.xla import codegen_summary

    print(f"evaluate: running the shipped job (python -m tuning {config_path} --out {out}) from a cold cache ...", file=sys.stderr, flush=True)
    wall = run_shipped_job(config_path, out, overrides)
    print(f"evaluate: the job took {wall:.1f} s; judging its gains on {HELD_OUT_SAMPLES} held-out scenarios, on the job's grid "
          f"and on one {1 / FINE_SCALE:g}x finer ...", file=sys.stderr, flush=True)
    table = tomllib.loads((out / "best_gains.toml").read_text())
    kind = config["controller"]["kind"]
    report = json.loads((out / "report.json").read_text())
    r = {
        "command": "fatjax-tune " + " ".join([config_path, "--out", str(out), *(f"--set {o}" for o in overrides)]),
        "wall_s": wall,
        "method": report["method"],
        "codegen": codegen_summary(),  # the job's process inherits this one's XLA_FLAGS
        "stages": report.get("stages"),  # the job's RK stage layout (its held-out evaluation here runs inline)
        "job_timing": report.get("timing"),
        "held_out": held_out(config, table[kind]),
        "targets": TARGETS,
    }
    atomic_write_text(out / "evaluate.json", json.dumps(json_safe(r), indent=2) + "\n")
    return r
