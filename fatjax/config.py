"""Typed TOML configuration: parsed and validated once, at the edge, then turned into arrays.

`load_config(path, overrides)` returns a validated Config; `build(config)` returns
the (Params, Static) pair the rollout takes. Every error is a ConfigError whose
message is one line naming the offending key.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np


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


def _f(default: float, check: str = "", doc: str = "") -> Field:
    return Field("float", default, check, doc=doc)


def _v(default: list[float], check: str = "positive", length: str = "n", doc: str = "") -> Field:
    return Field("vec", default, check, length=length, doc=doc)


# Graded grid defaults (fatjax.grid): the largest step is a share of the integrator's stability
# limit of the fastest closed-loop mode, never above the cap. The shares are measured, per
# controller, as the largest that keeps mse_task and mse_current of the paper's circle with the
# payload within 1e-4 (relative) of a converged run (tests/test_grid.py checks the shipped
# configs; `fatjax bench` prints the errors): the standard controller's mse_current is 20x
# smaller than the proposed one's and its current loop faster, so it needs the smaller share.
# The proposed share leaves a margin below 0.8, where sigma-modification (proposed.sigma_f =
# 0.05) already made the paper's circle unstable: the stability estimate is approximate.
DT_MAX_SHARE = {"proposed": 0.6, "standard": 0.3}
DT_MAX_CAP = 1e-3
# Overrides for a converged reference run (the own scheme, 50x finer than the defaults in the
# flat parts, 10x at the anchors): `fatjax bench` and `fatjax convergence` measure errors against it.
CONVERGED_GRID = {"simulation.grid": "graded", "simulation.dt_max": 2e-5, "simulation.growth": 1.02, "simulation.dt_min": 1e-7}

SCHEMA: dict[str, dict[str, Field]] = {
    "simulation": {
        "duration": _f(2.0, "positive", "s, simulated time T"),
        "grid": Field("str", "graded", choices=("graded", "uniform"),
                      doc="step schedule: graded (fine after t = 0 and each payload switch, growing to dt_max) or uniform "
                          "(every step dt); setting dt without grid means uniform"),
        "dt": Field("float", None, "positive", doc="s, the step of a uniform grid (only with grid = uniform)"),
        "dt_max": Field("float", None, "positive", doc="s, graded grid: the largest step; default a share of the integrator's "
                        "stability limit of the fastest closed-loop mode (the check simulation.dt gets) - "
                        + ", ".join(f"{k} {v:g}" for k, v in DT_MAX_SHARE.items()) + f" - at most {DT_MAX_CAP:g} s"),
        "dt_min": _f(1e-6, "positive", "s, graded grid: the first step after t = 0 and after each payload switch"),
        "growth": _f(1.05, "positive", "graded grid: ratio of consecutive steps while they grow, 1 < growth <= 2"),
        "integrator": Field("str", "rk4", choices=("rk4", "euler"), doc="fixed-step method"),
        "save_every": Field("int", 1, "positive", doc="steps between recorded trajectory samples (on a graded grid the samples are as "
                            "non-uniform as the steps; a remainder of steps at the end is not recorded)"),
        "divergence_threshold": _f(1e6, "positive", "|q|, |q'| or |I| beyond this counts as divergence"),
        "singularity_margin": _f(0.1, "positive", "minimum |sin q2| along h_d (distance from a singular pose)"),
        "precision": Field("str", "float64", choices=("float64", "float32"), doc="JAX float width"),
    },
    "robot": {
        "link_lengths": _v([0.75, 0.75], doc="m"),
        "link_com": _v([0.375, 0.375], doc="m, joint to centre of mass"),
        "link_masses": _v([0.5, 0.5], doc="kg"),
        "link_inertias": _v([0.0234, 0.0234], doc="kg m^2 about the centre of mass"),
        "gravity": _f(9.81, "nonneg", "m/s^2 along -y"),
    },
    "motor": {
        "torque_constant": _v([10.0, 10.0], doc="H, N m/A"),
        "resistance": _v([1.0, 1.0], doc="R, ohm"),
        "inductance": _v([0.025, 0.025], doc="L, H"),
        "back_emf": _v([1.0, 1.0], "nonneg", doc="Kb, V s/rad"),
    },
    "wall": {
        "position": _f(0.95, "", "m, x of the undeformed wall"),
        "stiffness": _f(5000.0, "positive", "N/m"),
    },
    "payload": {
        "mass": _f(0.0, "nonneg", "kg added to the last link on [t_on, t_off)"),
        "t_on": _f(0.8, "nonneg", "s"),
        "t_off": _f(1.5, "nonneg", "s"),
    },
    "trajectory": {
        "kind": Field("str", "circle", choices=("circle", "square", "hold")),
        "start": Field("point", [0.8, 0.75], doc="m, the robot's initial end-effector point"),
        "center": Field("point", [0.8, 1.0], doc="m, circle centre (hold: the set point)"),
        "radius": _f(0.2, "positive", "m"),
        "period": _f(2.0, "positive", "s"),
        "corners": Field("points", [[0.3, 0.8], [0.5, 0.8], [0.5, 1.0], [0.3, 1.0]], doc="m, square corners in order"),
        "side_time": _f(1.0, "positive", "s per square side"),
        "orientation": _f(0.0, "", "rad, end-effector orientation phi held constant by 3-link tasks (and their start); unused for n = 2"),
    },
    "impedance": {
        "inertia": _v([0.5, 0.5], doc="Mt, kg"),
        "damping": _v([100.0, 100.0], doc="Bt, N s/m"),
        "stiffness": _v([1500.0, 1500.0], doc="Kt, N/m"),
    },
    "controller": {
        "kind": Field("str", "proposed", choices=("proposed", "standard")),
    },
    "proposed": {
        "Kp": _v([1200.0, 1200.0], doc="1/s^2"),
        "Kd": _v([70.0, 70.0], doc="1/s"),
        "Kc": _v([100.0, 100.0], doc="V/A"),
        "gamma_xi": _f(1e-4, "positive", "Gamma_xi = gamma_xi I; adaptation rate 1/gamma_xi"),
        "gamma_f": _f(1e-4, "positive", "Gamma_f = gamma_f I; adaptation rate 1/gamma_f"),
        "sigma_xi": _f(0.0, "nonneg", "sigma-modification"),
        "sigma_f": _f(0.0, "nonneg", "sigma-modification"),
        "lyapunov_q": _v([1.0, 1.0, 1.0, 1.0], length="2n", doc="diagonal of Q (eq 27), [h entries, h' entries]"),
        "reference": Field("str", "filtered", choices=("filtered", "exact"), doc="reference-model reading (SPEC 3)"),
        "basis_terms": Field("int", 11, "odd", doc="beta, odd"),
        "basis_period": _f(2.0, "positive", "s, T_b"),
    },
    "standard": {
        "Lam": _v([10.0, 10.0], doc="1/s"),
        "Kd": _v([20.0, 20.0], doc="N s/m"),
        "Kc": _v([100.0, 100.0], doc="V/A"),
        "qM": _f(1.0, "positive", "adaptation rate"),
        "qC": _f(1.0, "positive", "adaptation rate"),
        "qg": _f(100.0, "positive", "adaptation rate"),
        "qf": _f(1e4, "positive", "adaptation rate"),
        "sigma": _f(0.0, "nonneg", "sigma-modification"),
        "basis_terms": Field("int", 11, "odd", doc="beta, odd"),
        "basis_period": _f(2.0, "positive", "s, T_b"),
    },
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

# Tables validated by their own modules (sweeps, tuning); kept as plain mappings here.
FREE_TABLES: dict[str, Callable[[Mapping[str, Any]], None] | None] = {"sweep": None, "tune": None}


def register_table(name: str, validator: Callable[[Mapping[str, Any]], None] | None) -> None:
    """Let another module own a free-form table (for example [sweep] or [tune])."""
    FREE_TABLES[name] = validator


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


def _split_key(dotted: str) -> tuple[str, str]:
    if dotted.count(".") != 1:
        raise ConfigError(f"{dotted}: expected TABLE.KEY")
    table, key = dotted.split(".")
    return table, key


def _suggest(name: Any, options: Iterable[str]) -> str:
    """'; did you mean X?' for the closest of `options` to `name`, or ''."""
    close = difflib.get_close_matches(str(name), list(options), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else ""


def parse_override(text: str) -> tuple[str, Any]:
    """'TABLE.KEY=VALUE' with VALUE a TOML literal (bare words are taken as strings)."""
    if "=" not in text:
        raise ConfigError(f"--set {text}: expected TABLE.KEY=VALUE")
    key, value = text.split("=", 1)
    key = key.strip()
    _split_key(key)
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    return key, parsed


# ----------------------------------------------------------------------------- validation
def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _check_value(key: str, f: Field, value: Any, n: int) -> Any:
    if f.kind == "float":
        if not _is_number(value):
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
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(f.choices)}{_suggest(value, f.choices)}")
        return value
    elif f.kind in ("vec", "point"):
        want = {"n": n, "2n": 2 * n}.get(f.length, 2) if f.kind == "vec" else 2
        if not isinstance(value, list) or not all(_is_number(x) for x in value):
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
            isinstance(p, list) and len(p) == 2 and all(_is_number(x) for x in p) for p in value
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


def validate(raw: Mapping[str, Any], source: str = "<dict>") -> Config:
    """Check a raw nested mapping against SCHEMA and the physical rules; fill defaults."""
    for table, body in raw.items():
        if table not in SCHEMA and table not in FREE_TABLES:
            raise ConfigError(f"[{table}]: unknown table{_suggest(table, list(SCHEMA) + list(FREE_TABLES))}")
        if not isinstance(body, Mapping):
            raise ConfigError(f"{table}: expected a table, got {body!r}")
        if table in SCHEMA:
            for key in body:
                if key not in SCHEMA[table]:
                    raise ConfigError(f"{table}.{key}: unknown key{_suggest(key, SCHEMA[table])}")
    robot_raw = raw.get("robot", {})
    lengths = robot_raw.get("link_lengths", SCHEMA["robot"]["link_lengths"].default)
    n = len(lengths) if isinstance(lengths, list) else 0
    if n not in SUPPORTED_LINKS:
        if isinstance(lengths, list) and len(lengths) > 0:
            raise ConfigError(
                f"robot.link_lengths: {n}-link arms are not supported (supported: n = 2 with h = (x, y), "
                "n = 3 with h = (x, y, phi); a planar task has no more coordinates)"
            )
        raise ConfigError(f"robot.link_lengths: expected an array of link lengths, got {lengths!r}")
    tables: dict[str, Any] = {}
    for table, fields in SCHEMA.items():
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
            out[key] = _check_value(f"{table}.{key}", f, value, n)
        tables[table] = MappingProxyType(out)
    if "sweep" in raw and FREE_TABLES.get("sweep") is None:
        import fatjax.sweep  # noqa: F401  (registers the [sweep] validator)
    for table, validator in FREE_TABLES.items():
        if table in raw:
            if validator is not None:
                validator(raw[table])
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
    return sim


def _layer_simulation(base: dict[str, Any], top: Mapping[str, Any]) -> None:
    """A later layer that sets dt alone (or grid alone) replaces the earlier layer's grid choice."""
    if "dt" in top and "grid" not in top:
        base.pop("grid", None)
    if top.get("grid") == "graded" and "dt" not in top:
        base.pop("dt", None)


def _resize(default: list[float], length: int) -> list[float]:
    return [default[i % len(default)] for i in range(length)]


def fastest_mode(cfg: Config) -> tuple[float, str]:
    """An estimate of the fastest closed-loop eigenvalue magnitude (1/s) and what it is (SPEC 7)."""
    m, r = cfg["motor"], cfg["robot"]
    kind = cfg["controller"]["kind"]
    g = cfg[kind]
    cand: list[tuple[float, str]] = []
    beta = g["basis_terms"]
    # Current loop L e' + (Kc + R) e = -f~, made second order by the f adaptation at rate 1/gamma:
    # s^2 + a s + b with a = (Kc + R)/L, b = rate |Z|^2 / L.
    z_sq = (beta + 1) / 2  # |z|^2 = 1 + K (cos^2 + sin^2 per harmonic)
    if kind == "proposed":
        rate, z_sq = 1.0 / g["gamma_f"], cfg.n_links * z_sq
    else:
        rate = g["qf"]
    for i in range(cfg.n_links):
        a = (g["Kc"][i] + m["resistance"][i]) / m["inductance"][i]
        b = rate * z_sq / m["inductance"][i]
        disc = a * a - 4 * b
        lam = (a + math.sqrt(disc)) / 2 if disc > 0 else math.sqrt(b)
        cand.append((lam, f"current loop of joint {i + 1}"))
    # Wall spring against the lightest link mass it can meet.
    m_eff = min(r["link_masses"])
    cand.append((math.sqrt(cfg["wall"]["stiffness"] / m_eff), "wall stiffness"))
    if kind == "proposed":
        # Position loop with the Xi adaptation: e'' + Kd e' + Kp e + xi~ = 0, xi~' = k (p12 e + p22 e'),
        # k = n |z|^2 / gamma_xi, so s^3 + Kd s^2 + (Kp + k p22) s + k p12 = 0.
        k = cfg.n_links * (beta + 1) / 2 / g["gamma_xi"]
        for i in range(cfg.n_links):
            kp, kd = g["Kp"][i], g["Kd"][i]
            qh, qv = g["lyapunov_q"][i], g["lyapunov_q"][cfg.n_links + i]
            p12, p22 = qh / (2 * kp), (qv + qh / kp) / (2 * kd)
            roots = np.roots([1.0, kd, kp + k * p22, k * p12])
            cand.append((float(np.max(np.abs(roots))), f"position loop and Xi adaptation of axis {i + 1}"))
    return max(cand)


def _check_physics(cfg: Config) -> None:
    sim, pay = cfg["simulation"], cfg["payload"]
    if pay["t_off"] < pay["t_on"]:
        raise ConfigError(f"payload.t_off: {pay['t_off']} is before payload.t_on {pay['t_on']}")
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
            raise ConfigError(f"simulation.dt_min: {sim['dt_min']} exceeds simulation.dt_max {dt}")
        if not 1.0 < sim["growth"] <= 2.0:
            raise ConfigError(f"simulation.growth: must lie in (1, 2] (the ratio of consecutive steps), got {sim['growth']}")
        if sim["dt_min"] < 1e-9 * duration:
            raise ConfigError(f"simulation.dt_min: {sim['dt_min']} s is below 1e-9 of simulation.duration (no accuracy to gain there)")
    from fatjax.integrator import STABILITY_LIMIT

    lam, what = fastest_mode(cfg)
    limit = STABILITY_LIMIT[sim["integrator"]]
    if lam * dt >= limit:
        raise ConfigError(
            f"{dt_key}: {dt} s is beyond the {sim['integrator']} stability limit {limit / lam:.3g} s "
            f"of the fastest mode ({what}, about {lam:.4g} 1/s)"
        )
    lc, ll = cfg["robot"]["link_com"], cfg["robot"]["link_lengths"]
    for i, (c, length) in enumerate(zip(lc, ll, strict=True)):
        if c > length:
            raise ConfigError(f"robot.link_com: entry {i + 1} ({c} m) lies beyond its link ({length} m)")
    _check_workspace(cfg)


def time_grid(cfg: Config):
    """The rollout's static fatjax.grid.TimeGrid from [simulation] (graded: anchored at t = 0 and
    at the payload switch times inside (0, T), whatever the payload mass, so a batch over
    masses shares one grid)."""
    from fatjax.grid import TimeGrid

    sim, pay = cfg["simulation"], cfg["payload"]
    if sim["grid"] == "uniform":
        return TimeGrid.uniform(sim["dt"], sim["duration"])
    anchors = tuple(sorted({0.0, *(t for t in (pay["t_on"], pay["t_off"]) if 0.0 < t < sim["duration"])}))
    return TimeGrid(duration=sim["duration"], dt_max=graded_dt_max(cfg), dt_min=sim["dt_min"], growth=sim["growth"], anchors=anchors)


def graded_dt_max(cfg: Config) -> float:
    """simulation.dt_max, or its default: DT_MAX_SHARE of the stability limit, at most DT_MAX_CAP s."""
    sim = cfg["simulation"]
    if sim["dt_max"] is not None:
        return sim["dt_max"]
    from fatjax.integrator import STABILITY_LIMIT

    lam, _ = fastest_mode(cfg)
    share = DT_MAX_SHARE[cfg["controller"]["kind"]]
    return min(DT_MAX_CAP, share * STABILITY_LIMIT[sim["integrator"]] / lam, sim["duration"])


def desired_path(cfg: Config, samples: int = 2001) -> np.ndarray:
    """h_d sampled over [0, T] in numpy, shape (samples, 2) (for validation and plots)."""
    import jax

    from fatjax.trajectory import TrajectoryParams, desired

    t = cfg["trajectory"]
    with jax.default_device(jax.local_devices(backend="cpu")[0]):
        p = TrajectoryParams(**{k: np.asarray(t[k], float) for k in TrajectoryParams._fields})
        times = np.linspace(0.0, cfg["simulation"]["duration"], samples)
        return np.asarray(desired(p, t["kind"], times).pos)


def _check_workspace(cfg: Config) -> None:
    """The start and h_d must be reachable elbow up, |sin q2| >= simulation.singularity_margin.

    n = 3: the test applies to the wrist point h - l3 (cos phi, sin phi) and links 1, 2,
    since det J = l1 l2 sin q2 (the tool link's angle q3 never makes J singular).
    """
    lengths = cfg["robot"]["link_lengths"]
    l1, l2 = lengths[0], lengths[1]
    margin = cfg["simulation"]["singularity_margin"]
    pts = [("trajectory.start", np.asarray(cfg["trajectory"]["start"])[None, :])]
    key = {"circle": "trajectory.center", "square": "trajectory.corners", "hold": "trajectory.center"}[cfg["trajectory"]["kind"]]
    pts.append((key, desired_path(cfg)))
    wrist = ""
    if len(lengths) == 3:
        phi = cfg["trajectory"]["orientation"]
        offset = lengths[2] * np.array([math.cos(phi), math.sin(phi)])
        pts = [(name, p - offset) for name, p in pts]
        wrist = f" (wrist point, trajectory.orientation = {phi:.3g} rad)"
    for name, p in pts:
        c2 = (np.sum(p**2, axis=1) - l1**2 - l2**2) / (2 * l1 * l2)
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
def _read_toml(path: Path, seen: tuple[Path, ...] = ()) -> dict[str, Any]:
    if path in seen:
        raise ConfigError(f"include: {path} includes itself")
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML ({err})") from None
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


def load_config(path: str | Path | None = None, overrides: Iterable[str] | Mapping[str, Any] | None = None) -> Config:
    """Read, merge (`include = [...]` files first), override and validate a TOML config.

    overrides: "TABLE.KEY=VALUE" strings (VALUE a TOML literal) or a {dotted key: value}
    mapping. path None means the built-in defaults (the paper's circle case).
    Raises ConfigError with a one-line message naming the key.
    """
    raw: dict[str, Any] = {} if path is None else _read_toml(Path(path).resolve())
    for table, body in raw.items():
        if not isinstance(body, Mapping):
            raise ConfigError(f"{table}: expected a [table], got {body!r}")
    if overrides:
        items = list(overrides.items() if isinstance(overrides, Mapping) else (parse_override(o) for o in overrides))
        layer: dict[str, dict[str, Any]] = {}
        for dotted, value in items:
            table, key = _split_key(dotted)
            layer.setdefault(table, {})[key] = value
        _merge(raw, layer)
    return validate(raw, str(path) if path is not None else "<defaults>")


# ----------------------------------------------------------------------------- to arrays
def build(cfg: Config, save_every: int | None = None):
    """Convert a validated Config into the rollout's (Params, Static).

    save_every: override simulation.save_every (0 records no trajectory).
    The controller's model (J's link lengths, H) is the config's nominal plant, so a
    batch that perturbs the true plant leaves the controller unchanged.
    """
    import jax.numpy as jnp

    from fatjax.simulate import use_precision

    use_precision(cfg)  # simulation.precision sets JAX's float width before any array is made
    from fatjax.arm import ArmParams
    from fatjax.contact import WallParams
    from fatjax.controllers import ControllerParams, ModelParams, ProposedGains, StandardGains
    from fatjax.impedance import ImpedanceParams
    from fatjax.motor import MotorParams
    from fatjax.plant import PayloadParams, PlantParams
    from fatjax.rollout import Params, Static
    from fatjax.trajectory import TrajectoryParams

    def arr(x: Any):
        return jnp.asarray(np.asarray(x, dtype=float), dtype=jnp.result_type(float))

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
    gains_cls = ProposedGains if kind == "proposed" else StandardGains
    controller = ControllerParams(
        gains=tab(gains_cls, kind),
        impedance=tab(ImpedanceParams, "impedance"),
        model=ModelParams(arr(r["link_lengths"]), arr(mo["torque_constant"])),
    )
    params = Params(plant, controller, tab(TrajectoryParams, "trajectory"))
    sim = cfg["simulation"]
    static = Static(
        n_links=cfg.n_links,
        controller=kind,
        reference=cfg["proposed"]["reference"],
        basis_terms=cfg[kind]["basis_terms"],
        trajectory=cfg["trajectory"]["kind"],
        integrator=sim["integrator"],
        grid=time_grid(cfg),
        save_every=sim["save_every"] if save_every is None else save_every,
        divergence_threshold=sim["divergence_threshold"],
    )
    return params, static
