"""`fatjax bench [--json FILE] [--quick]`: the rollout's speed against scipy and numpy baselines."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="measure the rollout against scipy and numpy baselines (several minutes; --quick: about one)")
    p.add_argument("--json", type=Path, metavar="FILE", help="also write every number to FILE (JSON)")
    p.add_argument("--quick", action="store_true", help="fewer repeats and shorter horizons (said in the output)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from fatjax.bench import report
    from fatjax.bench import run as run_bench
    from fatjax.cli import UsageError
    from fatjax.simulate import json_safe

    if args.json is not None:
        # Checked before the run (minutes), not when writing at its end.
        parent = args.json.parent
        if args.json.is_dir():  # also "" and ".", which Path reads as the current directory
            raise UsageError(f"--json: {str(args.json)!r} is a directory; give a file name")
        if not parent.is_dir():
            raise UsageError(f"--json: directory {str(parent)!r} does not exist")
        if not os.access(parent, os.W_OK) or (args.json.exists() and not os.access(args.json, os.W_OK)):
            raise UsageError(f"--json: {str(args.json)!r} is not writable")
    try:
        import scipy  # noqa: F401 - the solve_ivp baseline
    except ImportError:
        raise UsageError("bench: the solve_ivp baseline needs scipy; install it with pip install -e '.[bench]'") from None
    res = run_bench(quick=args.quick, log=lambda s: print(s, file=sys.stderr, flush=True))
    print(report(res))
    if args.json is not None:
        try:
            args.json.write_text(json.dumps(json_safe(res), indent=2) + "\n")
        except OSError as err:
            raise UsageError(f"--json: cannot write {str(args.json)!r}: {err.strerror or err}") from None
        print(f"wrote {args.json}")
    return 0
