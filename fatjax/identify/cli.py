"""`fatjax-identify CONFIG --data FILE --out DIR [--set TABLE.KEY=VALUE ...]`,
`fatjax-identify calibrate CONFIG [--seeds 50] [--noise 0.01] [--offset 0.3] --out DIR` and
`fatjax-identify independent CONFIG [--rate 5000] --out DIR` (also `python -m fatjax.identify`).

Bad input (config, [identify] table, data file, window) exits 2 with one line naming the key or
the file and row, before anything is compiled.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from fatjax.cli.main import Parser, UsageError, run_with_subcommands
from fatjax.config.load import ConfigError, load_config
from fatjax.util.interrupt import entry_point
from fatjax.util.io import path_argument

PROG = "fatjax-identify"


def _say(text: str) -> None:
    print(text, flush=True)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="TOML config with an [identify] table (configs/identify_circle.toml)")
    p.add_argument("--out", type=path_argument, required=True, help="output directory")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE")


def _parser(prog: str, description: str, func: Any, *arguments: tuple[str, dict[str, Any]]) -> argparse.ArgumentParser:
    """A subcommand's parser: the common arguments (config, --out, --set), then `arguments`
    ((flag, add_argument keywords) pairs), dispatching to func(args)."""
    p = Parser(prog=prog, description=description)
    _common(p)
    for flag, kwargs in arguments:
        p.add_argument(flag, **kwargs)
    p.set_defaults(func=func)
    return p


def _fit_parser() -> argparse.ArgumentParser:
    return _parser(PROG, "Fit plant constants to a recorded run by open-loop multiple-shooting replay.", run_fit,
                   ("--data", {"required": True, "help": "record: .npz (fatjax simulate's trajectory.npz) or .csv"}))


def _pos_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _pos_float(text: str) -> float:
    v = _nonneg_float(text)
    if v <= 0:  # calibration states the noise as the fit's weights: zero would weigh a channel infinitely
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _check_windows(cfg, spec, t: np.ndarray, source: str | None = None) -> None:
    """The windows a record at instants t (s) would be cut into, checked before any simulation
    (cut_windows' ConfigError: too few samples, a window longer than the record)."""
    from fatjax.identify.data import Record
    from fatjax.identify.replay import cut_windows

    zeros = np.zeros((t.size, cfg.n_links))
    cut_windows(Record(t, {c: zeros for c in ("q", "qd", "current", "voltage", "force")}, source or cfg.source),
                spec.channels, dict(spec.noise), spec.window, cfg.n_links)


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (np.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected a non-negative number, got {text!r}")
    return v


def _noise_option(kind: Any, default: float, note: str = "") -> tuple[str, dict[str, Any]]:
    """--noise, as calibrate and independent both take it: the 1-sigma of the noise added to the
    record (fatjax.identify.cli._rms_noise), a fraction of each channel's RMS."""
    return ("--noise", {"type": kind, "default": default, "help": f"noise 1-sigma as a fraction of each channel's RMS (default {default:g}{note})"})


def _calibrate_parser() -> argparse.ArgumentParser:
    return _parser(
        f"{PROG} calibrate", "Synthetic validation: refit a fatjax record under many noise seeds; "
        "print the recovery errors and the coverage of the 2-sigma intervals.", run_calibrate,
        ("--seeds", {"type": _pos_int, "default": 50, "help": "noise seeds (default 50)"}),
        _noise_option(_pos_float, 0.01, "; > 0"),
        ("--offset", {"type": _nonneg_float, "default": 0.3, "help": "initial guesses this fraction off the truth, alternating +/- (default 0.3)"}),
    )


def _independent_parser() -> argparse.ArgumentParser:
    return _parser(
        f"{PROG} independent", "Independent validation: fit a record made by the numpy reference "
        "plant and scipy's solve_ivp back to the constants it used (the config's, after --set).", run_independent,
        ("--rate", {"type": float, "default": 5000.0, "help": "sample rate of the record, Hz (default 5000)"}),
        _noise_option(_nonneg_float, 0.0),
        ("--seed", {"type": int, "default": 0}),
    )


def _load(path: str, overrides: list[str]):
    from fatjax.identify.spec import parse_identify

    cfg = load_config(path, overrides)
    return cfg, parse_identify(cfg)


def run_fit(args: argparse.Namespace) -> int:
    from fatjax.identify.data import load_record
    from fatjax.identify.report import OUTPUT_FILES, write_outputs
    from fatjax.identify.run import identify, make_problem, needed_channels
    from fatjax.util.io import check_output_dir
    from fatjax.util.rundir import run_dir

    start = time.perf_counter()
    out = check_output_dir(args.out, "--out", OUTPUT_FILES)
    cfg, spec = _load(args.config, args.overrides)
    rec = load_record(args.data, cfg.n_links, needed_channels(spec), spec.rate)
    problem = make_problem(cfg, spec, rec)  # the window check; still nothing compiled
    with run_dir(out, "--out", f"fatjax-identify {args.config}"):  # lock, manifest, INCOMPLETE marker
        w = problem.windows
        _say(f"{PROG}: {len(rec.t)} samples over {rec.t[-1] - rec.t[0]:.4g} s, {w.t0.size} windows of {spec.window:g} s "
             f"(padded to {w.h.shape[1] + 1} samples, {problem.structure.substeps} RK4 steps per interval), "
             f"{spec.n_params} constants: {', '.join(spec.names)}")
        ident = identify(problem, progress=_say)
        _warn_quality(ident)
        s = write_outputs(cfg, ident, out, args.data, rec.t)
        print((out / "report.md").read_text())
        total = time.perf_counter() - start
        _say(f"fit of {spec.n_params} constants to a {rec.t[-1] - rec.t[0]:.3g} s record: {ident.wall_s:.2f} s "
             f"(compile {s['timing']['first_jacobian_incl_compile_s']:.2f} s); total wall time {total:.2f} s")
        _say(f"wrote {', '.join(OUTPUT_FILES)} to {out}/")
        return 0


def _rms_noise(rec_channels: dict[str, np.ndarray], frac: float) -> dict[str, np.ndarray]:
    """1-sigma per component: frac times the component's RMS over the record (force: x only)."""
    out = {}
    for c, a in rec_channels.items():
        rms = np.sqrt(np.mean(a**2, axis=0))
        out[c] = frac * (rms[:1] if c == "force" else rms)
        if frac > 0 and not np.all(out[c] > 0):
            raise ConfigError(f"identify.channels: channel {c!r} is zero throughout the record; its noise level would be 0")
    return out


def _noisy(rec, sig: dict[str, np.ndarray], rng: np.random.Generator):
    from fatjax.identify.data import Record

    ch = dict(rec.channels)
    for c, s in sig.items():
        a = ch[c].copy()
        a[:, : s.size] += rng.standard_normal((a.shape[0], s.size)) * s
        ch[c] = a
    return Record(rec.t, ch, rec.source)


def _offsets(truth: np.ndarray, offset: float) -> np.ndarray:
    return truth * (1.0 + offset * np.where(np.arange(truth.size) % 2 == 0, 1.0, -1.0))


def _check_bounds(spec, initial: np.ndarray) -> None:
    for i, name in enumerate(spec.names):
        if not spec.lower[i] < initial[i] < spec.upper[i]:
            raise ConfigError(f"identify.bounds.{spec.entries[i][0]}: does not contain the initial value {initial[i]:g} of {name} "
                              "(--offset too large for the bounds)")


def _warn_quality(ident) -> None:
    """A misfit or a parameter on its bound, on the terminal as well as in report.md (fatjax.identify.quality)."""
    for note in (ident.quality or {}).get("notes", []):
        _say(f"{PROG}: warning: {note}")


def run_calibrate(args: argparse.Namespace) -> int:
    from fatjax.identify.data import Record
    from fatjax.identify.fit import make_data
    from fatjax.identify.replay import cut_windows
    from fatjax.identify.run import identify, make_problem
    from fatjax.identify.spec import STATE_CHANNELS
    from fatjax.runs.simulate import simulate
    from fatjax.util.io import atomic_write_text, check_output_dir
    from fatjax.util.rundir import run_dir

    start = time.perf_counter()
    out = check_output_dir(args.out, "--out", ("calibrate.json", "calibrate.md"))
    cfg, spec = _load(args.config, args.overrides)
    truth = spec.config_values
    initial = _offsets(truth, args.offset)
    _check_bounds(spec, initial)
    spec = spec.with_initial(initial)
    from fatjax.config.load import time_grid

    # The unfitted grid (simulation.tolerance: no pilot before the checks): a fitted one only refines it,
    # so a window the default grid's samples cover is covered.
    grid, every = time_grid(cfg, fitted=False), cfg["simulation"]["save_every"]
    _check_windows(cfg, spec, np.asarray(grid.times(np.arange(0, grid.n_steps - grid.n_steps % every, every)), float))
    with run_dir(out, "--out", f"fatjax-identify calibrate {args.config}"):
        _say(f"{PROG} calibrate: simulating {cfg.source} ({cfg['simulation']['duration']:g} s) for the record")
        traj = simulate(cfg).trajectory
        names = ("q", "qd", "current", "voltage", "force")
        clean = Record(np.asarray(traj["t"], float), {c: np.asarray(traj[c], float) for c in names}, "fatjax simulate")
        measured = tuple(dict.fromkeys((*STATE_CHANNELS, *spec.channels)))
        sig = _rms_noise({c: clean.channels[c] for c in measured}, args.noise)
        spec = spec.with_noise({c: sig[c] for c in spec.channels})
        base = make_problem(cfg, spec, clean)
        rows = []
        for seed in range(args.seeds):
            rec = _noisy(clean, sig, np.random.default_rng(seed))
            win = cut_windows(rec, spec.channels, dict(spec.noise), spec.window, cfg.n_links)
            problem = base._replace(windows=win, data=make_data(base.data.params, spec, win))
            ident = identify(problem)
            err = ident.fitted / truth - 1.0
            ok = ident.unc.identified
            inside = np.abs(ident.fitted - truth) <= 2.0 * ident.unc.se
            rows.append({"seed": seed, "fitted": ident.fitted.tolist(), "rel_error": err.tolist(), "se": ident.unc.se.tolist(),
                         "identified": ok.tolist(), "inside_2se": inside.tolist(), "s": float(np.sqrt(ident.unc.s2)),
                         "iterations": sum(1 for h in ident.fit.history if h["iteration"] > 0), "wall_s": ident.wall_s})
            _say(f"seed {seed:3d}: max |rel error| {np.max(np.abs(err[ok])) if ok.any() else float('nan'):.2e}  "
                 f"inside 2 s.e. {int(np.sum(inside[ok]))}/{int(ok.sum())}  s {np.sqrt(ident.unc.s2):.3f}  "
                 f"{sum(1 for h in ident.fit.history if h['iteration'] > 0)} iterations  {ident.wall_s:.2f} s")
        ident_mask = np.array([r["identified"] for r in rows])
        inside = np.array([r["inside_2se"] for r in rows]) & ident_mask
        errs = np.abs(np.array([r["rel_error"] for r in rows]))
        per = {name: {"coverage": float(inside[:, i].sum() / max(ident_mask[:, i].sum(), 1)), "identified_in": int(ident_mask[:, i].sum()),
                      "max_abs_rel_error": float(errs[ident_mask[:, i], i].max()) if ident_mask[:, i].any() else None,
                      "rms_rel_error": float(np.sqrt(np.mean(errs[ident_mask[:, i], i] ** 2))) if ident_mask[:, i].any() else None,
                      "within_1pct": float(np.mean(errs[ident_mask[:, i], i] <= 0.01)) if ident_mask[:, i].any() else None}
               for i, name in enumerate(spec.names)}
        coverage = float(inside.sum() / max(ident_mask.sum(), 1))
        result = {
            "config": cfg.source, "seeds": args.seeds, "noise_fraction": args.noise, "offset": args.offset,
            "truth": dict(zip(spec.names, truth.tolist(), strict=True)), "initial": dict(zip(spec.names, initial.tolist(), strict=True)),
            "coverage_2se": coverage, "per_parameter": per, "max_abs_rel_error": float(errs[ident_mask].max()) if ident_mask.any() else None,
            "median_fit_s": float(np.median([r["wall_s"] for r in rows])), "rows": rows, "wall_s": time.perf_counter() - start,
        }
        largest = "-" if result["max_abs_rel_error"] is None else f"{result['max_abs_rel_error']:.3g}"
        lines = [f"# Calibration of fatjax-identify on {cfg.source}", "",
                 f"{args.seeds} noise seeds, noise {args.noise:g} x RMS per channel component, initial guesses {args.offset:g} off.", "",
                 "| parameter | truth | max abs rel error | RMS rel error | share within 1% | 2 s.e. coverage |", "|---|---|---|---|---|---|"]
        for i, name in enumerate(spec.names):
            q = per[name]
            lines.append(f"| {name} | {truth[i]:.6g} | {q['max_abs_rel_error']:.3g} | {q['rms_rel_error']:.3g} | {q['within_1pct']:.2f} | "
                         f"{q['coverage']:.3f} |" if q["max_abs_rel_error"] is not None else f"| {name} | {truth[i]:.6g} | not identified | - | - | - |")
        lines += ["", f"Coverage of the 2-sigma intervals over all identified parameters and seeds: {coverage:.3f} "
                  f"({int(inside.sum())}/{int(ident_mask.sum())}); largest relative error {largest}.", ""]
        text = "\n".join(lines)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "calibrate.json", json.dumps(result, indent=2) + "\n")
        atomic_write_text(out / "calibrate.md", text)
        print(text)
        _say(f"coverage {coverage:.3f} over {args.seeds} seeds; largest relative error {largest}; "
             f"total wall time {result['wall_s']:.1f} s")
        return 0


def run_independent(args: argparse.Namespace) -> int:
    from fatjax.identify.data import Record
    from fatjax.identify.independent import independent_record
    from fatjax.identify.report import OUTPUT_FILES, write_outputs
    from fatjax.identify.run import identify, make_problem
    from fatjax.identify.spec import STATE_CHANNELS
    from fatjax.util.io import atomic_savez, check_output_dir
    from fatjax.util.rundir import run_dir

    start = time.perf_counter()
    if not (np.isfinite(args.rate) and args.rate > 0):
        raise UsageError(f"--rate: must be a positive number, got {args.rate!r}")
    out = check_output_dir(args.out, "--out", (*OUTPUT_FILES, "independent.npz"))
    cfg, spec = _load(args.config, args.overrides)
    from fatjax.runs.memory import check_limit

    check_limit("samples", cfg["simulation"]["duration"] * args.rate, "--rate", f"{cfg['simulation']['duration']:g} s at {args.rate:g} Hz is a record of")
    truth = spec.config_values
    duration = cfg["simulation"]["duration"]
    try:
        _check_windows(cfg, spec, np.arange(int(np.floor(duration * args.rate + 1e-9))) / args.rate, "at --rate")  # independent_record's instants
    except ConfigError as err:  # the record is the one --rate makes: name it beside the window
        raise UsageError(f"--rate: {duration:g} s at {args.rate:g} Hz makes a record the windows cannot cut ({err})") from None
    with run_dir(out, "--out", f"fatjax-identify independent {args.config}"):
        _say(f"{PROG} independent: numpy reference + scipy solve_ivp (DOP853), {cfg['simulation']['duration']:g} s at {args.rate:g} Hz")
        arrays = independent_record(cfg, rate=args.rate)
        rec = Record(arrays["t"], {k: v for k, v in arrays.items() if k != "t"}, "independent")
        if args.noise > 0:
            measured = tuple(dict.fromkeys((*STATE_CHANNELS, *spec.channels)))
            sig = _rms_noise({c: rec.channels[c] for c in measured}, args.noise)
            rec = _noisy(rec, sig, np.random.default_rng(args.seed))
            spec = spec.with_noise({c: sig[c] for c in spec.channels})
        out.mkdir(parents=True, exist_ok=True)
        atomic_savez(out / "independent.npz", t=rec.t, **rec.channels)
        _say(f"record: {rec.t.size} samples ({time.perf_counter() - start:.1f} s); fitting")
        ident = identify(make_problem(cfg, spec, rec), progress=_say)
        _warn_quality(ident)
        err = ident.fitted / truth - 1.0
        write_outputs(cfg, ident, out, str(out / "independent.npz"), rec.t,
                      extra={"independent": {"truth": truth.tolist(), "rel_error": err.tolist(), "rate_hz": args.rate}})
        _say("| parameter | truth (independent simulator) | initial | fitted | rel. error | standard error |")
        _say("|---|---|---|---|---|---|")
        for i, name in enumerate(spec.names):
            se = f"{ident.unc.se[i]:.3g}" if ident.unc.identified[i] else "not identified"
            _say(f"| {name} | {truth[i]:.6g} | {spec.initial[i]:.6g} | {ident.fitted[i]:.6g} | {err[i]:+.2e} | {se} |")
        ok = ident.unc.identified
        _say(f"largest relative error of the identified constants {np.max(np.abs(err[ok])) if ok.any() else float('nan'):.2e}; "
             f"fit {ident.wall_s:.2f} s; total wall time {time.perf_counter() - start:.1f} s")
        return 0


@entry_point(PROG)
def main(argv: Sequence[str] | None = None) -> int:
    return run_with_subcommands(argv, _fit_parser, {"calibrate": _calibrate_parser, "independent": _independent_parser})


if __name__ == "__main__":
    raise SystemExit(main())
