"""The `fatjax` command line. Each subcommand lives in fatjax/cli/<name>.py and
provides `add_parser(subparsers)` and `run(args) -> int`.

Errors in the user's input print one line `fatjax: error: ...` and exit with status 2;
Ctrl-C prints `fatjax: interrupted` and exits with status 130 (see fatjax.util.interrupt).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Mapping, Sequence

from fatjax.config.load import ConfigError
from fatjax.util.interrupt import entry_point, interrupted

SUBCOMMANDS = ["simulate", "sweep", "scaling", "reproduce", "bench", "convergence"]


class UsageError(Exception):
    """Bad command-line input other than a config error; exits 2 with one line."""


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def make_parser(prog: str = "fatjax", subcommands: Sequence[str] = SUBCOMMANDS) -> argparse.ArgumentParser:
    parser = Parser(prog=prog, description="Differentiable simulation of FAT adaptive impedance control.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for name in subcommands:
        importlib.import_module(f"fatjax.cli.{name}").add_parser(sub)
    return parser


def run_main(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, UsageError) as err:
        sys.stderr.write(f"{parser.prog}: error: {err}\n")
        return 2
    except KeyboardInterrupt:  # from a real command line: one line, then os._exit(130) (fatjax.util.interrupt)
        return interrupted(parser.prog)


def run_with_subcommands(
    argv: Sequence[str] | None,
    default: Callable[[], argparse.ArgumentParser],
    subcommands: Mapping[str, Callable[[], argparse.ArgumentParser]],
) -> int:
    """run_main for a command whose first word may name a subcommand with a parser of its own
    (`fatjax-tune race ...`, `fatjax-identify calibrate ...`); otherwise `default`'s parser."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] and argv[0] in subcommands:
        return run_main(subcommands[argv[0]](), argv[1:])
    return run_main(default(), argv)


@entry_point("fatjax")
def main(argv: Sequence[str] | None = None) -> int:
    return run_main(make_parser(), argv)


if __name__ == "__main__":
    # Run the package's copy of this module: the subcommands raise fatjax.cli.main.UsageError,
    # which is not this __main__ module's class.
    from fatjax.cli.main import main as package_main

    raise SystemExit(package_main())
