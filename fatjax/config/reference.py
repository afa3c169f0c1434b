"""The config reference (docs/config.md), generated from `fatjax.config.load.SCHEMA`.

    python -m fatjax.config.reference > docs/config.md

regenerates the page; `tests/test_config_reference.py` fails when the checked-in page
differs from `render()`. Pure Python: reads the schema, imports no JAX of its own.
"""

from __future__ import annotations

import sys
from typing import Any

from fatjax.config import load as config

REGENERATE = "python -m fatjax.config.reference > docs/config.md"

# Tables that their own modules validate; the reference points to their pages.
FREE_TABLE_PAGES = {
    "sweep": ("sweeps.md", "the Monte Carlo sweep of `fatjax sweep`: `samples`, `seed`, `chunk`, `controllers`, `[sweep.dist.\"KEY\"]`"),
    "tune": ("tuning.md", "the gain tuner `fatjax-tune`: gains, bounds, objective, optimiser, `[tune.dist.\"KEY\"]`"),
    "identify": ("identification.md", "plant identification `fatjax-identify`: keys to fit, bounds, channels, noise levels, windows"),
}

_CHECKS = {"positive": "> 0", "nonneg": ">= 0", "odd": "odd"}


def _cell(text: str) -> str:
    """Text safe inside a markdown table cell."""
    return text.replace("|", "\\|").replace("\n", " ")


def _type(field: Any) -> str:
    kind = getattr(field, "kind", "")
    check = getattr(field, "check", "")
    choices = tuple(getattr(field, "choices", ()) or ())
    length = getattr(field, "length", "") or "n"
    base = {
        "float": "number",
        "int": "integer",
        "str": "string",
        "vec": f"array[{length}]",
        "point": "[x, y]",
        "points": "array of [x, y]",
    }.get(kind, str(kind))
    notes = []
    if choices:
        notes.append(" | ".join(str(c) for c in choices))
    if check:
        notes.append(_CHECKS.get(check, str(check)))
    return f"{base} ({'; '.join(notes)})" if notes else base


def _default(value: Any) -> str:
    return value if isinstance(value, str) else repr(value)


def render() -> str:
    """The whole of docs/config.md, as markdown."""
    out = [
        "# Config reference",
        "",
        f"Generated from `fatjax.config.load.schema()` (and each registered controller's table) by `{REGENERATE}`; do not edit by hand",
        "(`tests/test_config_reference.py` fails when this page is out of date).",
        "",
        "A config is a TOML file. Every key below is optional; the defaults are the paper's circle case",
        "(`configs/circle.toml` spells them out). Vectors have one entry per joint or task axis (n = 2 or 3",
        "links; `array[2n]` has n entries for h, then n for h'). A config may start with",
        '`include = "other.toml"` (or a list of files), whose tables it then overrides; on the command line',
        "`--set TABLE.KEY=VALUE` (a TOML literal) overrides last. An unknown table or key, a wrong type or a",
        "value out of range is a one-line `ConfigError` naming the key (exit status 2 on the command line).",
        "",
    ]
    from fatjax.controllers import registry

    for table, fields in config.schema().items():
        out += [f"## [{table}]", ""]
        if table in registry.REGISTRY:
            spec = registry.get(table)
            static = ", ".join(f"`{k}`" for k in spec.options) or "none"
            out += [
                f"The gains of `controller.kind = \"{table}\"`: {spec.summary}. Static keys (a batch cannot vary them): "
                f"{static}. Tunable by `fatjax-tune`: {', '.join(f'`{k}`' for k in spec.tunable)}. Graded grid: "
                f"dt_max defaults to {spec.dt_max_share:g} of the stability limit.",
                "",
            ]
        out += ["| key | type | default | meaning |", "|---|---|---|---|"]
        for key, field in fields.items():
            doc = getattr(field, "doc", "") or ""
            default = "—" if field.default is None else f"`{_default(field.default)}`"
            out.append(f"| `{table}.{key}` | {_cell(_type(field))} | {default} | {_cell(doc)} |")
        out.append("")
    three = getattr(config, "DEFAULTS_3LINK", {})
    if three:
        out += [
            "## Defaults for 3-link arms",
            "",
            "When `robot.link_lengths` has 3 entries, these vectors default to the values of",
            "`configs/circle_3link.toml`; every other vector repeats its 2-link value on each axis.",
            "",
            "| key | default (n = 3) |",
            "|---|---|",
        ]
        out += [f"| `{key}` | `{_default(value)}` |" for key, value in three.items()]
        out.append("")
    free = list(FREE_TABLE_PAGES) + [t for t in config.OWNED_TABLES if t not in FREE_TABLE_PAGES]
    out += ["## Tables documented elsewhere", ""]
    for table in free:
        page, what = FREE_TABLE_PAGES.get(table, ("", "validated by the module that owns it"))
        where = f": see [{page}]({page})" if page else ""
        out.append(f"- `[{table}]`, {what}{where}.")
    out.append("")
    return "\n".join(out)


def main() -> int:
    sys.stdout.write(render())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
