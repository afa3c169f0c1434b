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
instead (no tuned-only divergence allowed). Writes DIR/evaluate.json (atomically).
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


def held_out(pb_config: Config, best_gains: dict[str, Any], samples: int = HELD_OUT_SAMPLES, seed: int = HELD_OUT_SEED) -> dict[str, Any]:
    """The tuned gains against the config's gains on HELD_OUT: mean mse_task (and its ratio), the largest
    per-scenario peak-voltage ratio (both over the scenarios neither set diverges on), the diverged counts
    and those that diverge with the tuned gains only, with their times (s) and scenario values.
    best_gains: {gain: value(s)}."""
    import jax.numpy as jnp

    from fatjax.config.load import build, use_precision
    from fatjax.studies.sweep import parse_distributions, sample
    from tuning.objective import initial_theta
    from tuning.spec import parse_tune
    from tuning.train import make_evaluator

    use_precision(pb_config)
    spec = parse_tune(pb_config)
    params, static = build(pb_config, save_every=0)
    scen = {k: jnp.asarray(v) for k, v in sample(parse_distributions(HELD_OUT, where="held-out"), samples, seed).items()}
    evaluate = make_evaluator(static, spec)
    ones = jnp.ones(samples)
    theta0 = initial_theta(params, spec)
    theta = {k: jnp.log(jnp.asarray(best_gains[k], dtype=float)).reshape(jnp.shape(theta0[k])) for k in spec.gains}
    m0 = evaluate(theta0, params, scen, ones)[1][1]
    m1 = evaluate(theta, params, scen, ones)[1][1]
    d0, d1 = np.asarray(m0.diverged, bool), np.asarray(m1.diverged, bool)
    live = ~(d0 | d1)
    mse0, mse1 = np.asarray(m0.mse_task)[live], np.asarray(m1.mse_task)[live]
    with np.errstate(divide="ignore", invalid="ignore"):
        peak = np.asarray(m1.peak_voltage)[live] / np.asarray(m0.peak_voltage)[live]
    return {
        "scenarios": HELD_OUT, "samples": samples, "seed": seed,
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
        *(f"  diverged with the tuned gains only, at t = {d['divergence_time_s']:.4g} s: "
          + ", ".join(f"{k} = {v:.6g}" for k, v in d.items() if k != "divergence_time_s")
          for d in r["held_out"].get("diverged_only_tuned_scenarios", [])),
    ]


def evaluate(config: Config, config_path: str, out: Path, overrides: list[str]) -> dict[str, Any]:
    """Run the shipped job into `out`, judge its gains on HELD_OUT; returns (and writes) evaluate.json's dict."""
    import tomllib

    from fatjax.util.io import atomic_write_text, json_safe
    from fatjax.util.xla import codegen_summary

    wall = run_shipped_job(config_path, out, overrides)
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
