"""The [identify] table: which plant constants to fit, their bounds and initial values, which
channels to match and their noise levels, the shooting windows and the solver's limits.

Parsed right after load_config and before anything is compiled: every error is a ConfigError
whose message is one line naming the key (`identify.bounds.motor.resistance: ...`).

    [identify]
    fit = ["robot.link_masses", "motor.resistance"]   # batchable plant keys; vectors fit per entry
    channels = ["q", "qd", "current"]                 # matched channels (q, qd, current, force)
    window = 0.1                                      # s, multiple-shooting window
    [identify.noise]                                  # 1-sigma per channel: a number or one per joint
    q = 1e-3
    [identify.bounds]                                 # [lower, upper]: numbers or one list per entry
    "robot.link_masses" = [0.05, 5.0]
    [identify.initial]                                # the fit's starting values (default: the config's)
    "robot.link_masses" = [0.65, 0.35]
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from fatjax.config.load import SCHEMA, Config, ConfigError
from fatjax.util.schema import suggest

PLANT_TABLES = ("robot", "motor", "wall", "payload")
OWNED = ("identify", "tune", "sweep")  # tables of the layers above config, not config keys
# Switching times are plant keys but not constants of a smooth model: the payload jumps at them,
# so the residuals are piecewise constant in them and their derivative is zero almost everywhere.
NOT_FITTABLE = {"payload.t_on": "a switching time", "payload.t_off": "a switching time"}
CHANNELS = ("q", "qd", "current", "force")
"""Channels the fit can match. voltage is the replay's input, never matched."""
STATE_CHANNELS = ("q", "qd", "current")
DEFAULT_WINDOW = 0.1  # s
VOLTAGE_MODES = ("linear", "hold")  # the voltage between recorded instants (fatjax.identify.replay)
DEFAULT_MAX_STEP = 1e-3  # s
DEFAULT_BOUND_FACTOR = 10.0
MIN_WINDOW_SAMPLES = 5
DEFAULT_NOISE = {"q": 1e-3, "qd": 1e-2, "current": 1e-2, "force": 0.1}  # rad, rad/s, A, N

KEYS = {
    "fit", "channels", "window", "max_step", "noise", "bounds", "initial", "initial_scale", "free_initial",
    "iterations", "tolerance", "sv_threshold", "rate", "voltage",
}


@dataclasses.dataclass(frozen=True)
class IdentifySpec:
    """A parsed [identify] table. Arrays are float64 numpy, one entry per fitted scalar.

    keys: the fitted config keys in order; entries: (key, index or None) per fitted scalar
    (index into a per-joint vector); names: "robot.link_masses[0]"-style labels;
    truth_like: the config's values of the entries; initial, lower, upper: (P,) in the keys'
    units; channels: matched channel names; noise: {channel: (width,) 1-sigma in the channel's
    units}; window, max_step: s; rate: Hz for a file without a time column (None: required t).
    """

    keys: tuple[str, ...]
    entries: tuple[tuple[str, int | None], ...]
    names: tuple[str, ...]
    config_values: np.ndarray
    initial: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    channels: tuple[str, ...]
    noise: Mapping[str, np.ndarray]
    window: float
    max_step: float
    free_initial: bool
    iterations: int
    tolerance: float
    sv_threshold: float
    rate: float | None
    voltage: str = "linear"

    @property
    def n_params(self) -> int:
        return len(self.entries)

    def with_initial(self, initial: np.ndarray) -> IdentifySpec:
        return dataclasses.replace(self, initial=np.asarray(initial, float))

    def with_noise(self, noise: Mapping[str, np.ndarray]) -> IdentifySpec:
        return dataclasses.replace(self, noise={k: np.asarray(v, float) for k, v in noise.items()})


def _plant_keys() -> list[str]:
    return [f"{t}.{k}" for t in PLANT_TABLES for k, f in SCHEMA[t].items() if f.kind in ("float", "vec")]


def check_fit_key(cfg: Config, key: Any) -> str:
    """Raise ConfigError unless `key` is a fittable plant constant of cfg; returns it.

    The config's own tables (plant, task, simulation and the registered controllers') say which
    keys exist; a key outside the plant tables is static (a string, integer or flag that sets the
    structure of the run) or not a plant constant (a gain, a task or simulation number).
    """
    where = "identify.fit"
    if not isinstance(key, str):
        raise ConfigError(f"{where}: expected dotted config keys (strings), got {key!r}")
    table, _, field = key.partition(".")
    known = {f"{t}.{k}" for t, body in cfg.tables.items() if t not in OWNED for k in body}
    if key not in known:
        raise ConfigError(f"{where}: {key!r} is not a config key{suggest(key, sorted(known))}")
    if table not in PLANT_TABLES:
        value = cfg.get(key)
        numeric = isinstance(value, float) or (
            isinstance(value, list) and value and all(isinstance(v, float) for v in value))
        if not numeric:
            raise ConfigError(f"{where}: {key!r} is static (it sets the structure of the run), not a plant constant")
        raise ConfigError(f"{where}: {key!r} is not a plant constant (the open-loop replay fits [robot], [motor], [wall] and [payload] constants)")
    if key in NOT_FITTABLE:
        raise ConfigError(f"{where}: {key!r} is {NOT_FITTABLE[key]}, not a constant the fit can move")
    if SCHEMA[table][field].kind not in ("float", "vec"):
        raise ConfigError(f"{where}: {key!r} is static (it sets the structure of the run), not a plant constant")
    return key


def _number(key: str, v: Any, positive: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{key}: expected a finite number, got {v!r}")
    if positive and v <= 0:
        raise ConfigError(f"{key}: must be positive, got {v!r}")
    return float(v)


def _per_entry(key: str, v: Any, width: int, positive: bool = True) -> np.ndarray:
    """A number (broadcast) or a list of `width` numbers -> (width,) array."""
    if isinstance(v, list):
        if len(v) != width:
            raise ConfigError(f"{key}: expected {width} values (one per entry), got {len(v)}")
        return np.array([_number(key, x, positive) for x in v])
    return np.full(width, _number(key, v, positive))


def _table(raw: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    t = raw.get(name, {})
    if not isinstance(t, Mapping):
        raise ConfigError(f"identify.{name}: expected a table, got {t!r}")
    return t


def parse_identify(cfg: Config) -> IdentifySpec:
    """The validated [identify] table of `cfg` (ConfigError naming the key otherwise)."""
    raw = cfg.tables.get("identify")
    if raw is None:
        raise ConfigError(f"[identify]: {cfg.source} has no [identify] table (see docs/identification.md)")
    for k in raw:
        if k not in KEYS:
            raise ConfigError(f"identify.{k}: unknown key{suggest(k, KEYS)}")
    fit = raw.get("fit")
    if not isinstance(fit, list) or not fit:
        raise ConfigError(f"identify.fit: expected a non-empty list of plant keys, got {fit!r}")
    keys = tuple(check_fit_key(cfg, k) for k in fit)
    if len(set(keys)) != len(keys):
        twice = next(k for k in keys if keys.count(k) > 1)
        raise ConfigError(f"identify.fit: names {twice!r} twice")
    n = cfg.n_links

    entries: list[tuple[str, int | None]] = []
    names: list[str] = []
    values: list[float] = []
    for key in keys:
        v = cfg.get(key)
        if isinstance(v, list):
            entries += [(key, i) for i in range(len(v))]
            names += [f"{key}[{i}]" for i in range(len(v))]
            values += [float(x) for x in v]
        else:
            entries.append((key, None))
            names.append(key)
            values.append(float(v))
    config_values = np.array(values)
    widths = {key: sum(1 for k, _ in entries if k == key) for key in keys}

    def gather(table: str, default: Any, positive: bool = True) -> np.ndarray:
        t = _table(raw, table)
        for k in t:
            if k not in keys:
                why = "is not in identify.fit" if k in _plant_keys() else "is not a fitted key"
                raise ConfigError(f"identify.{table}.{k}: {why}{suggest(k, keys)}")
        parts = []
        for key in keys:
            if key in t:
                parts.append(_per_entry(f"identify.{table}.{key}", t[key], widths[key], positive))
            else:
                parts.append(default(key))
        return np.concatenate(parts)

    def config_of(key: str) -> np.ndarray:
        return np.array([config_values[i] for i, (k, _) in enumerate(entries) if k == key])

    scale = raw.get("initial_scale", 1.0)
    scales = np.ones(len(entries))
    if scale != 1.0:
        if isinstance(scale, list):
            scales = _per_entry("identify.initial_scale", scale, len(entries))
        else:
            scales[:] = _number("identify.initial_scale", scale, positive=True)
    for name, v in zip(names, config_values, strict=True):
        if v <= 0:
            raise ConfigError(f"identify.fit: {name} = {v:g} in the config; the fit works in log space and needs positive values")
    initial = gather("initial", lambda key: config_of(key)) * np.where(
        [k not in _table(raw, "initial") for k, _ in entries], scales, 1.0)
    bounds_t = _table(raw, "bounds")
    for k in bounds_t:
        if k not in keys:
            raise ConfigError(f"identify.bounds.{k}: is not in identify.fit{suggest(k, keys)}")
    lower, upper = [], []
    for key in keys:
        if key in bounds_t:
            b = bounds_t[key]
            if not isinstance(b, list) or len(b) != 2:
                raise ConfigError(f"identify.bounds.{key}: expected [lower, upper], got {b!r}")
            lo = _per_entry(f"identify.bounds.{key}", b[0], widths[key])
            hi = _per_entry(f"identify.bounds.{key}", b[1], widths[key])
        else:
            lo, hi = config_of(key) / DEFAULT_BOUND_FACTOR, config_of(key) * DEFAULT_BOUND_FACTOR
        lower.append(lo)
        upper.append(hi)
    lo, hi = np.concatenate(lower), np.concatenate(upper)
    for i, name in enumerate(names):
        key = entries[i][0]
        if not lo[i] < hi[i]:
            raise ConfigError(f"identify.bounds.{key}: lower {lo[i]:g} is not below upper {hi[i]:g} ({name})")
        if not lo[i] < initial[i] < hi[i]:
            raise ConfigError(
                f"identify.bounds.{key}: [{lo[i]:g}, {hi[i]:g}] does not contain the initial value {initial[i]:g} of {name}"
            )

    channels = raw.get("channels", ["q", "qd", "current"])
    if not isinstance(channels, list) or not channels:
        raise ConfigError(f"identify.channels: expected a non-empty list of {', '.join(CHANNELS)}, got {channels!r}")
    for c in channels:
        if c not in CHANNELS:
            hint = " (voltage is the replay's input, not a matched channel)" if c == "voltage" else suggest(c, CHANNELS)
            raise ConfigError(f"identify.channels: unknown channel {c!r}{hint}")
    if len(set(channels)) != len(channels):
        twice = next(c for c in channels if channels.count(c) > 1)
        raise ConfigError(f"identify.channels: names {twice!r} twice")
    noise_t = _table(raw, "noise")
    for k in noise_t:
        if k not in channels:
            raise ConfigError(f"identify.noise.{k}: not a matched channel (identify.channels = {channels}){suggest(k, channels)}")
    noise = {}
    for c in channels:
        width = 1 if c == "force" else n
        noise[c] = _per_entry(f"identify.noise.{c}", noise_t.get(c, DEFAULT_NOISE[c]), width)

    window = _number("identify.window", raw.get("window", DEFAULT_WINDOW), positive=True)
    max_step = _number("identify.max_step", raw.get("max_step", DEFAULT_MAX_STEP), positive=True)
    free = raw.get("free_initial", True)
    if not isinstance(free, bool):
        raise ConfigError(f"identify.free_initial: expected true or false, got {free!r}")
    iters = raw.get("iterations", 50)
    if isinstance(iters, bool) or not isinstance(iters, int) or iters < 1:
        raise ConfigError(f"identify.iterations: must be a positive integer, got {iters!r}")
    tol = _number("identify.tolerance", raw.get("tolerance", 1e-7), positive=True)
    svt = _number("identify.sv_threshold", raw.get("sv_threshold", 1e-6), positive=True)
    if svt >= 1:
        raise ConfigError(f"identify.sv_threshold: a relative threshold must be below 1, got {svt!r}")
    rate = raw.get("rate")
    if rate is not None:
        rate = _number("identify.rate", rate, positive=True)
    voltage = raw.get("voltage", "linear")
    if voltage not in VOLTAGE_MODES:
        raise ConfigError(f"identify.voltage: expected one of {', '.join(VOLTAGE_MODES)}, got {voltage!r}")
    return IdentifySpec(
        keys, tuple(entries), tuple(names), config_values, initial, lo, hi, tuple(channels), noise,
        window, max_step, free, iters, tol, svt, rate, voltage,
    )
