"""`fatjax scaling [--out DIR] [--steps N] [--repeats R]`: the paper's scaling claim, measured for n = 2 and 3."""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

from fatjax.cli.main import UsageError


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "scaling",
        help="adaptive weights, XLA flops and time per step for n = 2, 3 links, both controllers",
    )
    p.add_argument("--out", default="out/scaling", help="write scaling.md, .json, .png here (default out/scaling)")
    p.add_argument("--steps", type=int, default=5000, help="rollout steps timed per run (dt = 1e-4 s; default 5000)")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per measurement, median reported (default 5)")
    p.add_argument("--no-gradient", action="store_true", help="skip the gradient timing (its compile is most of the run)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import jax

    if args.steps < 1:
        raise UsageError(f"--steps: must be a positive integer, got {args.steps}")
    if args.repeats < 1:
        raise UsageError(f"--repeats: must be a positive integer, got {args.repeats}")
    from fatjax.runs.memory import check_limit

    check_limit("steps", args.steps, "--steps", "a timing of")
    from fatjax.studies.scaling import CONTROLLERS, SUPPORTED_N

    runs = len(SUPPORTED_N) * len(CONTROLLERS) * (1 + args.repeats) * (1 if args.no_gradient else 2)  # compile call + rounds, forward (+ gradient)
    check_limit("scenario_steps", runs * args.steps, "--repeats (with --steps)", f"{runs} timed rollouts of {args.steps} steps:")
    from fatjax.util.io import check_output_dir

    check_output_dir(args.out, "--out", ["scaling.md", "scaling.json", "scaling.png"])  # before the timings (minutes)
    jax.config.update("jax_enable_x64", True)
    from fatjax.studies import scaling

    t0 = time.perf_counter()
    print(f"scaling: n = {scaling.SUPPORTED_N} (n >= 4 has no square planar task space), {args.steps} steps, median of {args.repeats}")
    rows = scaling.run_scaling(args.steps, args.repeats, gradient=not args.no_gradient)
    meta = {
        "steps": args.steps, "repeats": args.repeats, "gradient": not args.no_gradient, "dt": 1e-4, "dtype": "float64", "device": scaling.device_name(),
        "jax": jax.__version__, "machine": platform.machine(), "cpus": _cpus(),
    }
    files = scaling.save(rows, Path(args.out), meta)
    print(scaling.format_table(rows))
    print("by formula (paper's matrix entries vs our adaptive scalars, beta = 11):")
    print(scaling.formula_table())
    print(f"wrote {', '.join(str(f) for f in files)} ({time.perf_counter() - t0:.0f} s)")
    return 0


def _cpus() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 0)
