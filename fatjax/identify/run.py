"""One identification from a config, its [identify] spec and a record: windows, fit, uncertainty."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from fatjax.config.load import Config, ConfigError, build
from fatjax.identify.data import Record
from fatjax.identify.fit import (
    Data,
    FitResult,
    Structure,
    Uncertainty,
    from_z,
    levenberg_marquardt,
    make_data,
    residuals,
    to_z,
    uncertainty,
)
from fatjax.identify.replay import Windows, channel_columns, cut_windows, substeps_for
from fatjax.identify.spec import STATE_CHANNELS, IdentifySpec


class Problem(NamedTuple):
    """Everything the fit needs, built without compiling anything."""

    spec: IdentifySpec
    windows: Windows
    structure: Structure
    data: Data
    n: int


class Identification(NamedTuple):
    """fitted: (P,) in the keys' units; fit, unc: FitResult, Uncertainty; sim: (W, K + 1, C)
    simulated channels at the optimum (unweighted); rms: {column label: residual RMS in the
    channel's units}; rms_norm: the same divided by the stated noise; wall_s: whole fit (s)."""

    problem: Problem
    fitted: np.ndarray
    fit: FitResult
    unc: Uncertainty
    sim: np.ndarray
    rms: dict[str, float]
    rms_norm: dict[str, float]
    wall_s: float
    quality: dict[str, Any] | None = None  # fatjax.identify.quality.judge: misfit, parameters on a bound, notes


def needed_channels(spec: IdentifySpec) -> tuple[str, ...]:
    """The record must hold the state (window starts), the voltage (input) and every matched channel."""
    return tuple(dict.fromkeys((*STATE_CHANNELS, "voltage", *spec.channels)))


def make_problem(cfg: Config, spec: IdentifySpec, rec: Record) -> Problem:
    """Windows and arrays of a fit (ConfigError for a window too short for the record)."""
    n = cfg.n_links
    win = cut_windows(rec, spec.channels, dict(spec.noise), spec.window, n)
    if not spec.free_initial:
        # Each window starts from the measured state, so the state channels' first residual is
        # exactly zero: weight 0 there, so it is not counted as data in the degrees of freedom.
        first = np.array([c in STATE_CHANNELS for c, _ in channel_columns(spec.channels, n)])
        weight = win.weight.copy()
        weight[:, 0, first] = 0.0
        win = win._replace(weight=weight)
    params, _ = build(cfg, fitted=False)  # the parameters only: no grid fit
    from fatjax.runs.memory import check_limit

    substeps = substeps_for(win, spec.max_step)  # unrolled when traced: bounded before anything compiles
    check_limit("substeps", substeps, "identify.max_step", f"the record's longest interval {float(np.max(win.h)):.3g} s needs RK4 sub-steps per interval:")
    st = Structure(spec.entries, spec.channels, substeps, spec.free_initial, spec.voltage)
    return Problem(spec, win, st, make_data(params, spec, win), n)


def column_labels(channels: tuple[str, ...], n: int) -> list[str]:
    return [f"{c}[{j}]" if c != "force" else "force[x]" for c, j in channel_columns(channels, n)]


def identify(problem: Problem, progress: Callable[[str], None] | None = None, initial: np.ndarray | None = None) -> Identification:
    """Fit the problem from spec.initial (or `initial`, (P,) in the keys' units)."""
    start = time.perf_counter()
    spec, win, st, data = problem.spec, problem.windows, problem.structure, problem.data
    p0 = spec.initial if initial is None else np.asarray(initial, float)
    z0 = to_z(p0, spec.lower, spec.upper)
    X0 = win.x0
    if st.free_initial:
        # Stage 1 moves only the window states, the constants held at their initial guess: the
        # measured states are noisy, and in contact a few millimetres of position noise is a large
        # force error; settling the states first (W independent small problems) keeps the joint
        # fit out of the slow, kinked region of the wall's force law.
        first = levenberg_marquardt(st, data, z0, win.x0, spec.iterations, spec.tolerance, progress, label="states ",
                                    states_only=True)
        X0 = first.X
    res = levenberg_marquardt(st, data, z0, X0, spec.iterations, spec.tolerance, progress)
    if st.free_initial:
        res = res._replace(history=first.history + res.history, compile_s=first.compile_s, wall_s=first.wall_s + res.wall_s)
    if not np.isfinite(res.cost):  # else the covariance's eigen-solve fails with a traceback
        c0 = res.history[0]["cost"] if res.history else res.cost
        where = "at the initial parameters" if not np.isfinite(c0) else "after the fit"
        raise ConfigError(f"identify: the residuals against the record are not finite {where} (cost {c0:.3g} at the start); "
                          "the record's values are beyond what the model replays: check its channels' units and magnitudes")
    unc = uncertainty(res, spec, st.free_initial, win.x0.shape[0], win.x0.shape[1])
    fitted = np.exp(from_z(res.z, np.log(spec.lower), np.log(spec.upper)))
    r = np.asarray(residuals(st, data, jnp.asarray(res.z), jnp.asarray(res.X))).reshape(win.weight.shape)
    w = win.weight
    with np.errstate(divide="ignore", invalid="ignore"):
        sim = win.meas + np.where(w > 0, r / np.where(w > 0, w, 1.0), 0.0)
    valid = w > 0
    rms, rms_norm = {}, {}
    for j, label in enumerate(column_labels(spec.channels, problem.n)):
        m = valid[:, :, j]
        err = (sim - win.meas)[:, :, j][m]
        rms[label] = float(np.sqrt(np.mean(err**2)))
        rms_norm[label] = float(np.sqrt(np.mean(r[:, :, j][m] ** 2)))
    from fatjax.identify.quality import judge

    return judge(Identification(problem, fitted, res, unc, sim, rms, rms_norm, time.perf_counter() - start))[0]


def summary(ident: Identification) -> dict[str, Any]:
    """The report's numbers as plain Python (report.json)."""
    spec, unc, res = ident.problem.spec, ident.unc, ident.fit
    params = []
    for i, name in enumerate(spec.names):
        ok = bool(unc.identified[i])
        params.append({
            "name": name, "key": spec.entries[i][0], "index": spec.entries[i][1],
            "config": float(spec.config_values[i]), "initial": float(spec.initial[i]),
            "fitted": float(ident.fitted[i]), "identified": ok,
            "standard_error": float(unc.se[i]) if ok else None,
            "relative_standard_error": float(unc.se_log[i]) if ok else None,
            "lower": float(spec.lower[i]), "upper": float(spec.upper[i]),
        })
    combos = []
    for k in unc.unidentified:
        v = unc.vectors[:, k]
        v = v * np.sign(v[np.argmax(np.abs(v))])
        combos.append({
            "singular_value": float(unc.singular[k]),
            "relative": float(unc.singular[k] / unc.singular[0]) if unc.singular[0] > 0 else 0.0,
            "log_weights": {spec.names[i]: float(v[i]) for i in range(len(v)) if abs(v[i]) >= 1e-3},
        })
    determined = []
    for k in range(len(unc.singular)):
        if k in unc.unidentified or unc.singular[k] <= 0:
            continue
        v = unc.vectors[:, k]
        v = v * np.sign(v[np.argmax(np.abs(v))])
        determined.append({
            "singular_value": float(unc.singular[k]),
            "standard_error": float(np.sqrt(unc.s2) / unc.singular[k]),  # of the combination sum(w log p)
            "log_weights": {spec.names[i]: float(v[i]) for i in range(len(v)) if abs(v[i]) >= 1e-3},
        })
    win = ident.problem.windows
    return {
        "parameters": params,
        "singular_values": [float(s) for s in unc.singular],
        "singular_values_relative": [float(s / unc.singular[0]) if unc.singular[0] > 0 else 0.0 for s in unc.singular],
        "sv_threshold": spec.sv_threshold,
        # Covariance of log p (parameters in the order above) on the identified subspace: what
        # [tune.dist] kind = "identified" draws from (fatjax.studies.sweep.distributions).
        "covariance_log": np.asarray(unc.cov_log, float).tolist(),
        "unidentified_combinations": combos,
        "determined_combinations": determined,
        "residual_rms": ident.rms,
        "residual_rms_over_noise": ident.rms_norm,
        "noise": {c: [float(x) for x in v] for c, v in spec.noise.items()},
        "s2": unc.s2, "dof": unc.dof,
        "cost": {"initial": res.history[0]["cost"], "final": res.cost},
        "iterations": sum(1 for h in res.history if h["iteration"] > 0), "converged": res.converged,
        "windows": {"count": int(win.t0.size), "length_s": spec.window, "padded_samples": int(win.h.shape[1] + 1),
                    "substeps": ident.problem.structure.substeps, "free_initial": spec.free_initial,
                    "voltage": spec.voltage},
        "n_residuals": res.n_residuals,
        "timing": {"first_jacobian_incl_compile_s": res.compile_s, "lm_s": res.wall_s, "total_fit_s": ident.wall_s},
        "history": res.history,
        "quality": ident.quality or {},
    }


def analyse_at(problem: Problem, values: np.ndarray | None = None) -> Uncertainty:
    """Identifiability (and standard errors) at given constants (P,) without fitting: the design
    check "would this record determine these parameters?" (default: the config's values)."""
    from fatjax.identify.fit import normal_blocks, residuals_and_jacobian

    spec, win, st, data = problem.spec, problem.windows, problem.structure, problem.data
    v = spec.config_values if values is None else np.asarray(values, float)
    z = to_z(v, spec.lower, spec.upper)
    r, jz, jx = (np.asarray(a) for a in residuals_and_jacobian(st, data, jnp.asarray(z), jnp.asarray(win.x0)))
    cost = 0.5 * float(np.sum(r * r))
    res = FitResult(z, win.x0, cost, [], normal_blocks(r, jz, jx), int(np.count_nonzero(win.weight)), 0.0, 0.0, False)
    return uncertainty(res, spec, st.free_initial, win.x0.shape[0], win.x0.shape[1])
