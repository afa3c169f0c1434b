"""The [tune] table: what to tune, within which bounds, on which scenarios, for how long.

    [tune]
    method = "adam"                # adam | lbfgs | cmaes | random (same objective, bounds, penalty)
    gains = ["Kp", "Kd", "Kc", "gamma_xi", "gamma_f"]   # names in [proposed] or [standard]
    iterations = 40                # adam / lbfgs steps, CMA-ES generations, random batches
    learning_rate = 0.08           # adam's keys: learning_rate, schedule, clip_norm, batch
    schedule = "cosine"            # constant | cosine
    clip_norm = 1.0                # clip_by_global_norm on the log-gain gradient
    batch = 8                      # training scenarios per step (a fixed minibatch size)
    train_samples = 8              # size of the training set (>= batch)
    validation_samples = 16        # held-out scenarios, sampled with validation_seed
    validate_every = 5
    checkpoint_every = 5
    seed = 0
    validation_seed = 1
    objective = "mean"             # mean | cvar  (CVaR at cvar_alpha: mean of the worst 1 - alpha)
    cvar_alpha = 0.8
    weight_current = 0.0           # x mse_current
    weight_effort = 1.0            # x relu(effort / limit - 1)^2, a smooth (C1) penalty
    effort = "peak"                # peak | rms voltage
    voltage_limit = "initial"      # a number in V, or "initial": the initial gains' value per scenario
    voltage_margin = 1.0           # the limit is voltage_margin x that
    mode = "reverse"               # reverse | forward (jax.jacfwd)
    divergence_loss = 1.0          # loss of a diverged scenario (constant: no gradient)
    [tune.bounds]
    Kp = [200.0, 10000.0]          # optional per gain; default the controller's tune_bounds, else [initial / 10, initial x 10]
    [tune.lbfgs]                   # optax.lbfgs + zoom line search on the full training set
    memory_size = 10               # >= 1: curvature pairs kept
    max_linesearch_steps = 20      # >= 1: value-and-gradient evaluations per line search, at most
    [tune.cmaes]                   # pycma, candidates x scenarios in one batched call per generation
    population = 10                # >= 2 candidates per generation; omitted: pycma's 4 + 3 ln(d)
    sigma0 = 0.2                   # initial step size, as a fraction of each log-bound width, in (0, 1]
    [tune.random]                  # uniform in log space within the bounds (the floor)
    population = 10                # >= 1 candidates per iteration, one batched call; omitted: as CMA-ES's
                                   # default, so a race compiles one batched (candidates x scenarios) call
    [tune.dist."payload.mass"]     # the scenario distribution, as in [sweep.dist]
    kind = "uniform"
    low = 0.0
    high = 4.0
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

from fatjax.config.load import Config
from fatjax.controllers import registry
from fatjax.util.schema import ConfigError, suggest

METHODS = ("adam", "lbfgs", "lbfgsb", "cmaes", "random")

# [tune.<method>]: key -> (default, kind, minimum); kind "int" or "float"; "float01" lies in (0, 1].
METHOD_KEYS: dict[str, dict[str, tuple[Any, str, float]]] = {
    "adam": {},
    "lbfgs": {"memory_size": (10, "int", 1), "max_linesearch_steps": (20, "int", 1)},
    "lbfgsb": {
        "memory_size": (10, "int", 1), "max_linesearch_steps": (20, "int", 1), "starts": (1, "int", 1), "screen": (0, "int", 0),
        "factr": (1e4, "nonneg", 0.0), "pgtol": (1e-10, "nonneg", 0.0),
    },
    "cmaes": {"population": (0, "int", 2), "sigma0": (0.2, "float01", 0.0)},
    "random": {"population": (0, "int", 1)},
}

_DEFAULTS: dict[str, Any] = {
    "method": "adam",
    "gains": None,
    "iterations": 40,
    "learning_rate": 0.08,
    "schedule": "cosine",
    "clip_norm": 1.0,
    "batch": 8,
    "train_samples": 8,
    "validation_samples": 16,
    "validate_every": 5,
    "checkpoint_every": 5,
    "seed": 0,
    "validation_seed": 1,
    "objective": "mean",
    "cvar_alpha": 0.8,
    "weight_current": 0.0,
    "weight_effort": 1.0,
    "effort": "peak",
    "voltage_limit": "initial",
    "voltage_margin": 1.0,
    "mode": "auto",
    "divergence_loss": 1.0,
    "bounds": {},
    "dist": {},
    **{m: {} for m in METHODS},
}
_CHOICES = {"method": METHODS, "schedule": ("constant", "cosine"), "objective": ("mean", "cvar"), "effort": ("peak", "rms"), "mode": ("auto", "reverse", "forward")}
_POS_INT = ("iterations", "batch", "train_samples", "validation_samples", "validate_every", "checkpoint_every")
_POS_FLOAT = ("learning_rate", "clip_norm", "divergence_loss")
_NONNEG_FLOAT = ("weight_current", "weight_effort")


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    """A validated [tune] table. bounds: {gain: (low, high)} for every tuned gain."""

    controller: str
    method: str
    gains: tuple[str, ...]
    bounds: Mapping[str, tuple[float, float]]
    dists: Mapping[str, Any]
    iterations: int
    learning_rate: float
    schedule: str
    clip_norm: float
    batch: int
    train_samples: int
    validation_samples: int
    validate_every: int
    checkpoint_every: int
    seed: int
    validation_seed: int
    objective: str
    cvar_alpha: float
    weight_current: float
    weight_effort: float
    effort: str
    voltage_limit: float | str
    voltage_margin: float
    mode: str
    divergence_loss: float
    options: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)  # {method: {key: value}}

    def opts(self, method: str | None = None) -> Mapping[str, Any]:
        """The [tune.<method>] keys, defaults filled in."""
        return self.options.get(method or self.method, {})

    def budget(self) -> dict[str, Any]:
        """What two tuning jobs must share to be compared fairly."""
        keys = ("method", "iterations", "batch", "train_samples", "validation_samples", "seed", "validation_seed", "learning_rate", "schedule")
        return {k: getattr(self, k) for k in keys}


def _num(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(float(x))


def validate_tune_table(table: Mapping[str, Any]) -> None:
    """Structural checks that need no other table (run by parse_tune, in fatjax-tune's entry
    point before any compilation; load_config keeps [tune] raw)."""
    for key in table:
        if key not in _DEFAULTS:
            raise ConfigError(f"tune.{key}: unknown key{suggest(key, _DEFAULTS)}")
    for key in _POS_INT:
        if key in table:
            v = table[key]
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ConfigError(f"tune.{key}: must be a positive integer, got {v!r}")
    for key in _POS_FLOAT + _NONNEG_FLOAT + ("cvar_alpha", "voltage_margin"):
        if key in table and not _num(table[key]):
            raise ConfigError(f"tune.{key}: expected a number, got {table[key]!r}")
    for key in _POS_FLOAT:
        if key in table and table[key] <= 0:
            raise ConfigError(f"tune.{key}: must be positive, got {table[key]!r}")
    for key in _NONNEG_FLOAT:
        if key in table and table[key] < 0:
            raise ConfigError(f"tune.{key}: must be non-negative, got {table[key]!r}")
    if "cvar_alpha" in table and not 0.0 <= table["cvar_alpha"] < 1.0:
        raise ConfigError(f"tune.cvar_alpha: must lie in [0, 1), got {table['cvar_alpha']!r}")
    if "voltage_margin" in table and table["voltage_margin"] <= 0:
        raise ConfigError(f"tune.voltage_margin: must be positive, got {table['voltage_margin']!r}")
    for key, options in _CHOICES.items():
        if key in table and table[key] not in options:
            raise ConfigError(f"tune.{key}: {table[key]!r} is not one of {', '.join(options)}{suggest(table[key], options)}")
    vl = table.get("voltage_limit", "initial")
    if not (vl == "initial" or (_num(vl) and vl > 0)):
        raise ConfigError(f"tune.voltage_limit: expected a positive number of volts or \"initial\", got {vl!r}")
    for key in ("seed", "validation_seed"):
        if key in table:
            check_seed(table[key], f"tune.{key}")
    for method in METHODS:
        if method in table:
            method_options(method, table[method])


def check_seed(value: Any, where: str) -> int:
    """A seed is an integer in [0, 2^32); `where` names the key or option (tune.seed, --seed)."""
    if not isinstance(value, int) or isinstance(value, bool):
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if not 0 <= value < 2**32:
        raise ConfigError(f"{where}: must be an integer in [0, 2^32), got {value!r}")
    return value


def method_options(method: str, table: Any) -> dict[str, Any]:
    """The validated [tune.<method>] table with defaults filled in."""
    where = f"tune.{method}"
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: expected a table of {method} options, got {table!r}")
    keys = METHOD_KEYS[method]
    for key in table:
        if key not in keys:
            known = ", ".join(keys) or "none"
            raise ConfigError(f"{where}.{key}: unknown key (known: {known}){suggest(key, keys)}")
    out: dict[str, Any] = {}
    for key, (default, kind, minimum) in keys.items():
        v = table.get(key, default)
        if kind == "int":
            if not isinstance(v, int) or isinstance(v, bool):
                raise ConfigError(f"{where}.{key}: expected an integer, got {v!r}")
            if key in table and v < minimum:
                raise ConfigError(f"{where}.{key}: must be at least {int(minimum)}, got {v!r}")
        elif kind == "nonneg":
            if not _num(v):
                raise ConfigError(f"{where}.{key}: expected a number, got {v!r}")
            if v < 0:
                raise ConfigError(f"{where}.{key}: must be non-negative, got {v!r}")
            v = float(v)
        else:
            if not _num(v):
                raise ConfigError(f"{where}.{key}: expected a number, got {v!r}")
            if not 0.0 < v <= 1.0:
                raise ConfigError(f"{where}.{key}: must lie in (0, 1] (a fraction of the log-bound width), got {v!r}")
            v = float(v)
        out[key] = v
    return out


def parse_tune(cfg: Config) -> TuneSpec:
    """The [tune] table of a loaded config, checked against the controller it tunes."""
    if "tune" not in cfg.tables:
        raise ConfigError("[tune]: the config has no [tune] table (see configs/tune_proposed.toml)")
    raw = dict(cfg["tune"])
    validate_tune_table(raw)
    t = {**_DEFAULTS, **raw}
    kind = cfg["controller"]["kind"]
    spec = registry.get(kind)
    allowed = spec.tunable
    gains = t["gains"] if t["gains"] is not None else list(spec.default_tuned)
    if not isinstance(gains, list) or not gains or not all(isinstance(g, str) for g in gains):
        raise ConfigError(f"tune.gains: expected a non-empty array of gain names, got {gains!r}")
    for g in gains:
        if g not in allowed:
            raise ConfigError(f"tune.gains: {g!r} is not a tunable gain of the {kind} controller ({', '.join(allowed)}){suggest(g, allowed)}")
    if len(set(gains)) != len(gains):
        raise ConfigError(f"tune.gains: duplicate names in {gains!r}")
    bounds_raw = t["bounds"]
    if not isinstance(bounds_raw, Mapping):
        raise ConfigError(f"tune.bounds: expected a table of [low, high] pairs, got {bounds_raw!r}")
    bounds: dict[str, tuple[float, float]] = {}
    for name in bounds_raw:
        if name not in gains:
            raise ConfigError(f"tune.bounds.{name}: not among tune.gains{suggest(name, gains)}")
    for g in gains:
        init = cfg[kind][g]
        init_vals = init if isinstance(init, list) else [init]
        if g in bounds_raw or g in spec.tune_bounds:
            b = bounds_raw[g] if g in bounds_raw else list(spec.tune_bounds[g])
            if not (isinstance(b, list) and len(b) == 2 and all(_num(x) for x in b)):
                raise ConfigError(f"tune.bounds.{g}: expected [low, high], got {b!r}")
            lo, hi = float(b[0]), float(b[1])
        else:
            pos = [v for v in init_vals if v > 0]
            if not pos:
                raise ConfigError(f"tune.bounds.{g}: needed, because the initial value {init!r} is not positive (log-space tuning)")
            lo, hi = min(pos) / 10.0, max(pos) * 10.0
        if lo <= 0:
            raise ConfigError(f"tune.bounds.{g}: the lower bound must be positive (gains are tuned in log space), got {lo!r}")
        if lo >= hi:
            raise ConfigError(f"tune.bounds.{g}: lower bound {lo!r} is not below upper bound {hi!r}")
        outside = [v for v in init_vals if not (_num(v) and lo <= v <= hi)]
        if outside:
            raise ConfigError(
                f"tune.bounds.{g}: the initial {kind}.{g} = {init!r} lies outside [{lo!r}, {hi!r}]; "
                "widen the bound or change the initial gain (gains are never clipped silently)"
            )
        bounds[g] = (lo, hi)
    if t["batch"] > t["train_samples"]:
        raise ConfigError(f"tune.batch: {t['batch']} exceeds tune.train_samples {t['train_samples']}")
    if t["seed"] == t["validation_seed"]:
        raise ConfigError("tune.validation_seed: must differ from tune.seed, so validation scenarios are held out")
    from fatjax.runs.batch import check_keys
    from fatjax.studies.sweep import parse_distributions

    dists = parse_distributions(t["dist"], where="tune.dist")
    check_keys(list(dists), kind)
    options = {m: method_options(m, t[m]) for m in METHODS}
    return TuneSpec(
        controller=kind,
        gains=tuple(gains),
        bounds=bounds,
        dists=dists,
        options=options,
        **{k: t[k] for k in _DEFAULTS if k not in ("gains", "bounds", "dist", *METHODS)},
    )
