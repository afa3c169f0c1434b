"""`fatjax convergence CONFIG [--set TABLE.KEY=VALUE ...] [--dt-max S,S,...]`: how accurate is the grid?

Runs the config on its own grid, on the graded grid with other largest steps (and growth
rates), and on uniform grids, and prints each run's relative error of mse_task and
mse_current against a converged run of the same config (a graded grid 50x finer in its flat
parts). Use it before trusting a config whose gains, plant or controller differ from the
shipped ones: the default dt_max is a share of an approximate stability estimate. A config with
simulation.tolerance or simulation.events prints what its pilot runs found first (the fitted grid's
estimated error beside the measured one).
"""

from __future__ import annotations

import argparse
import math
import sys

METRICS = ("mse_task", "mse_current", "peak_voltage")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("convergence", help="errors of the config's grid (and of other grids) against a converged run")
    p.add_argument("config", help="TOML config")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE")
    p.add_argument("--dt-max", default="2.5e-4,5e-4,1e-3", help="comma-separated graded dt_max values to compare (s; default 2.5e-4,5e-4,1e-3)")
    p.add_argument("--growth", default="1.1,1.2", help="comma-separated growth factors to compare at the config's dt_max (default 1.1,1.2)")
    p.add_argument("--uniform", default="1e-4,2e-4", help="comma-separated uniform steps to compare (s; default 1e-4,2e-4)")
    p.set_defaults(func=run)


def _floats(text: str, key: str) -> list[float]:
    from fatjax.cli.main import UsageError

    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"{key}: expected comma-separated numbers, got {text!r}") from None
    if any(not (v > 0 and math.isfinite(v)) for v in vals):
        raise UsageError(f"{key}: values must be positive finite numbers, got {text!r}")
    return vals


def run(args: argparse.Namespace) -> int:
    from fatjax.config.load import CONVERGED_GRID, ConfigError, StabilityError, load_config

    dt_maxes, growths, uniforms = _floats(args.dt_max, "--dt-max"), _floats(args.growth, "--growth"), _floats(args.uniform, "--uniform")
    base = load_config(args.config, args.overrides)  # every config error before any compilation
    from fatjax.cli.main import UsageError

    # (label, overrides, the option and value that made the grid: None for the config's own)
    variants: list[tuple[str, dict, str | None]] = [("the config's grid", {}, None)]
    # The other grids set their steps, so a config's simulation.tolerance does not apply to them.
    unfit = {"simulation.tolerance": None}
    variants += [(f"graded dt_max {v:g}", {"simulation.grid": "graded", "simulation.dt_max": v, **unfit}, f"--dt-max {v:g}") for v in dt_maxes]
    variants += [(f"graded growth {g:g}", {"simulation.grid": "graded", "simulation.growth": g, **unfit}, f"--growth {g:g}") for g in growths]
    variants += [(f"uniform dt {u:g}", {"simulation.dt": u, "simulation.events": "none", **unfit}, f"--uniform {u:g}") for u in uniforms]
    configs = []
    for label, over, option in variants:
        try:
            configs.append((label, base.with_values(over)))
        except ConfigError as err:
            # A grid beyond the integrator's stability limit is a finding: its row says so, the others run.
            # Any other invalid grid (growth outside (1, 2], dt_max below dt_min, dt beyond the duration) is
            # the option's mistake: refused now, before the reference's minutes.
            if option is None or not isinstance(err, StabilityError):
                raise UsageError(f"{option}: {err}" if option else str(err)) from None
            configs.append((label, str(err)))
    fine = base.with_values({**CONVERGED_GRID, **unfit})
    from fatjax.runs.memory import check_run

    check_run(fine)  # the converged reference is the longest run: its steps bound the command's work
    for (_, _, option), (_, cfg) in zip(variants, configs, strict=True):
        if not isinstance(cfg, str):
            try:
                check_run(cfg)
            except ConfigError as err:
                raise UsageError(f"{option}: {err}" if option else str(err)) from None

    import jax

    from fatjax.config.load import build
    from fatjax.sim.rollout import rollout

    def metrics(cfg):
        params, static = build(cfg, save_every=0)
        m = rollout(params, static).metrics
        return static, {k: float(getattr(m, k)) for k in (*METRICS, "diverged")}

    print(f"{args.config}: controller {base['controller']['kind']}; reference: {CONVERGED_GRID}", file=sys.stderr)
    if base["simulation"]["tolerance"] is not None or base["simulation"]["events"] != "none":
        from fatjax.config.load import grid_report  # the pilots' findings, beside the measured errors below

        print(f"the config's grid: {grid_report(base)}")
    fstatic, ref = metrics(fine)
    jax.clear_caches()
    print(f"converged run ({fstatic.n_steps} steps): mse_task {ref['mse_task']:.10g}, mse_current {ref['mse_current']:.10g}, "
          f"peak_voltage {ref['peak_voltage']:.10g}")
    print(f"{'grid':<22} {'steps':>7}  {'mse_task error':>14}  {'mse_current error':>17}  {'peak_voltage error':>18}")
    for label, cfg in configs:
        if isinstance(cfg, str):
            print(f"{label:<22} {'-':>7}  not run: {cfg}")
            continue
        static, m = metrics(cfg)
        if m["diverged"]:
            print(f"{label:<22} {static.n_steps:>7}  DIVERGED")
            continue
        # A zero reference (no current error, a trajectory the plant follows exactly): the absolute error instead.
        errs = [abs(m[k] / ref[k] - 1.0) if ref[k] != 0 else abs(m[k]) for k in METRICS]
        note = "  (absolute: the reference is 0)" if any(ref[k] == 0 for k in METRICS) else ""
        print(f"{label:<22} {static.n_steps:>7}  {errs[0]:>14.1e}  {errs[1]:>17.1e}  {errs[2]:>18.1e}{note}")
    return 0
