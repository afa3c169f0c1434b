"""Typed TOML configuration: parsed and validated once, at the edge, then turned into arrays.

`load_config(path, overrides)` returns a validated Config; `build(config)` returns
the (Params, Static) pair the rollout takes. Every error is a ConfigError whose
message is one line naming the offending key.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from fatjax.sim.events import ContactFit
    from fatjax.sim.tolerance import GridFit

from fatjax.controllers import registry
from fatjax.util.schema import ConfigError, Field, check_value, number, suggest, vector

# Graded grid defaults (fatjax.sim.grid): the largest step is a share of the integrator's stability
# limit of the fastest closed-loop mode, never above the cap. Each controller declares its share
# (ControllerDef.dt_max_share), measured as the largest that keeps mse_task and mse_current of
# the paper's circle with the payload within 1e-4 (relative) of a converged run
# (tests/test_grid.py checks the shipped configs; `fatjax bench` prints the errors).
DT_MAX_CAP = 1e-3
class StabilityError(ConfigError):
    """A step beyond the integrator's stability limit for the config's fastest mode: a finding about a
    grid (fatjax convergence reports it as that grid's row), not a malformed value."""


def repository_config_dir() -> Path:
    """The configs/ folder of the repository this package sits in (fatjax/config/load.py -> the
    repository root), where an editable install, the way the README installs, has the shipped configs."""
    return Path(__file__).resolve().parents[2] / "configs"


# Overrides for a converged reference run (the own scheme, 50x finer than the defaults in the
# flat parts, 10x at the anchors): `fatjax bench` and `fatjax convergence` measure errors against it.
CONVERGED_GRID = {"simulation.grid": "graded", "simulation.dt_max": 2e-5, "simulation.growth": 1.02, "simulation.dt_min": 1e-7}
# simulation.tolerance: below 1e-7 no check is possible (CONVERGED_GRID is held to diffrax's and scipy's
# solutions at 1e-7, tests/test_peers.py); above 1e-2 a metric is hardly computed at all.
TOLERANCE_RANGE = (1e-7, 1e-2)

# The tables of the plant, task and simulation; each registered controller adds its own (schema()).
SCHEMA: dict[str, dict[str, Field]] = {
    "simulation": {
        "duration": number(2.0, "positive", "s, simulated time T"),
        "grid": Field("str", "graded", choices=("graded", "uniform"),
                      doc="step schedule: graded (fine after t = 0 and each payload switch, growing to dt_max) or uniform "
                          "(every step dt); setting dt without grid means uniform"),
        "dt": Field("float", None, "positive", doc="s, the step of a uniform grid (only with grid = uniform)"),
        "dt_max": Field("float", None, "positive", doc="s, graded grid: the largest step; default a share of the integrator's "
                        "stability limit of the fastest closed-loop mode (the check simulation.dt gets), the share declared by "
                        f"the controller (its dt_max_share), at most {DT_MAX_CAP:g} s"),
        "tolerance": Field("float", None, "positive", doc="graded grid: fit the steps to this relative error of mse_task and "
                           "mse_current (two pilot rollouts before the run, fatjax.sim.tolerance; docs/performance.md) instead of "
                           f"setting dt_max, between {TOLERANCE_RANGE[0]:g} and {TOLERANCE_RANGE[1]:g}"),
        "events": Field("str", "none", choices=("none", "contact"),
                        doc="graded grid: contact restarts the steps at dt_min just before each wall contact and release, "
                            "located by a pilot rollout of the config's scenario (fatjax.sim.events; docs/performance.md)"),
        "dt_min": number(1e-6, "positive", "s, graded grid: the first step after t = 0 and after each payload switch"),
        "growth": number(1.05, "positive", "graded grid: ratio of consecutive steps while they grow, 1 < growth <= 2"),
        "integrator": Field("str", "rk4", choices=("rk4", "etd4", "lawson4", "euler"),
                            doc="fixed-step method: rk4; etd4 / lawson4 integrate the current loop's decay (R + Kc)/L exactly "
                                "(exponential RK4, docs/performance.md), so Kc sets no step limit; euler for comparisons"),
        "stages": Field("str", "auto", choices=("auto", "inline", "rolled"),
                        doc="the RK stages of the straightforward formulation (every derivative; the values stay the fast "
                            "formulation's): inline (a copy of the vector field per stage) or rolled (a loop over one copy: one "
                            "copy to compile instead of four, faster only under whole-loop kernels); auto: rolled in "
                            "fatjax-tune's training under whole-loop kernels, else inline (docs/performance.md, \"Rolled stages\")"),
        "save_every": Field("int", 1, "positive", doc="steps between recorded trajectory samples (on a graded grid the samples are as "
                            "non-uniform as the steps; a remainder of steps at the end is not recorded)"),
        "divergence_threshold": number(1e6, "positive", "|q|, |q'| or |I| beyond this counts as divergence"),
        "singularity_margin": number(0.1, "positive", "minimum |sin q2| along h_d (distance from a singular pose)"),
        "precision": Field("str", "float64", choices=("float64", "float32"), doc="JAX float width"),
    },
    "robot": {
        "link_lengths": vector([0.75, 0.75], doc="m"),
        "link_com": vector([0.375, 0.375], doc="m, joint to centre of mass"),
        "link_masses": vector([0.5, 0.5], doc="kg"),
        "link_inertias": vector([0.0234, 0.0234], doc="kg m^2 about the centre of mass"),
        "gravity": number(9.81, "nonneg", "m/s^2 along -y"),
    },
    "motor": {
        "torque_constant": vector([10.0, 10.0], doc="H, N m/A"),
        "resistance": vector([1.0, 1.0], doc="R, ohm"),
        "inductance": vector([0.025, 0.025], doc="L, H"),
        "back_emf": vector([1.0, 1.0], "nonneg", doc="Kb, V s/rad"),
    },
    "wall": {
        "position": number(0.95, "", "m, x of the undeformed wall"),
        "stiffness": number(5000.0, "positive", "N/m"),
    },
    "payload": {
        "mass": number(0.0, "nonneg", "kg added to the last link on [t_on, t_off)"),
        "t_on": number(0.8, "nonneg", "s"),
        "t_off": number(1.5, "nonneg", "s"),
    },
    "trajectory": {
        "kind": Field("str", "circle", choices=("circle", "square", "hold")),
        "start": Field("point", [0.8, 0.75], doc="m, the robot's initial end-effector point"),
        "center": Field("point", [0.8, 1.0], doc="m, circle centre (hold: the set point)"),
        "radius": number(0.2, "positive", "m"),
        "period": number(2.0, "positive", "s"),
        "corners": Field("points", [[0.3, 0.8], [0.5, 0.8], [0.5, 1.0], [0.3, 1.0]], doc="m, square corners in order"),
        "side_time": number(1.0, "positive", "s per square side"),
        "orientation": number(0.0, "", "rad, end-effector orientation phi held constant by 3-link tasks (and their start); unused for n = 2"),
    },
    "impedance": {
        "inertia": vector([0.5, 0.5], doc="Mt, kg"),
        "damping": vector([100.0, 100.0], doc="Bt, N s/m"),
        "stiffness": vector([1500.0, 1500.0], doc="Kt, N/m"),
    },
    "controller": {},  # kind: its choices are the registry's (schema())
}

# Defaults of the per-joint vectors when robot.link_lengths has 3 entries (configs/circle_3link.toml):
# the paper's two links plus a light 0.3 m tool link; the orientation axis of the impedance has
# the same natural frequency and damping ratio as the position axes (units kg m^2, N m s/rad, N m/rad).
DEFAULTS_3LINK: dict[str, list[float]] = {
    "robot.link_com": [0.375, 0.375, 0.15],
    "robot.link_masses": [0.5, 0.5, 0.2],
    "robot.link_inertias": [0.0234, 0.0234, 0.0015],
    "impedance.inertia": [0.5, 0.5, 0.05],
    "impedance.damping": [100.0, 100.0, 10.0],
    "impedance.stiffness": [1500.0, 1500.0, 150.0],
}
SUPPORTED_LINKS = (2, 3)


@functools.cache
def schema() -> Mapping[str, Mapping[str, Field]]:
    """Every table's keys: SCHEMA, controller.kind (one of the registered controllers) and one
    table per registered controller, named after it. Cached (rebuilt by registry.register)."""
    kind = Field("str", "proposed", choices=registry.names(),
                 doc="a registered controller (fatjax.controllers.registry); its gains are the table of that name")
    tables = {**SCHEMA, "controller": {"kind": kind}, **{name: registry.get(name).table for name in registry.names()}}
    return MappingProxyType(tables)


registry.on_change(schema.cache_clear)

# Tables owned by the layers above config (fatjax.studies.sweep, tuning, fatjax.identify): load_config
# keeps them as plain mappings; each owner validates its table in its entry point, right after
# load_config and before any compilation (sweep.parse_sweep, tuning.spec.parse_tune,
# fatjax.identify's parser). Config imports none of them, so the layering has no cycle.
OWNED_TABLES: dict[str, str] = {"sweep": "fatjax.studies.sweep", "tune": "tuning.spec", "identify": "fatjax.identify"}


# ----------------------------------------------------------------------------- Config
@dataclasses.dataclass(frozen=True)
class Config:
    """A validated configuration: tables of plain Python values (floats, lists, strings).

    Index it as config["proposed"]["Kp"] or config.get("proposed.Kp").
    """

    tables: Mapping[str, Mapping[str, Any]]
    source: str = "<defaults>"

    def __getitem__(self, table: str) -> Mapping[str, Any]:
        return self.tables[table]

    def get(self, dotted: str) -> Any:
        table, key = _split_key(dotted)
        return self.tables[table][key]

    @property
    def n_links(self) -> int:
        return len(self.tables["robot"]["link_lengths"])

    def with_values(self, values: Mapping[str, Any]) -> Config:
        """A new validated Config with dotted keys replaced ({"proposed.Kp": [900.0, 900.0]})."""
        raw = {t: dict(v) for t, v in self.tables.items()}
        sim = {key: v for dotted, v in values.items() for table, key in [_split_key(dotted)] if table == "simulation"}
        _layer_simulation(raw.setdefault("simulation", {}), sim)
        for dotted, value in values.items():
            table, key = _split_key(dotted)
            raw.setdefault(table, {})[key] = value
        return validate(raw, self.source)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {t: dict(v) for t, v in self.tables.items()}


def _is_subtable_key(dotted: str) -> bool:
    """TABLE.SUBTABLE.KEY of a table another module owns ("tune.lbfgsb.starts"), every part non-empty."""
    parts = dotted.split(".")
    return len(parts) == 3 and parts[0] in OWNED_TABLES and all(parts)


def _split_key(dotted: str, subtables: bool = False) -> tuple[str, str]:
    """(table, key) of "TABLE.KEY"; subtables: the caller also takes TABLE.SUBTABLE.KEY (said in the message)."""
    if dotted.count(".") != 1:
        also = f" (or TABLE.SUBTABLE.KEY for a subtable of {', '.join(OWNED_TABLES)})" if subtables else ""
        raise ConfigError(f"{dotted}: expected TABLE.KEY{also}")
    table, key = dotted.split(".")
    return table, key


def _plain(value: Any) -> Any:
    """A numpy or JAX value (an array, a scalar, nested in lists) as the Python numbers and lists a TOML
    value would be; a traced value (under jit or vmap) is left as it is, for the schema to refuse."""
    import sys

    jax_core = sys.modules.get("jax.core")  # only if JAX is loaded: config stays importable without it
    if jax_core is not None and isinstance(value, jax_core.Tracer):
        return value
    if hasattr(value, "dtype") and hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def parse_override(text: str) -> tuple[str, Any]:
    """'TABLE.KEY=VALUE' (or 'TABLE.SUBTABLE.KEY=VALUE' for a subtable of an owned table) with VALUE a
    TOML literal (bare words are taken as strings)."""
    if "=" not in text:
        raise ConfigError(f"--set {text}: expected TABLE.KEY=VALUE")
    key, value = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"--set {text}: no key before '='; expected TABLE.KEY=VALUE")
    if not _is_subtable_key(key):
        _split_key(key, subtables=True)
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    return key, parsed


# ----------------------------------------------------------------------------- validation
def validate(raw: Mapping[str, Any], source: str = "<dict>") -> Config:
    """Check a raw nested mapping against SCHEMA and the physical rules; fill defaults."""
    full = schema()
    for table, body in raw.items():
        if table not in full and table not in OWNED_TABLES:
            raise ConfigError(f"[{table}]: unknown table{suggest(table, list(full) + list(OWNED_TABLES))}")
        if not isinstance(body, Mapping):
            raise ConfigError(f"{table}: expected a table, got {body!r}")
        if table in full:
            for key in body:
                if key not in full[table]:
                    raise ConfigError(f"{table}.{key}: unknown key{suggest(key, full[table])}")
    kind = raw.get("controller", {}).get("kind")
    if isinstance(kind, str) and kind not in registry.REGISTRY:
        registry.get(kind)  # ConfigError: controller.kind, listing the registered controllers
    robot_raw = raw.get("robot", {})
    lengths = robot_raw.get("link_lengths", full["robot"]["link_lengths"].default)
    n = len(lengths) if isinstance(lengths, list) else 0
    if n not in SUPPORTED_LINKS:
        if isinstance(lengths, list) and len(lengths) > 0:
            raise ConfigError(
                f"robot.link_lengths: {n}-link arms are not supported (supported: n = 2 with h = (x, y), "
                "n = 3 with h = (x, y, phi); a planar task has no more coordinates)"
            )
        raise ConfigError(f"robot.link_lengths: expected an array of link lengths, got {lengths!r}")
    tables: dict[str, Any] = {}
    for table, fields in full.items():
        body = dict(raw.get(table, {}))
        if table == "simulation":
            body = _resolve_grid(body)
        out = {}
        for key, f in fields.items():
            value = body.get(key, f.default)
            if value is None and f.default is None:
                out[key] = None
                continue
            default_vec = f.kind == "vec" and key not in body
            if default_vec and n == 3 and f"{table}.{key}" in DEFAULTS_3LINK:
                value = list(DEFAULTS_3LINK[f"{table}.{key}"])
            elif default_vec and f.length in ("n", "2n"):
                value = _resize(f.default, n if f.length == "n" else 2 * n)
            out[key] = check_value(f"{table}.{key}", f, value, n)
        tables[table] = MappingProxyType(out)
    for table in OWNED_TABLES:
        if table in raw:
            tables[table] = MappingProxyType(dict(raw[table]))
    cfg = Config(MappingProxyType(tables), source)
    _check_physics(cfg)
    return cfg


def _resolve_grid(sim: dict[str, Any]) -> dict[str, Any]:
    """simulation.grid from what is set: dt alone means a uniform grid (configs that predate the
    graded grid keep their meaning); a uniform grid without dt takes 1e-4 s."""
    dt_set = sim.get("dt") is not None
    if "grid" not in sim:
        sim["grid"] = "uniform" if dt_set else "graded"
    if sim["grid"] == "uniform" and not dt_set:
        sim["dt"] = 1e-4
    if sim["grid"] == "graded" and dt_set:
        raise ConfigError(
            "simulation.dt: sets a uniform step, but simulation.grid = \"graded\" takes its steps from dt_min, dt_max "
            "and growth (remove dt, or set grid = \"uniform\")"
        )
    if sim.get("events") not in (None, "none") and sim["grid"] == "uniform":
        raise ConfigError("simulation.events: refines a graded grid at the contacts; this grid is uniform (remove dt, or events)")
    if sim.get("tolerance") is not None:
        if sim["grid"] == "uniform":
            raise ConfigError("simulation.tolerance: fits a graded grid's steps; this grid is uniform (remove dt, or tolerance)")
        if sim.get("dt_max") is not None:
            raise ConfigError("simulation.tolerance: sets dt_max from an error estimate; remove simulation.dt_max (or tolerance)")
    return sim


def _layer_simulation(base: dict[str, Any], top: Mapping[str, Any]) -> None:
    """A later layer that sets dt alone (or grid alone) replaces the earlier layer's grid choice."""
    if "dt" in top and "grid" not in top:
        base.pop("grid", None)
    if top.get("grid") == "graded" and "dt" not in top:
        base.pop("dt", None)
    # A step (dt_max, a uniform dt) and a tolerance are two ways of setting the steps: the later
    # layer's wins (a None sets nothing). A tolerance fits a graded grid, so it drops an earlier dt too.
    def sets(key: str) -> bool:
        return top.get(key) is not None

    if (sets("dt_max") or sets("dt") or top.get("grid") == "uniform") and not sets("tolerance"):
        base.pop("tolerance", None)
    if sets("tolerance") and not (sets("dt_max") or sets("dt")):
        base.pop("dt_max", None)
        base.pop("dt", None)
        if "grid" not in top:
            base.pop("grid", None)


def _resize(default: list[float], length: int) -> list[float]:
    return [default[i % len(default)] for i in range(length)]


def fastest_mode(cfg: Config) -> tuple[float, str]:
    """An estimate of the fastest closed-loop eigenvalue magnitude (1/s) and what it is (docs/model.md §14.6):
    the controller's modes (ControllerDef.modes) and the wall spring against the lightest link."""
    modes = registry.get(cfg["controller"]["kind"]).modes
    cand = list(modes(cfg)) if modes is not None else []  # a controller without estimates: the plant's modes only
    m_eff = min(cfg["robot"]["link_masses"])
    cand.append((math.sqrt(cfg["wall"]["stiffness"] / m_eff), "wall stiffness"))
    return max(cand)


def _check_physics(cfg: Config) -> None:
    sim, pay = cfg["simulation"], cfg["payload"]
    if pay["t_off"] < pay["t_on"]:
        raise ConfigError(f"payload.t_off: {pay['t_off']} is before payload.t_on {pay['t_on']}")
    _check_plausible(cfg)  # before the step checks: an absurd input is named, not the step it implies
    duration = sim["duration"]
    if sim["grid"] == "uniform":
        dt, dt_key = sim["dt"], "simulation.dt"
        if dt > duration:
            raise ConfigError(f"simulation.dt: {dt} exceeds simulation.duration {duration}")
        n_steps = round(duration / dt)
        if abs(n_steps * dt - duration) > 1e-9 * duration:
            raise ConfigError(f"simulation.dt: duration {duration} is not a whole number of steps of {dt}")
    else:
        dt, dt_key = graded_dt_max(cfg), "simulation.dt_max"
        if dt > duration:
            raise ConfigError(f"simulation.dt_max: {dt} exceeds simulation.duration {duration}")
        if sim["dt_min"] > dt:
            if sim["dt_max"] is None and dt >= duration:  # the derived step is capped by a duration shorter than dt_min
                raise ConfigError(f"simulation.duration: {duration} s is shorter than simulation.dt_min {sim['dt_min']} s")
            if sim["dt_max"] is None and dt < DT_MAX_CAP:  # derived from the fastest mode: name the inputs behind it too
                from fatjax.config.plausible import mode_keys

                lam, what = fastest_mode(cfg)
                raise StabilityError(f"simulation.dt_min: {sim['dt_min']} s exceeds the stable step {dt:.3g} s of the fastest mode "
                                  f"({what}, {lam:.4g} 1/s, set by {mode_keys(what, cfg['controller']['kind'])})")
            raise ConfigError(f"simulation.dt_min: {sim['dt_min']} exceeds simulation.dt_max {dt}")
        if not 1.0 < sim["growth"] <= 2.0:
            raise ConfigError(f"simulation.growth: must lie in (1, 2] (the ratio of consecutive steps), got {sim['growth']}")
        tol = sim["tolerance"]
        if tol is not None and not TOLERANCE_RANGE[0] <= tol <= TOLERANCE_RANGE[1]:
            raise ConfigError(f"simulation.tolerance: must lie in [{TOLERANCE_RANGE[0]:g}, {TOLERANCE_RANGE[1]:g}] (a relative error), got {tol!r}")
        if sim["dt_min"] < 1e-9 * duration:
            raise ConfigError(f"simulation.dt_min: {sim['dt_min']} s is below 1e-9 of simulation.duration (no accuracy to gain there)")
    from fatjax.sim.integrator import STABILITY_LIMIT

    lam, what = fastest_mode(cfg)
    limit = STABILITY_LIMIT[sim["integrator"]]
    if lam * dt >= limit:
        raise StabilityError(
            f"{dt_key}: {dt} s is beyond the {sim['integrator']} stability limit {limit / lam:.3g} s "
            f"of the fastest mode ({what}, about {lam:.4g} 1/s, set by {_mode_keys(what, cfg)})"
        )
    _check_workspace(cfg)


def _mode_keys(what: str, cfg: Config) -> str:
    from fatjax.config.plausible import mode_keys

    return mode_keys(what, cfg["controller"]["kind"])


def _check_plausible(cfg: Config) -> None:
    """The first rule of fatjax.config.plausible.implausible that this config breaks, as a ConfigError
    (the same rules flag scenarios of a batch infeasible)."""
    from fatjax.config.plausible import implausible

    for flag in implausible(cfg):
        if flag.key == "trajectory.start" and ("reach" in flag.reason or "singular" in flag.reason):
            _check_workspace(cfg)  # the workspace message, with the point and the reach
        if flag.key == "robot.link_com":
            lc, ll = cfg["robot"]["link_com"], cfg["robot"]["link_lengths"]
            i = next(i for i, (c, length) in enumerate(zip(lc, ll, strict=True)) if not 0 <= c <= length)
            raise ConfigError(f"robot.link_com: entry {i + 1} ({lc[i]} m) lies {'beyond' if lc[i] > ll[i] else 'before the start of'} "
                              f"its link ({ll[i]} m): the centre of mass must lie on its link")
        raise ConfigError(f"{flag.key}: {cfg.get(flag.key)!r} is {flag.reason}")


def time_grid(cfg: Config, fitted: bool = True):
    """The rollout's static fatjax.sim.grid.TimeGrid from [simulation] (graded: anchored at t = 0 and
    at the payload switch times inside (0, T), whatever the payload mass, so a batch over
    masses shares one grid). With simulation.events = "contact" it restarts at the wall contacts a
    pilot rollout locates, with simulation.tolerance its steps are fitted by two more (build;
    memoised), unless fitted=False, which gives the unfitted default the pilots start from."""
    if fitted and (cfg["simulation"]["tolerance"] is not None or cfg["simulation"]["events"] != "none"):
        return build(cfg, save_every=0)[1].grid
    from fatjax.sim.grid import TimeGrid

    sim, pay = cfg["simulation"], cfg["payload"]
    if sim["grid"] == "uniform":
        return TimeGrid.uniform(sim["dt"], sim["duration"])
    anchors = tuple(sorted({0.0, *(t for t in (pay["t_on"], pay["t_off"]) if 0.0 < t < sim["duration"])}))
    return TimeGrid(duration=sim["duration"], dt_max=graded_dt_max(cfg), dt_min=sim["dt_min"], growth=sim["growth"], anchors=anchors)


def grid_report(cfg: Config) -> str:
    """The config's grid in words, with what its pilot runs found (simulation.events, tolerance)."""
    static, contact, fit = _fit_static(*build(cfg, save_every=0, fitted=False), cfg["simulation"])
    parts = [] if contact is None else [contact.describe()]
    parts.append(static.grid.describe() if fit is None else fit.describe())
    return "; ".join(parts)


def grid_fit(cfg: Config) -> GridFit:
    """fatjax.sim.tolerance.GridFit of a config with simulation.tolerance: its own scenario run on its
    default graded grid and on that grid's half (memoised on the parameters). ValueError without a tolerance."""
    if cfg["simulation"]["tolerance"] is None:
        raise ValueError("grid_fit: the config sets no simulation.tolerance")
    return _fit_static(*build(cfg, save_every=0, fitted=False), cfg["simulation"])[2]


def graded_dt_max(cfg: Config) -> float:
    """simulation.dt_max, or its default: the controller's dt_max_share of the stability limit, at most DT_MAX_CAP s."""
    sim = cfg["simulation"]
    if sim["dt_max"] is not None:
        return sim["dt_max"]
    from fatjax.sim.integrator import STABILITY_LIMIT

    lam, _ = fastest_mode(cfg)
    share = registry.get(cfg["controller"]["kind"]).dt_max_share
    return min(DT_MAX_CAP, share * STABILITY_LIMIT[sim["integrator"]] / lam, sim["duration"])


def desired_path(cfg: Config, samples: int = 2001) -> np.ndarray:
    """h_d sampled over [0, T] in numpy, shape (samples, 2) (for validation and plots; runs no JAX)."""
    from fatjax.physics.trajectory import TrajectoryParams, desired

    t = cfg["trajectory"]
    p = TrajectoryParams(**{k: np.asarray(t[k], float) for k in TrajectoryParams._fields})
    times = np.linspace(0.0, cfg["simulation"]["duration"], samples)
    return np.asarray(desired(p, t["kind"], times, xp=np).pos)


def _check_workspace(cfg: Config) -> None:
    """The start and h_d must be reachable elbow up, |sin q2| >= simulation.singularity_margin.

    n = 3: the test applies to the wrist point h - l3 (cos phi, sin phi) and links 1, 2,
    since det J = l1 l2 sin q2 (the tool link's angle q3 never makes J singular).
    """
    from fatjax.config.plausible import reach

    lengths = cfg["robot"]["link_lengths"]
    l1, l2 = lengths[0], lengths[1]
    margin = cfg["simulation"]["singularity_margin"]
    pts = [("trajectory.start", np.asarray(cfg["trajectory"]["start"])[None, :])]
    key = {"circle": "trajectory.center / trajectory.radius", "square": "trajectory.corners", "hold": "trajectory.center"}[cfg["trajectory"]["kind"]]
    pts.append((key, desired_path(cfg)))
    phi = cfg["trajectory"]["orientation"]
    wrist = f" (wrist point, trajectory.orientation = {phi:.3g} rad)" if len(lengths) == 3 else ""
    for name, h in pts:
        c2 = reach(h[None], np.asarray(lengths, float)[None], phi, margin)[0][0]
        p = h - lengths[2] * np.array([math.cos(phi), math.sin(phi)]) if len(lengths) == 3 else h  # the point tested
        if np.any(np.abs(c2) > 1.0):
            i = int(np.argmax(np.abs(c2)))
            raise ConfigError(
                f"{name}: the path leaves the reachable workspace at ({p[i, 0]:.3g}, {p[i, 1]:.3g}) m{wrist} "
                f"(reach {abs(l1 - l2):.3g} to {l1 + l2:.3g} m)"
            )
        s2 = np.sqrt(1.0 - c2**2)
        if np.any(s2 < margin):
            i = int(np.argmin(s2))
            raise ConfigError(
                f"{name}: the path comes within the singularity margin at ({p[i, 0]:.3g}, {p[i, 1]:.3g}) m{wrist} "
                f"(|sin q2| = {s2[i]:.3g} < simulation.singularity_margin = {margin})"
            )


# ----------------------------------------------------------------------------- loading
MAX_INCLUDE_DEPTH = 16  # nested includes; a longer chain is a mistake (or a generated loop through copies)
MAX_CONFIG_BYTES = 16 * 2**20  # a config is a few kB; a file this large is not one (and is read before any check)


def _read_toml(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    if path in seen:
        raise ConfigError(f"include: {path} includes itself")
    if len(seen) >= MAX_INCLUDE_DEPTH:
        raise ConfigError(f"include: {path} is nested more than {MAX_INCLUDE_DEPTH} includes deep (from {seen[0]})")
    if path.is_dir():
        if seen:
            raise ConfigError(f"include: {path} (included from {seen[-1]}) is a directory, not a config file")
        raise ConfigError(f"{path}: is a directory, not a config file")
    try:
        # At most MAX_CONFIG_BYTES: a device (/dev/zero) would otherwise be read without end. A pipe
        # (/dev/stdin, a shell's <(...)) is read like a file.
        with open(path, "rb") as fh:
            raw = fh.read(MAX_CONFIG_BYTES + 1)
        if len(raw) > MAX_CONFIG_BYTES:
            raise ConfigError(f"{path}: more than {MAX_CONFIG_BYTES // 2**20} MiB, which no config is (a device?)")
        data = tomllib.loads(raw.decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML ({err})") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start}); a TOML config must be UTF-8") from None
    except OSError as err:
        raise ConfigError(f"{path}: cannot read the config ({err.strerror or err})") from None
    includes = data.pop("include", [])
    if isinstance(includes, str):
        includes = [includes]
    if not isinstance(includes, list) or not all(isinstance(i, str) for i in includes):
        raise ConfigError(f"include: expected a file name or a list of them, got {includes!r}")
    merged: dict[str, Any] = {}
    for inc in includes:
        _merge(merged, _read_toml((path.parent / inc).resolve(), seen + (path,)))
    _merge(merged, data)
    return merged


def _merge(base: dict[str, Any], top: Mapping[str, Any]) -> None:
    if isinstance(top.get("simulation"), Mapping) and isinstance(base.get("simulation"), dict):
        _layer_simulation(base["simulation"], top["simulation"])
    for table, body in top.items():
        if isinstance(body, Mapping) and isinstance(base.get(table), dict):
            base[table].update(body)
        else:
            base[table] = dict(body) if isinstance(body, Mapping) else body


def load_config(
    path: str | Path | None = None, overrides: Iterable[str] | Mapping[str, Any] | None = None, running: Iterable[str] | None = None
) -> Config:
    """Read, merge (`include = [...]` files first), override and validate a TOML config.

    overrides: "TABLE.KEY=VALUE" strings (VALUE a TOML literal) or a {dotted key: value}
    mapping; a subtable of a table another module owns takes "TABLE.SUBTABLE.KEY=VALUE"
    ("tune.lbfgsb.starts=4"), which replaces that one key and keeps the subtable's others; such keys
    are applied after the TABLE.KEY ones (so they win over a whole `tune.lbfgsb={...}` given too). path None means the built-in defaults (the paper's circle case). running: the
    controllers the caller runs (default: controller.kind); an override of another
    controller's gains is refused (check_running_gains), () checks none.
    Raises ConfigError with a one-line message naming the key.
    """
    if path is not None and (not isinstance(path, (str, os.PathLike)) or str(path).strip() == ""):
        raise ConfigError(f"config path: expected a file name, got {path!r}")
    raw: dict[str, Any] = {} if path is None else _read_toml(Path(path).resolve())
    for table, body in raw.items():
        if not isinstance(body, Mapping):
            raise ConfigError(f"{table}: expected a [table], got {body!r}")
    if isinstance(overrides, (str, bytes)) or not (overrides is None or isinstance(overrides, (Mapping, Iterable))):
        raise ConfigError(f"overrides: expected a list of 'TABLE.KEY=VALUE' strings or a mapping {{dotted key: value}}, "
                          f"got {type(overrides).__name__} {str(overrides)[:40]!r}")
    if overrides:
        if isinstance(overrides, Mapping):  # numpy and JAX values as the TOML values they stand for
            items = [(k, _plain(v)) for k, v in overrides.items()]
        else:
            items = []
            for o in overrides:
                if not isinstance(o, str):
                    raise ConfigError(f"overrides: expected 'TABLE.KEY=VALUE' strings, got {type(o).__name__} {o!r}")
                items.append(parse_override(o))
        layer: dict[str, dict[str, Any]] = {}
        nested: list[tuple[str, str, str, Any]] = []
        for dotted, value in items:
            if _is_subtable_key(dotted):
                table, sub, key = dotted.split(".")
                nested.append((table, sub, key, value))
                continue
            table, key = _split_key(dotted, subtables=True)
            layer.setdefault(table, {})[key] = value
        _merge(raw, layer)
        for table, sub, key, value in nested:  # one key of a subtable ([tune.lbfgsb]): the subtable's other keys stay
            body = raw.setdefault(table, {})
            if not isinstance(body, dict):
                raise ConfigError(f"{table}: expected a [table], got {body!r}")
            if not isinstance(body.get(sub, {}), Mapping):
                raise ConfigError(f"{table}.{sub}.{key}: {table}.{sub} is not a table ({body[sub]!r})")
            body[sub] = {**body.get(sub, {}), key: value}
    cfg = validate(raw, str(path) if path is not None else "<defaults>")
    running = (cfg["controller"]["kind"],) if running is None else tuple(running)
    if overrides and running:  # () : the caller checks against the controllers it runs
        check_running_gains([dotted for dotted, _ in items], running)
    return cfg


def check_running_gains(keys: Iterable[str], running: Iterable[str]) -> None:
    """An override of the gains of a controller that does not run would do nothing: refuse it,
    naming the key. running: the controllers the command runs. (Config files may spell out
    every controller's table; only explicit overrides are checked.)"""
    running = tuple(running)
    for dotted in keys:
        table = dotted.split(".")[0]
        if table in registry.REGISTRY and table not in running:
            raise ConfigError(
                f"{dotted}: a gain of the {table} controller, which does not run here (running: {', '.join(running)}; "
                f"registered: {', '.join(registry.names())}); set controller.kind = \"{table}\" or drop the override"
            )


# ----------------------------------------------------------------------------- to arrays
def use_precision(cfg: Config) -> None:
    """Set JAX's float width to the config's simulation.precision (default float64).

    This sets JAX's global x64 flag both ways (on for float64, off for float32), so a float32
    config after a float64 run in the same process does run in float32; arrays built
    afterwards have that width. `build` calls it, so every run path honours the config.
    """
    import jax

    want = cfg["simulation"]["precision"] == "float64"
    if bool(jax.config.jax_enable_x64) != want:
        jax.config.update("jax_enable_x64", want)


def build(cfg: Config, save_every: int | None = None, fitted: bool = True):
    """Convert a validated Config into the rollout's (Params, Static).

    save_every: override simulation.save_every (0 records no trajectory). fitted: with
    simulation.events = "contact", restart the grid at the pilot's wall contacts (contact_fit), then
    with simulation.tolerance, fit its steps (two pilot rollouts the first time, grid_fit); each
    memoised. False leaves the default grid the pilots start from (what needs no accurate run: the
    field, a budget).
    The controller's model (J's link lengths, H) is the config's nominal plant, so a
    batch that perturbs the true plant leaves the controller unchanged.
    """
    import jax.numpy as jnp

    if not isinstance(cfg, Config):
        raise ConfigError(f"build: expected the Config of fatjax.load_config(...), got {type(cfg).__name__}")
    if save_every is not None and (isinstance(save_every, (bool, np.bool_)) or not isinstance(save_every, (int, np.integer)) or save_every < 0):
        raise ConfigError(f"save_every: expected a non-negative integer (0 records no trajectory), got {save_every!r}")
    use_precision(cfg)  # simulation.precision sets JAX's float width before any array is made
    from fatjax.controllers import ControllerParams, ModelParams
    from fatjax.physics.arm import ArmParams
    from fatjax.physics.contact import WallParams
    from fatjax.physics.impedance import ImpedanceParams
    from fatjax.physics.motor import MotorParams
    from fatjax.physics.plant import PayloadParams, PlantParams
    from fatjax.physics.trajectory import TrajectoryParams
    from fatjax.sim.rollout import Params, Static

    def arr(x: Any):
        return jnp.asarray(np.asarray(x, dtype=float), dtype=jnp.result_type(float))

    def nested(x: Any):  # a number or list, or a NamedTuple of them (a controller's model)
        return type(x)(*(arr(v) for v in x)) if hasattr(x, "_fields") else arr(x)

    def tab(cls, table: str, keys: Iterable[str] | None = None):
        t = cfg[table]
        return cls(*(arr(t[k]) for k in (keys or cls._fields)))

    r, mo = cfg["robot"], cfg["motor"]
    plant = PlantParams(
        arm=tab(ArmParams, "robot"),
        motor=tab(MotorParams, "motor"),
        wall=tab(WallParams, "wall"),
        payload=tab(PayloadParams, "payload"),
    )
    kind = cfg["controller"]["kind"]
    spec = registry.get(kind)
    values = spec.gain_values(cfg) if spec.gain_values is not None else {k: cfg[kind][k] for k in spec.gains._fields}
    controller = ControllerParams(
        gains=spec.gains(**{k: nested(v) for k, v in values.items()}),
        impedance=tab(ImpedanceParams, "impedance"),
        model=ModelParams(arr(r["link_lengths"]), arr(mo["torque_constant"])),
    )
    params = Params(plant, controller, tab(TrajectoryParams, "trajectory"))
    sim = cfg["simulation"]
    static = Static(
        n_links=cfg.n_links,
        controller=kind,
        options=tuple(sorted((k, cfg[kind][k]) for k in spec.options)),
        trajectory=cfg["trajectory"]["kind"],
        integrator=sim["integrator"],
        grid=time_grid(cfg, fitted=False),
        save_every=sim["save_every"] if save_every is None else int(save_every),
        divergence_threshold=sim["divergence_threshold"],
        stages=sim["stages"],
        precision=sim["precision"],
    )
    if fitted:
        static, _, fit = _fit_static(params, static, sim)
        if fit is not None and not fit.met:  # every command builds through here: none runs an unmet fit without saying so
            import warnings

            warnings.warn(fit.describe(), RuntimeWarning, stacklevel=2)
    return params, static


def _fit_static(params: Any, static: Any, sim: Mapping[str, Any]) -> tuple[Any, ContactFit | None, GridFit | None]:
    """The static with the pilots' grid, and what they found: simulation.events' contact anchors
    first (the tolerance's pilots then run on the refined grid), then simulation.tolerance's fit;
    None for what the config does not ask. Both memoised, so every caller shares one set of pilots."""
    contact = fit = None
    if sim["events"] == "contact":
        from fatjax.sim.events import contact_fit

        contact = contact_fit(params, static)
        static = dataclasses.replace(static, grid=contact.grid)
    if sim["tolerance"] is not None:
        from fatjax.sim.tolerance import fit_grid

        fit = fit_grid(params, static, sim["tolerance"])
        static = dataclasses.replace(static, grid=fit.grid)
    return static, contact, fit
