"""Typed configuration schema: the field kinds, their checks and the one-line ConfigError.

The bottom layer of the configuration: pure Python, imported by config (the tables of the
plant, task and simulation) and by each controller module (its own table), so a controller
declares its keys next to its law and config never names one.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Iterable
from typing import Any


class ConfigError(ValueError):
    """A bad configuration; str(err) is one line that names the key."""


# ----------------------------------------------------------------------------- schema
@dataclasses.dataclass(frozen=True)
class Field:
    kind: str  # float | int | str | vec | point | points
    default: Any
    check: str = ""  # positive | nonneg | odd | ""
    choices: tuple[str, ...] = ()
    length: str = ""  # "" | "n" | "2n" for vec
    doc: str = ""


def number(default: float, check: str = "", doc: str = "") -> Field:
    return Field("float", default, check, doc=doc)


def vector(default: list[float], check: str = "positive", length: str = "n", doc: str = "") -> Field:
    return Field("vec", default, check, length=length, doc=doc)


def suggest(name: Any, options: Iterable[str]) -> str:
    """'; did you mean X?' for the closest of `options` to `name`, or ''."""
    close = difflib.get_close_matches(str(name), list(options), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else ""


def is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def check_value(key: str, f: Field, value: Any, n: int) -> Any:
    if f.kind == "float":
        if not is_number(value):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{key}: must be finite, got {value!r}")
        vals = [value]
    elif f.kind == "int":
        if not isinstance(value, int) or isinstance(value, bool):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        vals = [value]
    elif f.kind == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        if f.choices and value not in f.choices:
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(f.choices)}{suggest(value, f.choices)}")
        return value
    elif f.kind in ("vec", "point"):
        want = {"n": n, "2n": 2 * n}.get(f.length, 2) if f.kind == "vec" else 2
        if not isinstance(value, list) or not all(is_number(x) for x in value):
            raise ConfigError(f"{key}: expected an array of {want} numbers, got {value!r}")
        if len(value) != want:
            what = {"n": "one per joint", "2n": "two per joint"}.get(f.length, "x and y")
            raise ConfigError(f"{key}: expected {want} entries ({what}), got {len(value)}")
        value = [float(x) for x in value]
        if not all(math.isfinite(x) for x in value):
            raise ConfigError(f"{key}: entries must be finite, got {value!r}")
        vals = value
    elif f.kind == "points":
        ok = isinstance(value, list) and len(value) >= 2 and all(
            isinstance(p, list) and len(p) == 2 and all(is_number(x) for x in p) for p in value
        )
        if not ok:
            raise ConfigError(f"{key}: expected an array of at least two [x, y] points, got {value!r}")
        value = [[float(x) for x in p] for p in value]
        if not all(math.isfinite(x) for p in value for x in p):
            raise ConfigError(f"{key}: entries must be finite, got {value!r}")
        return value
    else:  # pragma: no cover - schema bug
        raise AssertionError(f.kind)
    if f.check == "positive" and not all(x > 0 for x in vals):
        raise ConfigError(f"{key}: must be positive, got {value!r}")
    if f.check == "nonneg" and not all(x >= 0 for x in vals):
        raise ConfigError(f"{key}: must be non-negative, got {value!r}")
    if f.check == "odd" and not all(x > 0 and x % 2 == 1 for x in vals):
        raise ConfigError(f"{key}: must be a positive odd integer, got {value!r}")
    return value
