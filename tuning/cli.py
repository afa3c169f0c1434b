"""`fatjax-tune CONFIG --out DIR [--resume] [--seed N] [--set ...]`, `fatjax-tune compare [P S] --out DIR`,
`fatjax-tune race CONFIG [--budget-s S | --budget-rollouts N] [--methods a,b] --out DIR` and
`fatjax-tune plot DIR` (the responses of a finished job or compare run).

Also `python -m tuning ...`. Bad input exits 2 with one line, before anything is compiled.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fatjax.cli.main import Parser, UsageError, run_with_subcommands
from fatjax.config.load import ConfigError, check_running_gains, load_config, parse_override
from fatjax.util.interrupt import entry_point
from fatjax.util.io import json_safe, path_argument
from tuning.spec import METHODS


def _tune_parser() -> argparse.ArgumentParser:
    p = Parser(prog="fatjax-tune", description="Tune controller gains by gradient descent through the rollout.")
    p.add_argument("config", help="TOML config with a [tune] table (configs/tune_proposed.toml)")
    p.add_argument("--out", type=path_argument, required=True, help="output and checkpoint directory")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    p.add_argument("--force", action="store_true", help="start afresh, replacing an earlier run's checkpoint in --out")
    p.add_argument("--seed", type=_int_arg, default=None, help="overrides tune.seed")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE")
    p.set_defaults(func=run_tune)
    return p


def _race_parser() -> argparse.ArgumentParser:
    from tuning.race import DEFAULT_BUDGET_S

    p = Parser(prog="fatjax-tune race", description="Race adam, lbfgs, cmaes and random search from the same gains under the same budget.")
    p.add_argument("config", help="TOML config with a [tune] table (configs/tune_proposed.toml)")
    p.add_argument("--out", type=path_argument, required=True, help="directory for race.csv, race.json, race.md, race.png")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--budget-s", type=float, default=None, help=f"seconds inside each method's iterations (default {DEFAULT_BUDGET_S:g})")
    budget.add_argument("--budget-rollouts", type=float, default=None, help="rollout-equivalents per method (a scenario-gradient costs its measured ratio)")
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated subset of {','.join(METHODS)}")
    p.add_argument("--seed", type=_int_arg, default=None, help="overrides tune.seed")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE")
    p.set_defaults(func=run_race_cmd)
    return p


def _int_arg(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


TUNE_FILES = ("best_gains.toml", "history.csv", "loss_curve.png", "report.md", "report.json", "checkpoint.ckpt",
              "response.png")  # the last: fatjax-tune plot's, which the job removes (stale) and must be able to
COMPARE_FILES = ("compare.json", "compare.md", "compare.png")


def _compare_parser() -> argparse.ArgumentParser:
    p = Parser(prog="fatjax-tune compare", description="Tune both controllers with the same budget and scenarios, then compare.")
    p.add_argument("configs", nargs="*", default=["configs/tune_proposed.toml", "configs/tune_standard.toml"], help="two tune configs")
    p.add_argument("--out", type=path_argument, default=Path("out/compare"))
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE", help="applied to both")
    p.add_argument("--force", action="store_true", help="replace an earlier comparison's checkpoints in --out")
    p.set_defaults(func=run_compare)
    return p


def _load(path: str, overrides: list[str], seed: int | None = None, running: tuple[str, ...] | None = None):
    """The config and its parsed [tune] table; every check that needs no compilation.
    running: the controllers the command runs (default: the config's controller.kind)."""
    from tuning.spec import check_seed, parse_tune

    extra = []
    if seed is not None:
        extra = [f"tune.seed={check_seed(seed, '--seed')}"]
    cfg = load_config(path, list(overrides) + extra, running=running)
    return cfg, parse_tune(cfg)


def _need_cma(methods: Sequence[str], spec: Any = None) -> None:
    import importlib.util

    needs = [m for m in methods if m == "cmaes" or (m == "sqp" and (spec is None or spec.opts("sqp")["explore"] > 0))]
    if needs and importlib.util.find_spec("cma") is None:
        how = "method cmaes needs" if needs[0] == "cmaes" else "method sqp explores with CMA-ES (tune.sqp.explore > 0), which needs"
        raise UsageError(f"{how} pycma: pip install -e '.[tune]' (or pip install cma)")


def run_tune(args: argparse.Namespace) -> int:
    from fatjax.util.io import check_output_dir
    from fatjax.util.rundir import run_dir
    from tuning.checks import all_steps_skipped, check_tune_budget, check_validation_set
    from tuning.report import bounds_line, import_plotting, write_outputs
    from tuning.train import CHECKPOINT, check_resume, refuse_earlier_checkpoint, train

    out = check_output_dir(args.out, "--out", TUNE_FILES)
    cfg, spec = _load(args.config, args.overrides, args.seed)
    _need_cma([spec.method], spec)
    check_validation_set(spec)
    check_tune_budget(cfg, spec)
    if args.resume and args.force:
        raise UsageError("--force: cannot be combined with --resume (one continues the checkpoint, the other replaces it)")
    if args.resume:
        check_resume(cfg, out)  # a missing, corrupt or foreign checkpoint: one line, before compiling
    elif not args.force:
        refuse_earlier_checkpoint(out)
    with run_dir(out, "--out", f"fatjax-tune {args.config}", keep=(CHECKPOINT,)):
        result = train(cfg, out, resume=args.resume, idle=import_plotting)
        report = write_outputs(result, out)
        print((out / "report.md").read_text())
        print(bounds_line(report["on_bounds"]))
        print(f"wrote best_gains.toml, history.csv, loss_curve.png, report.md, report.json to {out}/ ({report['wall_time_s']:.0f} s)")
    why = all_steps_skipped(result)
    if why:  # the outputs are written (they show it), but the run did nothing: say so in the status
        sys.stderr.write(f"fatjax-tune: error: {why}\n")
        return 1
    return 0


def parse_methods(text: str) -> list[str]:
    from fatjax.util.schema import check_names, suggest

    names = [m.strip() for m in text.split(",")]
    if not text.strip() or any(not m for m in names):
        raise UsageError(f"--methods: expected a comma-separated list of {', '.join(METHODS)}, got {text!r}")
    return check_names("--methods", names, METHODS, what="method", error=UsageError,
                       explain=lambda m, known: f"unknown method {m!r} (known: {', '.join(known)}){suggest(m, known)}")


def run_race_cmd(args: argparse.Namespace) -> int:
    import math

    from fatjax.util.io import check_output_dir
    from fatjax.util.rundir import run_dir
    from tuning.race import RACE_FILES, run_race, write_race

    for key, v in (("--budget-s", args.budget_s), ("--budget-rollouts", args.budget_rollouts)):
        if v is not None and not (math.isfinite(v) and v > 0):
            raise UsageError(f"{key}: must be a positive number, got {v!r}")
    methods = parse_methods(args.methods)
    out = check_output_dir(args.out, "--out", RACE_FILES)
    cfg, race_spec = _load(args.config, args.overrides, args.seed)
    from tuning.checks import check_tune_budget, check_validation_set

    mean_only = [m for m in ("gauss_newton", "sqp") if m in methods]
    if race_spec.objective != "mean" and mean_only:
        if args.methods != ",".join(METHODS):
            raise UsageError(f"--methods: {mean_only[0]} needs tune.objective = \"mean\" (a per-scenario sum); {args.config} has {race_spec.objective!r}")
        methods = [m for m in methods if m not in mean_only]  # the default list: race the others
    if "sqp" in methods:
        from tuning.spec import check_sqp_model

        check_sqp_model(race_spec.opts("sqp"), race_spec.effort, race_spec.hinge)
    check_validation_set(race_spec)
    check_tune_budget(cfg, race_spec, tuple(methods))
    _need_cma(methods, race_spec)
    with run_dir(out, "--out", f"fatjax-tune race {args.config}"):
        race = run_race(cfg, methods, budget_s=args.budget_s, budget_rollouts=args.budget_rollouts)
        command = "fatjax-tune race " + " ".join(sys.argv[2:] if sys.argv[1:2] == ["race"] else [args.config, "--out", str(args.out)])
        write_race(race, out, command)
        print((out / "race.md").read_text())
        print(f"wrote {', '.join(RACE_FILES)} to {out}/ ({race['total_wall_s']:.0f} s)")
        return 0


def run_compare(args: argparse.Namespace) -> int:
    from fatjax.util.io import atomic_write_text, check_output_dir
    from fatjax.util.rundir import run_dir
    from tuning.report import import_plotting, write_outputs
    from tuning.train import train

    if len(args.configs) != 2:
        raise UsageError(f"compare: expected two configs (for example tune_proposed.toml and tune_standard.toml), got {len(args.configs)}")
    out = check_output_dir(args.out, "--out", COMPARE_FILES)
    loaded = [_load(c, args.overrides, running=()) for c in args.configs]
    cfgs, specs = [c for c, _ in loaded], [s for _, s in loaded]
    from tuning.checks import check_tune_budget, check_validation_set

    for cfg, spec in zip(cfgs, specs, strict=True):
        check_validation_set(spec)
        check_tune_budget(cfg, spec)
    # The overrides apply to both configs: a gain override must name one of the two controllers.
    check_running_gains([parse_override(o)[0] for o in args.overrides or ()], tuple(s.controller for s in specs))
    if specs[0].controller == specs[1].controller:
        raise UsageError(f"compare: both configs tune the {specs[0].controller} controller; they would share {out / specs[0].controller}")
    if specs[0].budget() != specs[1].budget():
        diff = [k for k in specs[0].budget() if specs[0].budget()[k] != specs[1].budget()[k]]
        raise ConfigError(f"tune.{diff[0]}: differs between the two configs; a fair comparison needs the same budget")
    if {k: str(v) for k, v in specs[0].dists.items()} != {k: str(v) for k, v in specs[1].dists.items()}:
        raise ConfigError("tune.dist: the two configs sample different scenarios; a fair comparison needs the same")
    if not args.force:
        from tuning.train import refuse_earlier_checkpoint

        for spec in specs:
            refuse_earlier_checkpoint(out / spec.controller)
    with run_dir(out, "--out", "fatjax-tune compare", keep=tuple(f"{s.controller}/checkpoint.ckpt" for s in specs)):
        reports = []
        for cfg, spec in zip(cfgs, specs, strict=True):
            print(f"== tuning the {spec.controller} controller ({cfg.source})", file=sys.stderr)
            sub = out / spec.controller
            reports.append(write_outputs(train(cfg, sub, idle=import_plotting), sub))
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "compare.json", json.dumps(json_safe(reports), indent=2) + "\n")
        text = compare_markdown(reports)
        atomic_write_text(out / "compare.md", text)
        print(text)
        from tuning.figures import compare_figure

        try:  # after the tables, which stand without it: a figure that cannot be drawn is one line, not a failed run
            compare_figure(cfgs, specs[0].dists, reports, out / "compare.png")
            written = COMPARE_FILES
        except Exception as err:  # noqa: BLE001 - any plotting failure; the tuned results are written already
            print(f"fatjax-tune compare: compare.png not written ({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''})",
                  file=sys.stderr)
            with contextlib.suppress(OSError):  # an earlier run's figure would not match these tables
                (out / "compare.png").unlink(missing_ok=True)
            written = tuple(f for f in COMPARE_FILES if f != "compare.png")
        print(f"wrote {', '.join(written)} and each controller's outputs to {out}/", file=sys.stderr)
        return 0


def compare_markdown(reports: list[dict]) -> str:
    from tuning.report import REPORT_METRICS, bounds_line, fmt

    head = "| metric (held-out mean) | " + " | ".join(f"{r['controller']} initial | {r['controller']} tuned" for r in reports) + " |"
    lines = [
        "# Fair comparison: both controllers tuned with the same budget on the same scenarios",
        "",
        f"Budget: {json.dumps(reports[0]['budget'])}",
        "",
        head,
        "|---" * (1 + 2 * len(reports)) + "|",
    ]
    for name in REPORT_METRICS:
        cells = []
        for r in reports:
            v = r["validation"]
            cells += [fmt(v["initial"][name]["mean"]), fmt(v["tuned"][name]["mean"])]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    cells = []
    for r in reports:
        v = r["validation"]
        cells += [f"{v['initial']['diverged']['count']}/{v['initial']['diverged']['of']}", f"{v['tuned']['diverged']['count']}/{v['tuned']['diverged']['of']}"]
    lines.append("| diverged | " + " | ".join(cells) + " |")
    lines.append("")
    for r in reports:
        lines.append(f"- {r['controller']} ({r['method']}): mse_task tuned/initial {fmt(r['mse_task_ratio'])}, largest peak-voltage ratio "
                     f"{fmt(r['max_peak_voltage_ratio'])}, {r['wall_time_s']:.0f} s; {bounds_line(r.get('on_bounds', []))}")
    lines += voltage_limit_lines(reports)
    return "\n".join(lines) + "\n"


def voltage_limit_lines(reports: list[dict]) -> list[str]:
    """The effort limit each controller was tuned under (report.json's "voltage_limit"), and a line
    when the two differ by more than 1%: `voltage_limit = "initial"` holds each controller to its own
    initial gains' voltage, so one may be tuned with several times the other's."""
    lims = [r.get("voltage_limit") for r in reports]
    if any(v is None for v in lims):
        return []
    out = [""]
    for r, v in zip(reports, lims, strict=True):
        how = "its initial gains' own, per scenario" if v["setting"] == "initial" else f"tune.voltage_limit = {v['setting']:g}"
        out.append(f"- {r['controller']}: {v['effort']} voltage limit {v['mean']:.4g} V on average over the validation scenarios "
                   f"({v['min']:.4g}-{v['max']:.4g} V; {how}, margin {v['margin']:g})")
    if len(reports) != 2:
        return out
    (big, v_big), (small, v_small) = sorted(((r["controller"], v["mean"]) for r, v in zip(reports, lims, strict=True)),
                                            key=lambda cv: -cv[1])
    if v_big > 1.01 * v_small:  # a zero limit against a positive one counts too
        times = f"{v_big / v_small:.2f}x" if v_small > 0 else "a positive limit against 0 V for"
        out.append(f"- **the limits differ**: the {big} controller was tuned with {times} the {small} controller's voltage; "
                   "for one limit, --set tune.voltage_limit=V (docs/tuning.md, \"Results: the fair comparison\")")
    return out


def _plot_parser() -> argparse.ArgumentParser:
    p = Parser(prog="fatjax-tune plot", description="Draw a finished tuning job's (or compare run's) responses at its initial "
               "and tuned gains: DIR/response.png (DIR/compare.png for a compare run).")
    p.add_argument("dir", type=path_argument, help="the --out directory of fatjax-tune CONFIG or fatjax-tune compare")
    p.set_defaults(func=run_plot)
    return p


def run_plot(args: argparse.Namespace) -> int:
    from tuning.figures import plot_run

    path = plot_run(args.dir)
    print(f"wrote {path}", file=sys.stderr)
    return 0


def _evaluate_parser() -> argparse.ArgumentParser:
    p = Parser(prog="fatjax-tune evaluate", description="Run the shipped tuning job from a cold cache; print its wall time and held-out ratio.")
    p.add_argument("config", nargs="?", default="configs/tune_proposed.toml", help="tune config (default configs/tune_proposed.toml)")
    p.add_argument("--out", type=path_argument, required=True, help="directory for the job's outputs and evaluate.json")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE", help="passed to the job")
    p.set_defaults(func=run_evaluate)
    return p


def run_evaluate(args: argparse.Namespace) -> int:
    from fatjax.util.io import check_output_dir
    from tuning.checks import check_tune_budget, check_validation_set
    from tuning.evaluate import evaluate, evaluate_lines

    out = check_output_dir(args.out, "--out", TUNE_FILES + ("evaluate.json",))
    cfg, spec = _load(args.config, args.overrides)
    _need_cma([spec.method], spec)
    check_validation_set(spec)  # here, in one line, not after "running the shipped job" in the job's own process
    check_tune_budget(cfg, spec)
    try:
        r = evaluate(cfg, args.config, out, list(args.overrides))
    except RuntimeError as err:
        raise UsageError(str(err)) from None
    print("\n".join(evaluate_lines(r)))
    return 0


def _grad_cost_parser() -> argparse.ArgumentParser:
    p = Parser(prog="fatjax-tune grad-cost", description="Time a gradient in forward and reverse mode against a forward rollout of the training set.")
    p.add_argument("config", help="tune config")
    p.add_argument("--subset", default="", help="comma-separated gains to time as a second, smaller tuning problem (the crossover)")
    p.add_argument("--out", type=path_argument, default=None, help="also write grad_cost.md and grad_cost.json here")
    p.add_argument("--starts", type=_int_arg, default=0, help="also time lbfgsb's batched call at this many starts against one")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE")
    p.set_defaults(func=run_grad_cost)
    return p


def run_grad_cost(args: argparse.Namespace) -> int:
    from fatjax.util.io import atomic_write_text, check_output_dir

    out = check_output_dir(args.out, "--out", ("grad_cost.md", "grad_cost.json")) if args.out is not None else None
    cfg, spec = _load(args.config, args.overrides)
    if args.starts < 0:
        raise UsageError(f"--starts: must be a non-negative integer, got {args.starts}")
    subset = [g.strip() for g in args.subset.split(",") if g.strip()]
    for g in subset:
        if g not in spec.gains:
            raise UsageError(f"--subset: {g!r} is not among tune.gains ({', '.join(spec.gains)})")
    from fatjax.runs.memory import check_run
    from tuning.checks import check_gradient_memory, check_scenario_sets, check_validation_set

    # What grad-cost runs, before setup compiles it: the setup's initial gains on the training and
    # validation sets, then a few timed forward and gradient calls of the training set (not the run's iterations).
    check_validation_set(spec)
    steps = check_run(cfg, spec.train_samples, 36, "tune.train_samples")  # 3 programs x (a first call + 5 rounds), twice with --subset
    check_scenario_sets(cfg, spec)
    check_gradient_memory(cfg, spec.train_samples, steps, "tune.train_samples")
    if args.starts > 1:  # the batched value-and-gradient over --starts x the training set: a first call and 3 rounds
        check_run(cfg, args.starts * spec.train_samples, 4, "--starts (with tune.train_samples)")
        check_gradient_memory(cfg, args.starts * spec.train_samples, steps, "--starts (with tune.train_samples)")
    from tuning.sensitivity import grad_costs, table
    from tuning.train import setup

    pb = setup(cfg)
    rows = [grad_costs(pb)] + ([grad_costs(pb, tuple(subset))] if subset else [])
    text = table(rows)
    if args.starts > 1:
        from tuning.sensitivity import multi_start_costs, multi_start_line

        text += "\n" + multi_start_line(multi_start_costs(pb, args.starts)) + "\n"
    print(text)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out / "grad_cost.md", text)
        atomic_write_text(out / "grad_cost.json", json.dumps(json_safe(rows), indent=1) + "\n")
    return 0


def _whole_loops(args: Sequence[str]) -> bool:
    """Every fatjax-tune command but grad-cost takes XLA:CPU's whole-loop kernels (fatjax.util.xla):
    the race, whose methods' clocks exclude compilation (2-3x faster value-and-gradient rounds), and
    the training (train, compare, evaluate's job), whose value-and-gradient then compiles with rolled
    stages (tuning.train.training_stages; docs/performance.md, "Rolled stages"); plot too, so that it
    redraws compare.png under the setting compare drew it with. grad-cost keeps the thunk runtime, the
    library's default, where its tables were measured."""
    return not (args and args[0] == "grad-cost")


@entry_point("fatjax-tune", whole_loops=_whole_loops)
def main(argv: Sequence[str] | None = None) -> int:
    return run_with_subcommands(
        argv, _tune_parser,
        {"compare": _compare_parser, "race": _race_parser, "evaluate": _evaluate_parser, "grad-cost": _grad_cost_parser,
         "plot": _plot_parser},
    )


if __name__ == "__main__":
    raise SystemExit(main())
