"""`fatjax-tune CONFIG --out DIR [--resume] [--set ...]` and `fatjax-tune compare [P S] --out DIR`.

Also `python -m tuning ...`. Bad input exits 2 with one line.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from fatjax.cli import UsageError, _Parser, run_main
from fatjax.config import ConfigError, load_config
from fatjax.simulate import json_safe


def _tune_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="fatjax-tune", description="Tune controller gains by gradient descent through the rollout.")
    p.add_argument("config", help="TOML config with a [tune] table (configs/tune_proposed.toml)")
    p.add_argument("--out", type=Path, required=True, help="output and checkpoint directory")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint in --out")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE")
    p.set_defaults(func=run_tune)
    return p


def _compare_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="fatjax-tune compare", description="Tune both controllers with the same budget and scenarios, then compare.")
    p.add_argument("configs", nargs="*", default=["configs/tune_proposed.toml", "configs/tune_standard.toml"], help="two tune configs")
    p.add_argument("--out", type=Path, default=Path("out/compare"))
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE", help="applied to both")
    p.set_defaults(func=run_compare)
    return p


def _load(path: str, overrides: list[str]):
    import tuning  # noqa: F401  (registers the [tune] validator)

    return load_config(path, overrides)


def run_tune(args: argparse.Namespace) -> int:
    from tuning.report import write_outputs
    from tuning.train import train

    cfg = _load(args.config, args.overrides)
    if args.resume and not (args.out / "checkpoint.npz").exists():
        raise UsageError(f"--resume: no checkpoint in {args.out}")
    result = train(cfg, args.out, resume=args.resume)
    report = write_outputs(result, args.out)
    print((args.out / "report.md").read_text())
    print(f"wrote best_gains.toml, history.csv, loss_curve.png, report.md, report.json to {args.out}/ ({report['wall_time_s']:.0f} s)")
    return 0


def run_compare(args: argparse.Namespace) -> int:
    from tuning.report import write_outputs
    from tuning.spec import parse_tune
    from tuning.train import train

    if len(args.configs) != 2:
        raise UsageError(f"compare: expected two configs (proposed and standard), got {len(args.configs)}")
    cfgs = [_load(c, args.overrides) for c in args.configs]
    specs = [parse_tune(c) for c in cfgs]
    if specs[0].budget() != specs[1].budget():
        diff = [k for k in specs[0].budget() if specs[0].budget()[k] != specs[1].budget()[k]]
        raise ConfigError(f"tune.{diff[0]}: differs between the two configs; a fair comparison needs the same budget")
    if {k: str(v) for k, v in specs[0].dists.items()} != {k: str(v) for k, v in specs[1].dists.items()}:
        raise ConfigError("tune.dist: the two configs sample different scenarios; a fair comparison needs the same")
    reports = []
    for cfg, spec in zip(cfgs, specs, strict=True):
        print(f"== tuning the {spec.controller} controller ({cfg.source})", file=sys.stderr)
        out = args.out / spec.controller
        reports.append(write_outputs(train(cfg, out), out))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "compare.json").write_text(json.dumps(json_safe(reports), indent=2) + "\n")
    text = compare_markdown(reports)
    (args.out / "compare.md").write_text(text)
    print(text)
    return 0


def compare_markdown(reports: list[dict]) -> str:
    from tuning.report import REPORT_METRICS, _fmt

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
            cells += [_fmt(v["initial"][name]["mean"]), _fmt(v["tuned"][name]["mean"])]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    cells = []
    for r in reports:
        v = r["validation"]
        cells += [f"{v['initial']['diverged']['count']}/{v['initial']['diverged']['of']}", f"{v['tuned']['diverged']['count']}/{v['tuned']['diverged']['of']}"]
    lines.append("| diverged | " + " | ".join(cells) + " |")
    lines.append("")
    for r in reports:
        lines.append(f"- {r['controller']}: mse_task tuned/initial {_fmt(r['mse_task_ratio'])}, largest peak-voltage ratio {_fmt(r['max_peak_voltage_ratio'])}, {r['wall_time_s']:.0f} s")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = _compare_parser() if argv[:1] == ["compare"] else _tune_parser()
    return run_main(parser, argv[1:] if argv[:1] == ["compare"] else argv)


if __name__ == "__main__":
    raise SystemExit(main())
