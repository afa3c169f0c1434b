"""The [tune] table: what to tune, within which bounds, on which scenarios, for how long.

    [tune]
    method = "lbfgsb"              # lbfgsb | gauss_newton | sqp | adam | lbfgs | cmaes | random (same objective, bounds, penalty)
    gains = ["Kp", "Kd", "Kc", "gamma_xi", "gamma_f"]   # names in [proposed] or [standard]
    iterations = 40                # adam / lbfgs steps, lbfgsb evaluation rounds, CMA-ES generations, random batches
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
    weight_effort = 1.0            # x hinge(effort / limit - 1)^2, a smooth penalty
    hinge = "relu"                 # relu (C1, flat up to the limit) | softplus (C-infinity: softplus(s x) / s)
    hinge_sharpness = 100.0        # s of the softplus hinge, per unit of effort / limit (its value at the limit: ln 2 / s)
    effort = "peak"                # peak | rms voltage
    voltage_limit = "initial"      # a number in V, or "initial": the initial gains' value per scenario
    voltage_margin = 1.0           # the limit is voltage_margin x that
    mode = "auto"                  # auto | reverse | forward (jax.jacfwd); auto: forward for <= FORWARD_MAX_SCALARS tuned scalars
    divergence_loss = 1.0          # loss of a diverged scenario (constant: no gradient)
    [tune.bounds]
    Kp = [200.0, 10000.0]          # optional per gain; default the controller's tune_bounds, else [initial / 10, initial x 10]
    [tune.lbfgsb]                  # scipy's L-BFGS-B in z = box-normalised log-gains, full training set
    memory_size = 10               # >= 1: curvature pairs kept
    max_linesearch_steps = 20      # >= 1: evaluations per line search, at most
    starts = 1                     # >= 1: L-BFGS-B runs in lockstep, their points one batched call
    screen = 0                     # >= 0: forward-only space-filling points screened first (starts from the best)
    factr = 1e4                    # >= 0: stop when the loss falls by < factr x eps (absolute when the loss < 1)
    pgtol = 1e-10                  # >= 0: stop when the projected gradient in y = z / initial_step falls below it
    initial_step = 1.0             # in (0, 1]: the first trial step's length, a fraction of the box
    [tune.gauss_newton]            # Levenberg-Marquardt on the residuals (objective = "mean"), z as lbfgsb's
    damping = 1e-3                 # > 0: the initial lambda, x diag(J^T J)
    max_step = 0.2                 # in (0, 1]: the largest move of one coordinate per step, a fraction of the box
    ftol = 1e-6                    # >= 0: stop when an accepted step lowers the loss by less than this fraction
    [tune.sqp]                     # trust-region SQP: BFGS (or Gauss-Newton) on the tracking loss, each voltage limit linearised
    explore = 8                    # >= 0: CMA-ES generations ([tune.cmaes]) first; SQP starts from their best
    radius = 0.1                   # in (0, 1]: the initial trust-region radius, a fraction of the box
    peaks = 0                      # 0-16: other local maxima of each scenario's voltage linearised beside its peak
    exact_model = false            # also solve the model exactly (bounded least squares), keep the lower step
    correct = false                # retry a rejected trial once with the limits' observed curvature (second-order correction)
    hessian = "bfgs"               # bfgs | gauss_newton: the tracking loss's curvature (Gauss-Newton: 2 J^T J of its residuals)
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
from fatjax.util import levenberg
from fatjax.util.schema import ConfigError, Field, check_names, check_value, is_number, number, suggest

METHODS = ("adam", "lbfgs", "lbfgsb", "gauss_newton", "sqp", "cmaes", "random")

# The [tune] table's keys, declared as the controller tables declare theirs (fatjax.util.schema.Field:
# check_value checks the kind, finiteness, the choices and "positive" / "nonneg" floats). The
# ranges check_value does not know are named in Field.check and checked by _check below, with
# their own messages: "int+" a positive integer, "min:N" an integer >= N, "seed" an integer in
# [0, 2^32), "frac" a number in (0, 1] (a fraction of the log-bound width), "alpha" in [0, 1).
# Structured keys (gains, voltage_limit, bounds, dist, the method tables) are checked by hand.
_INT = "int+"
TUNE_FIELDS: dict[str, Field] = {
    "method": Field("str", "lbfgsb", choices=METHODS, doc="the tuner; `fatjax-tune race` runs them all"),
    "iterations": Field("int", 40, _INT, doc="adam / lbfgs steps, lbfgsb evaluation rounds, CMA-ES generations, random batches"),
    "learning_rate": number(0.08, "positive", "adam's step size in log-gain units"),
    "schedule": Field("str", "cosine", choices=("constant", "cosine"), doc="adam's learning-rate schedule"),
    "clip_norm": number(1.0, "positive", "adam: clip_by_global_norm on the log-gain gradient"),
    "batch": Field("int", 8, _INT, doc="adam: training scenarios per step"),
    "train_samples": Field("int", 8, _INT, doc="size of the training set (>= batch)"),
    "validation_samples": Field("int", 16, _INT, doc="held-out scenarios, sampled with validation_seed"),
    "validate_every": Field("int", 5, _INT, doc="iterations between validations"),
    "checkpoint_every": Field("int", 5, _INT, doc="iterations between checkpoints"),
    "seed": Field("int", 0, "seed", doc="training scenarios and the methods' random streams"),
    "validation_seed": Field("int", 1, "seed", doc="validation scenarios (must differ from seed)"),
    "objective": Field("str", "mean", choices=("mean", "cvar"), doc="aggregate of the scenario losses"),
    "cvar_alpha": Field("float", 0.8, "alpha", doc="CVaR level in [0, 1)"),
    "weight_current": number(0.0, "nonneg", "x mse_current"),
    "weight_effort": number(1.0, "nonneg", "x hinge(effort / limit - 1)^2"),
    "hinge": Field("str", "relu", choices=("relu", "softplus"), doc="the effort penalty's hinge: relu, or softplus(s x) / s (smooth, nonzero slope at the limit)"),
    "hinge_sharpness": number(100.0, "positive", "s of the softplus hinge, per unit of effort / limit"),
    "effort": Field("str", "peak", choices=("peak", "rms"), doc="peak or RMS voltage"),
    "voltage_margin": number(1.0, "positive", "the limit is voltage_margin x voltage_limit"),
    "mode": Field("str", "auto", choices=("auto", "reverse", "forward"), doc="gradient mode; auto by the number of tuned scalars (reverse mode with rolled stages, simulation.stages)"),
    "divergence_loss": number(1.0, "positive", "loss of a diverged scenario (constant: no gradient)"),
}
_STRUCTURED: dict[str, Any] = {"gains": None, "voltage_limit": "initial", "bounds": {}, "dist": {}}

# [tune.<method>]: key -> Field (defaults; Field.check as above, plus "nonneg" floats).
METHOD_FIELDS: dict[str, dict[str, Field]] = {
    "adam": {},
    "lbfgs": {"memory_size": Field("int", 10, "min:1"), "max_linesearch_steps": Field("int", 20, "min:1")},
    "lbfgsb": {
        "memory_size": Field("int", 10, "min:1", doc="curvature pairs kept (scipy's maxcor)"),
        "max_linesearch_steps": Field("int", 20, "min:1", doc="evaluations per line search, at most (scipy's maxls)"),
        "starts": Field("int", 1, "min:1", doc="L-BFGS-B runs in lockstep, their points one batched call"),
        "screen": Field("int", 0, "min:0", doc="forward-only space-filling points screened before the runs start"),
        "factr": number(1e4, "nonneg", "stop when the loss falls by less than factr x machine epsilon (absolute below 1)"),
        "pgtol": number(1e-10, "nonneg", "stop when the projected gradient (in y = z / initial_step) is below this"),
        "initial_step": Field("float", 1.0, "frac", doc="length of the first trial step, as a fraction of the box (L-BFGS-B runs in z / initial_step)"),
    },
    "gauss_newton": {
        "damping": number(levenberg.INITIAL_DAMPING, "positive", "Levenberg-Marquardt's initial damping lambda (x diag(J^T J))"),
        "max_step": Field("float", 0.2, "frac", doc="the largest move of one coordinate in one step, a fraction of the box"),
        "ftol": number(1e-6, "nonneg", "stop when an accepted step lowers the loss by less than this fraction of it"),
    },
    "sqp": {
        "explore": Field("int", 8, "min:0", doc="CMA-ES generations ([tune.cmaes]) before SQP starts from their best point"),
        "radius": Field("float", 0.1, "frac", doc="the initial trust-region radius (infinity norm), a fraction of the box"),
        "peaks": Field("int", 0, low=0, below=17, doc="candidate peaks: each scenario's highest other local maxima in time of "
                       "|u_j| (step-start samples) linearised beside its peak, the model's limit their largest"),
        "exact_model": Field("bool", False, doc="also solve the model exactly (one bounded least-squares problem, "
                             "scipy's BVLS; tune.hinge = \"relu\") and take the lower of that and the descent solve"),
        "correct": Field("bool", False, doc="a rejected trial is retried once with the model's limits raised by what "
                         "their linearisation under-predicted there (a second-order correction: one more forward call)"),
        "hessian": Field("str", "bfgs", choices=("bfgs", "gauss_newton"), doc="the tracking loss's curvature in the model: "
                         "damped BFGS, or the Gauss-Newton matrix 2 J^T J of its residuals (forward mode, at each accepted point)"),
    },
    "cmaes": {"population": Field("int", 0, "min:2"), "sigma0": Field("float", 0.2, "frac")},
    "random": {"population": Field("int", 0, "min:1")},
}

_DEFAULTS: dict[str, Any] = {
    **{k: f.default for k, f in TUNE_FIELDS.items()},
    **_STRUCTURED,
    **{m: {} for m in METHODS},
}


def _check(key: str, f: Field, value: Any, given: bool = True) -> Any:
    """check_value, then the tune-specific range named in f.check (defaults are not range-checked:
    population 0 means "pycma's default")."""
    if f.check == _INT:
        if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
            raise ConfigError(f"{key}: must be a positive integer, got {value!r}")
        return value
    if f.check == "seed":
        return check_seed(value, key)
    value = check_value(key, f, value, 0)
    if f.check.startswith("min:") and given and value < int(f.check[4:]):
        raise ConfigError(f"{key}: must be at least {int(f.check[4:])}, got {value!r}")
    if f.check == "frac" and not 0.0 < value <= 1.0:
        raise ConfigError(f"{key}: must lie in (0, 1] (a fraction of the log-bound width), got {value!r}")
    if f.check == "alpha" and not 0.0 <= value < 1.0:
        raise ConfigError(f"{key}: must lie in [0, 1), got {value!r}")
    return value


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
    hinge: str
    hinge_sharpness: float
    effort: str
    voltage_limit: float | str
    voltage_margin: float
    mode: str
    divergence_loss: float
    options: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)  # {method: {key: value}}

    def opts(self, method: str | None = None) -> Mapping[str, Any]:
        """The [tune.<method>] keys, defaults filled in."""
        return self.options.get(method or self.method, {})

    def sqp_peaks(self) -> int:
        """The candidate peaks sqp's Jacobian carries: tune.sqp.peaks, 0 unless the effort is the peak voltage
        (where sqp runs, check_sqp_model refuses the combination before this)."""
        return int(self.opts("sqp")["peaks"]) if self.effort == "peak" else 0

    def sqp_gauss_newton(self) -> bool:
        """Whether sqp's Jacobian also carries the Gauss-Newton matrix of the smooth part (tune.sqp.hessian)."""
        return self.opts("sqp")["hessian"] == "gauss_newton"

    def budget(self) -> dict[str, Any]:
        """What two tuning jobs must share to be compared fairly."""
        keys = ("method", "iterations", "batch", "train_samples", "validation_samples", "seed", "validation_seed", "learning_rate", "schedule")
        return {k: getattr(self, k) for k in keys}


def _num(x: Any) -> bool:
    return is_number(x) and math.isfinite(float(x))


def validate_tune_table(table: Mapping[str, Any]) -> None:
    """Structural checks that need no other table (run by parse_tune, in fatjax-tune's entry
    point before any compilation; load_config keeps [tune] raw)."""
    for key in table:
        if key not in _DEFAULTS:
            raise ConfigError(f"tune.{key}: unknown key{suggest(key, _DEFAULTS)}")
    for key, f in TUNE_FIELDS.items():
        if key in table:
            _check(f"tune.{key}", f, table[key])
    vl = table.get("voltage_limit", "initial")
    if not (vl == "initial" or (_num(vl) and vl > 0)):
        raise ConfigError(f"tune.voltage_limit: expected a positive number of volts or \"initial\", got {vl!r}")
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


def check_sqp_model(opts: Mapping[str, Any], effort: str, hinge: str) -> None:
    """The sqp model's options against the loss they model (checked where sqp will run: tune.method, or a
    race's --methods): candidate peaks need the peak voltage as effort, the exact solve the relu hinge."""
    if opts["peaks"] and effort != "peak":
        raise ConfigError(f"tune.sqp.peaks: candidate peaks model the peak voltage; tune.effort is {effort!r} (set peaks = 0)")
    if opts["exact_model"] and hinge != "relu":
        raise ConfigError(f"tune.sqp.exact_model: the exact solve needs tune.hinge = \"relu\", got {hinge!r} (set exact_model = false)")


def method_options(method: str, table: Any) -> dict[str, Any]:
    """The validated [tune.<method>] table with defaults filled in."""
    where = f"tune.{method}"
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: expected a table of {method} options, got {table!r}")
    fields = METHOD_FIELDS[method]
    for key in table:
        if key not in fields:
            known = ", ".join(fields) or "none"
            raise ConfigError(f"{where}.{key}: unknown key (known: {known}){suggest(key, fields)}")
    return {key: _check(f"{where}.{key}", f, table.get(key, f.default), given=key in table) for key, f in fields.items()}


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
    gains = check_names("tune.gains", gains, allowed, what="gain name", explain=lambda g, known: (
        f"{g!r} is not a tunable gain of the {kind} controller ({', '.join(known)}){suggest(g, known)}"))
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
    if t["method"] == "gauss_newton" and t["objective"] != "mean":
        raise ConfigError(f"tune.objective: {t['objective']!r} is not a sum of squares; method \"gauss_newton\" needs \"mean\"")
    if t["method"] == "sqp" and t["objective"] != "mean":
        raise ConfigError(f"tune.objective: {t['objective']!r} does not split per scenario; method \"sqp\" needs \"mean\"")
    if t["method"] == "sqp":
        sqp = method_options("sqp", t["sqp"])
        if sqp["explore"] >= t["iterations"]:
            raise ConfigError(f"tune.sqp.explore: {sqp['explore']} CMA-ES generations leave no SQP iteration within tune.iterations = {t['iterations']}")
        check_sqp_model(sqp, t["effort"], t["hinge"])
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
