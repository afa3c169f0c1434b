"""`fatjax simulate CONFIG [--set TABLE.KEY=VALUE ...] [--out DIR]`."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from fatjax.config.load import load_config


def add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="TOML config file (see configs/)")
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE",
        help="override a config value with a TOML literal, e.g. --set proposed.Kp=[900.0,900.0]",
    )


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="run one scenario and print its metrics")
    add_config_args(p)
    p.add_argument("--out", help="write metrics.json, trajectory.npz and figures here")
    p.set_defaults(func=run)


def format_metrics(metrics: dict) -> str:
    width = max(len(k) for k in metrics)
    lines = []
    for k, v in metrics.items():
        val = str(v) if isinstance(v, bool) else f"{v:.6g}"
        lines.append(f"  {k:<{width}}  {val}")
    return "\n".join(lines)


def _steps(cfg) -> str:
    """The time grid in words (uniform dt, or the graded grid's description)."""
    try:
        from fatjax.config.load import grid_report
    except ImportError:
        return f"dt {cfg['simulation']['dt']} s"
    return grid_report(cfg)  # with what simulation.events' and simulation.tolerance's pilots found


def run(args: argparse.Namespace) -> int:
    from fatjax.runs.simulate import OUTPUT_FILES, simulate
    from fatjax.studies.plots import simulation_figure_names, simulation_figures
    from fatjax.util.io import check_output_dir
    from fatjax.util.rundir import run_dir

    cfg = load_config(args.config, args.overrides)
    kind = cfg["controller"]["kind"]
    if args.out is not None:  # before the run: a bad --out must not cost the simulation
        check_output_dir(args.out, "--out", [*OUTPUT_FILES, *simulation_figure_names(Path(args.config).stem, kind)])
    with run_dir(args.out, "--out", f"fatjax simulate {args.config}"):  # lock, manifest, INCOMPLETE marker
        t0 = time.perf_counter()
        result = simulate(cfg)
        wall = time.perf_counter() - t0
        sim = cfg["simulation"]
        print(f"{Path(args.config).name}: controller {kind}, {sim['duration']} s, {_steps(cfg)} ({wall:.2f} s incl. compile)")
        print(format_metrics(result.metrics))
        if result.metrics["diverged"]:
            print(f"  DIVERGED at t = {result.metrics['divergence_time']:.4f} s")
        if args.out is not None:
            files = result.save(args.out)
            files += simulation_figures(result.trajectory, cfg["wall"]["position"], Path(args.config).stem, args.out, kind)
            print(f"wrote {len(files)} files to {args.out}/")
    return 0
