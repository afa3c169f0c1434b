"""Recorded runs: loading and validating a data file (numpy only, nothing compiled).

Formats (docs/identification.md):

* `.npz` with arrays `t` (N,) s and any of `q`, `qd` (rad, rad/s), `current` (A), `voltage` (V),
  `force` (N), each (N, n) - `fatjax simulate`'s trajectory.npz is accepted as it is (its other
  arrays are ignored).
* `.csv` with a header row: `t` and per-joint columns `q1..qn`, `qd1..qdn`, `I1..In`, `u1..un`,
  and optionally `F1` (`F2..Fn`, all zero for the wall, are accepted and ignored).

Time must be strictly increasing; it may be non-uniform (the simulator's graded grid is): the
replay integrates between the recorded instants. A file without a time column needs
`identify.rate` (Hz): sample k is then at t = k / rate.

Every problem is a ConfigError naming the file (and the row and channel for bad samples).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fatjax.config.load import ConfigError

NPZ_NAMES = {"q": "q", "qd": "qd", "current": "current", "voltage": "voltage", "force": "force"}
CSV_PREFIX = {"q": "q", "qd": "qd", "current": "I", "voltage": "u", "force": "F"}
CSV_KNOWN_EXTRA = ("t",)


class Record(NamedTuple):
    """A recorded run. t: (N,) s; channels: {name: (N, n) array} for q (rad), qd (rad/s),
    current (A), voltage (V), force (N, x component in column 0); source: the file name."""

    t: np.ndarray
    channels: dict[str, np.ndarray]
    source: str


def _bad_samples(source: str, t: np.ndarray, channels: dict[str, np.ndarray], row_offset: int) -> None:
    if not np.all(np.isfinite(t)):
        i = int(np.flatnonzero(~np.isfinite(t))[0])
        raise ConfigError(f"{source}: row {i + row_offset}: t is {float(t[i])} (not a finite number)")
    for name, a in channels.items():
        bad = ~np.isfinite(a)
        if bad.any():
            i, j = (int(v) for v in np.argwhere(bad)[0])
            raise ConfigError(f"{source}: row {i + row_offset}: {name}[{j}] is {float(a[i, j])} (not a finite number)")
    d = np.diff(t)
    if d.size and not np.all(d > 0):
        i = int(np.flatnonzero(~(d > 0))[0]) + 1
        raise ConfigError(f"{source}: row {i + row_offset}: time t = {float(t[i]):.10g} does not increase (previous {float(t[i - 1]):.10g})")


def load_record(path: str | Path, n: int, need: tuple[str, ...], rate: float | None = None) -> Record:
    """Read and validate a record for an n-joint arm with at least the channels `need`.

    Rows count from 0 (the first sample) in an .npz and from 2 (the first line after the
    header is line 2 of the file) in a CSV, as an editor shows them.
    """
    p = Path(path)
    source = str(path)
    if not p.is_file():
        raise ConfigError(f"--data: {source!r}: no such file")
    suffix = p.suffix.lower()
    if suffix == ".npz":
        t, channels, offset = _read_npz(p, source, n)
    elif suffix == ".csv":
        t, channels, offset = _read_csv(p, source, n)
    else:
        raise ConfigError(f"--data: {source!r}: unknown format (expected .npz or .csv)")
    if t is None:
        if rate is None:
            raise ConfigError(f"{source}: no time column t; set identify.rate (Hz) to give the sample rate")
        length = next(iter(channels.values())).shape[0] if channels else 0
        t = np.arange(length) / rate
    elif rate is not None:
        d = np.diff(t)
        if d.size and np.max(np.abs(d - 1.0 / rate)) > 1e-6 / rate:
            raise ConfigError(f"{source}: its time column t does not match identify.rate = {rate:g} Hz")
    for name in need:
        if name not in channels:
            raise ConfigError(f"{source}: missing channel {name!r} (needed: {', '.join(need)})")
    for name, a in channels.items():
        if a.shape[0] != t.shape[0]:
            raise ConfigError(f"{source}: channel {name!r} has {a.shape[0]} samples but t has {t.shape[0]}")
    if t.shape[0] < 2:
        raise ConfigError(f"{source}: fewer than 2 samples")
    _bad_samples(source, t, channels, offset)
    return Record(t.astype(float), {k: v.astype(float) for k, v in channels.items()}, source)


def _read_npz(p: Path, source: str, n: int):
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except Exception as err:  # noqa: BLE001 - any unreadable file is one line
        raise ConfigError(f"--data: {source!r}: not a readable .npz file ({err})") from None
    t = arrays.get("t")
    if t is not None:
        if t.dtype.kind not in "biuf":
            raise ConfigError(f"{source}: t holds {t.dtype} values; expected numbers (s)")
        t = np.asarray(t, float)
        if t.ndim != 1:
            raise ConfigError(f"{source}: t has shape {t.shape}; expected (N,)")
    channels = {}
    for name, key in NPZ_NAMES.items():
        if key not in arrays:
            continue
        a = arrays[key]
        if a.dtype.kind not in "biuf":
            raise ConfigError(f"{source}: channel {name!r} is not numeric")
        a = np.asarray(a, float)
        if a.ndim == 1 and n == 1:
            a = a[:, None]
        if a.ndim != 2 or a.shape[1] != n:
            raise ConfigError(f"{source}: channel {name!r} has shape {a.shape}; expected (N, {n}) for the {n}-link arm")
        channels[name] = a
    return t, channels, 0


def _read_csv(p: Path, source: str, n: int):
    try:
        with open(p, newline="") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"--data: {source!r}: cannot be read ({err})") from None
    if not rows:
        raise ConfigError(f"{source}: empty file (expected a header row)")
    header = [h.strip() for h in rows[0]]
    if len(set(header)) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise ConfigError(f"{source}: column {dup!r} appears twice in the header")
    known = {"t"}
    for pre in CSV_PREFIX.values():
        known.update(f"{pre}{i + 1}" for i in range(n))
    for h in header:
        if h not in known:
            more = ""
            for pre in CSV_PREFIX.values():
                rest = h[len(pre):]
                if h.startswith(pre) and rest.isdigit() and int(rest) > n:
                    more = f" (the arm has {n} joints: {pre}1..{pre}{n})"
            raise ConfigError(f"{source}: unknown column {h!r}{more} (known: t, q1.., qd1.., I1.., u1.., F1..)")
    data = np.full((len(rows) - 1, len(header)), np.nan)
    for r, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise ConfigError(f"{source}: row {r + 2}: {len(row)} fields, the header has {len(header)}")
        for c, cell in enumerate(row):
            try:
                data[r, c] = float(cell)
            except ValueError:
                raise ConfigError(f"{source}: row {r + 2}: {header[c]} = {cell.strip()!r} is not a number") from None
    col = {h: data[:, i] for i, h in enumerate(header)}
    channels = {}
    for name, pre in CSV_PREFIX.items():
        cols = [f"{pre}{i + 1}" for i in range(n)]
        present = [c for c in cols if c in col]
        if not present:
            continue
        if name == "force":  # the wall force is along x: F1 carries it, F2..Fn are zero if present
            if "F1" not in col:
                raise ConfigError(f"{source}: force columns without F1 (the wall force's x component)")
            a = np.zeros((data.shape[0], n))
            for i, c in enumerate(cols):
                if c in col:
                    a[:, i] = col[c]
            channels[name] = a
            continue
        if len(present) != n:
            missing = [c for c in cols if c not in col]
            raise ConfigError(f"{source}: channel {name!r} needs columns {', '.join(cols)}; missing {', '.join(missing)}")
        channels[name] = np.stack([col[c] for c in cols], axis=1)
    t = col.get("t")
    return t, channels, 2


def write_csv(path: str | Path, t: np.ndarray, channels: dict[str, np.ndarray]) -> None:
    """Write a record in the CSV format load_record reads (for examples and tests)."""
    cols, names = [t[:, None]], ["t"]
    for name, pre in CSV_PREFIX.items():
        if name in channels:
            a = channels[name] if name != "force" else channels[name][:, :1]
            cols.append(a)
            names += [f"{pre}{i + 1}" for i in range(a.shape[1])]
    data = np.concatenate(cols, axis=1)
    lines = [",".join(names)] + [",".join(repr(float(v)) if math.isfinite(v) else "nan" for v in row) for row in data]
    Path(path).write_text("\n".join(lines) + "\n")
