"""`fatjax reproduce [--out DIR] [--configs DIR] [--set TABLE.KEY=VALUE ...] [--no-figures] [--repeats N]`."""

from __future__ import annotations

import argparse
import sys

from fatjax.util.io import path_argument


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce",
        help="run the paper's 4 scenarios under every registered controller and report them beside the paper's numbers",
        description="Run circle, circle_payload, square, square_payload under the proposed, the standard and every other "
        "registered controller (the baselines, an extra column); write DIR/report.md, DIR/report.json and the figures.",
    )
    p.add_argument("--out", default="out/reproduce", help="output directory (default out/reproduce)")
    p.add_argument("--configs", type=path_argument, default=None, help="directory holding circle.toml, circle_payload.toml, square.toml, square_payload.toml (default: ./configs, else the repository's)")
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="TABLE.KEY=VALUE",
        help="override a value in every case's config (TOML literal), e.g. --set standard.Lam=[5.0,5.0]",
    )
    p.add_argument("--no-figures", action="store_true", help="skip trajectories and figures (report only)")
    p.add_argument("--repeats", type=int, default=5, help="timed repeats for the cost per step (median; default 5)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fatjax.cli.main import UsageError
    from fatjax.studies.reproduce import format_markdown, reproduce

    if args.repeats < 1:
        raise UsageError(f"--repeats: must be at least 1, got {args.repeats}")
    if args.configs is not None and not args.configs.is_dir():
        raise UsageError(f"--configs: {args.configs} is not a directory")
    report = reproduce(args.out, args.configs, args.overrides, figures=not args.no_figures, repeats=args.repeats, stream=sys.stderr, out_key="--out")
    print(format_markdown(report), end="")
    print(f"wrote {args.out}/report.md, {args.out}/report.json and {len(report['figures'])} figures ({report['seconds']:.0f} s)")
    if report["failures"]:  # reported in report.md; the status says the run is not whole
        sys.stderr.write(f"fatjax: {len(report['failures'])} part(s) failed (first: {report['failures'][0]['stage']} of "
                         f"{report['failures'][0]['case']}: {report['failures'][0]['error']}); see {args.out}/report.md\n")
        return 1
    return 0
