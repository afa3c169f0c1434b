"""`fatjax bench [--out DIR] [--json FILE] [--quick] [--no-tune]`: speed at equal accuracy against diffrax and scipy."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="work-precision against diffrax and scipy on the same vector field (about 10 minutes; --quick: about 3)")
    p.add_argument("--out", metavar="DIR", default="out/bench",
                   help="writes bench.txt (the table), bench.json (every number) and work_precision.png there (default out/bench)")
    p.add_argument("--json", metavar="FILE", help="also write every number to FILE (JSON)")
    p.add_argument("--quick", action="store_true", help="fewer repeats, peers and batch sizes, no tuning job (said in the output)")
    p.add_argument("--no-tune", action="store_true", help="skip the shipped tuning job (two fresh processes)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import jax

    from fatjax.cli.main import UsageError
    from fatjax.studies.bench import figure, report
    from fatjax.studies.bench import run as run_bench
    from fatjax.util.io import atomic_write_text, check_output_dir, check_output_file, json_safe
    from fatjax.util.rundir import run_dir

    # The bench times first calls including compilation: the persistent cache that the command
    # line switches on would hand it programs compiled by earlier runs. (Its tuning-job row
    # measures the cache on purpose, in fresh processes with their own cache folder.)
    jax.config.update("jax_enable_compilation_cache", False)
    # Every output is checked before the run (minutes), not when writing at its end.
    out = check_output_dir(args.out, "--out", files=("bench.txt", "bench.json", "work_precision.png"))
    if args.json is not None:
        check_output_file(args.json, "--json", create_parent=False)
    for module, extra in (("scipy", "bench"), ("diffrax", "bench")):
        try:
            __import__(module)
        except ImportError:
            raise UsageError(f"bench: the peers need {module}; install it with pip install -e '.[{extra}]'") from None
    with run_dir(out, "--out", "fatjax bench"):
        res = run_bench(quick=args.quick, tune=not args.no_tune, log=lambda s: print(s, file=sys.stderr, flush=True))
        text = report(res)
        print(text)
        out.mkdir(parents=True, exist_ok=True)
        payload = json.dumps(json_safe(res), indent=2, default=str) + "\n"
        atomic_write_text(out / "bench.txt", text + "\n")
        atomic_write_text(out / "bench.json", payload)
        figure(res, out / "work_precision.png")
        written = [out / "bench.txt", out / "bench.json", out / "work_precision.png"]
        if args.json is not None:
            try:
                atomic_write_text(args.json, payload)
            except OSError as err:
                raise UsageError(f"--json: cannot write {str(args.json)!r}: {err.strerror or err}") from None
            written.append(Path(args.json))
        print("wrote " + ", ".join(str(w) for w in written))
        if res.get("ratios") is None:  # measured and saved, but the targets could not be judged: not a success
            print(f"bench: the targets could not be computed: {res.get('ratios_error')}", file=sys.stderr)
            return 1
        return 0
