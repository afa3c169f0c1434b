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
from collections.abc import Mapping
from typing import Any

import numpy as np

from fatjax.config.load import SCHEMA, Config, ConfigError
from fatjax.config.owned import IDENTIFY
from fatjax.util.schema import check_table, check_value, suggest

PLANT_TABLES = ("robot", "motor", "wall", "payload")
OWNED = ("identify", "tune", "sweep")  # tables of the layers above config, not config keys
# Switching times are plant keys but not constants of a smooth model: the payload jumps at them,
# so the residuals are piecewise constant in them and their derivative is zero almost everywhere.
NOT_FITTABLE = {"payload.t_on": "a switching time", "payload.t_off": "a switching time"}
STATE_CHANNELS = ("q", "qd", "current")
DEFAULT_BOUND_FACTOR = 10.0
MIN_WINDOW_SAMPLES = 5
# The fields of [identify] (kinds, defaults, checks, docs: fatjax.config.owned.IDENTIFY) go through
# fatjax.util.schema.check_table like every other table; this module adds the checks that need the
# loaded config (which keys are plant constants, their widths, bounds around the initial values).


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


def check_fit_key(cfg: Config, key: str) -> str | None:
    """None if `key` is a fittable plant constant of cfg, else why not (a message tail after
    "identify.fit: ").

    The config's own tables (plant, task, simulation and the registered controllers') say which
    keys exist; a key outside the plant tables is static (a string, integer or flag that sets the
    structure of the run) or not a plant constant (a gain, a task or simulation number).
    """
    table, _, field = key.partition(".")
    known = {f"{t}.{k}" for t, body in cfg.tables.items() if t not in OWNED for k in body}
    if key not in known:
        return f"{key!r} is not a config key{suggest(key, sorted(known))}"
    if table not in PLANT_TABLES:
        value = cfg.get(key)
        numeric = isinstance(value, float) or (
            isinstance(value, list) and value and all(isinstance(v, float) for v in value))
        if not numeric:
            return f"{key!r} is static (it sets the structure of the run), not a plant constant"
        return f"{key!r} is not a plant constant (the open-loop replay fits [robot], [motor], [wall] and [payload] constants)"
    if key in NOT_FITTABLE:
        return f"{key!r} is {NOT_FITTABLE[key]}, not a constant the fit can move"
    if SCHEMA[table][field].kind not in ("float", "vec"):
        return f"{key!r} is static (it sets the structure of the run), not a plant constant"
    return None


_POSITIVE = dataclasses.replace(IDENTIFY["initial_scale"], default=None, doc="")  # a positive number or list of them


def _per_entry(key: str, v: Any, width: int) -> np.ndarray:
    """A positive number (broadcast) or a list of `width` positive numbers -> (width,) array."""
    v = check_value(key, _POSITIVE, v)
    if isinstance(v, list):
        if len(v) != width:
            raise ConfigError(f"{key}: expected {width} values (one per entry), got {len(v)}")
        return np.array(v, float)
    return np.full(width, v)


def parse_identify(cfg: Config) -> IdentifySpec:
    """The validated [identify] table of `cfg` (ConfigError naming the key otherwise)."""
    raw = cfg.tables.get("identify")
    if raw is None:
        raise ConfigError(f"[identify]: {cfg.source} has no [identify] table (see docs/identification.md)")
    t = check_table("identify", IDENTIFY, raw, cfg.n_links)
    for key in t["fit"]:
        why = check_fit_key(cfg, key)
        if why is not None:
            raise ConfigError(f"identify.fit: {why}")
    keys = tuple(t["fit"])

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

    def config_of(key: str) -> np.ndarray:
        return np.array([config_values[i] for i, (k, _) in enumerate(entries) if k == key])

    for name, v in zip(names, config_values, strict=True):
        if v <= 0:
            raise ConfigError(f"identify.fit: {name} = {v:g} in the config; the fit works in log space and needs positive values")
    for table in ("initial", "bounds"):
        for k in t[table]:
            if k not in keys:
                raise ConfigError(f"identify.{table}.{k}: is not in identify.fit{suggest(k, keys)}")
    scale = t["initial_scale"]
    scales = _per_entry("identify.initial_scale", scale, len(entries)) if isinstance(scale, list) else np.full(len(entries), scale)
    initial = np.concatenate([
        _per_entry(f"identify.initial.{key}", t["initial"][key], widths[key]) if key in t["initial"] else config_of(key)
        for key in keys
    ]) * np.where([k not in t["initial"] for k, _ in entries], scales, 1.0)
    lower, upper = [], []
    for key in keys:
        if key in t["bounds"]:
            b = t["bounds"][key]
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

    channels = tuple(t["channels"])
    for k in raw.get("noise", {}):
        if k not in channels:
            raise ConfigError(f"identify.noise.{k}: not a matched channel (identify.channels = {list(channels)}){suggest(k, channels)}")
    noise = {c: _per_entry(f"identify.noise.{c}", t["noise"][c], 1 if c == "force" else cfg.n_links) for c in channels}
    return IdentifySpec(
        keys, tuple(entries), tuple(names), config_values, initial, lo, hi, channels, noise,
        t["window"], t["max_step"], t["free_initial"], t["iterations"], t["tolerance"], t["sv_threshold"], t["rate"],
        t["voltage"],
    )
