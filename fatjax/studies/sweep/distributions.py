"""A sweep's distributions: parsing a {config key: {kind, parameters}} table (parse_distributions,
check_shapes) and drawing from it (sample), deterministic per (seed, key). They hold no sweep-only
state: the tuner's [tune.dist] reuses them with its own `where` and seeds."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import zlib
from collections.abc import Mapping
from typing import Any

import numpy as np

from fatjax.config.load import Config, ConfigError, schema
from fatjax.config.owned import DISTRIBUTIONS, SWEEP
from fatjax.runs.batch import batchable
from fatjax.util.schema import check_table, check_value, suggest


@dataclasses.dataclass(frozen=True)
class Distribution:
    """One key's distribution. params: {name: float array}; shape: the shape of one draw
    (() for a scalar draw, (k,) when a parameter lists one value per entry)."""

    kind: str
    params: Mapping[str, np.ndarray]
    shape: tuple[int, ...]
    source: str = ""  # kind "identified": the digest of the report's fit (keys of one fit are drawn jointly)
    report: str = ""  # kind "identified": the report's path as given (for describe and messages)

    def describe(self) -> dict[str, Any]:
        if self.kind == "identified":  # the key's own entries, not the report's whole covariance
            idx = self.params["index"].astype(int)
            return {"kind": self.kind, "report": self.report, "fitted": np.exp(self.params["mean_log"][idx]).tolist(),
                    "std_log": np.sqrt(np.diag(self.params["cov_log"])[idx]).tolist()}
        return {"kind": self.kind, **{k: v.tolist() for k, v in self.params.items()}}


def combination_text(combo: Mapping[str, Any]) -> str:
    """A combination of log parameters of a fatjax-identify report ({"log_weights": {name: w}}) in the
    words its report.md and the "identified" kind's refusals use: "+0.707 log a -0.707 log b"."""
    return " ".join(f"{w:+.3f} log {n}" for n, w in combo.get("log_weights", {}).items())


def identified(name: str, key: str, path: str) -> Distribution:
    """kind = "identified": `key`'s entries from a fatjax-identify report.json, log-normal about the
    fitted values with the fit's covariance of log p. ConfigError (one line naming `name`) when the
    report cannot be read, does not fit `key`, leaves an entry of it unidentified (quoting the
    report's unidentified combinations), or has no covariance (an older report)."""
    from pathlib import Path

    where = f"{name}.report"
    try:
        rep = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise ConfigError(f"{where}: cannot read {path!r} as a fatjax-identify report.json ({err})") from None
    if not isinstance(rep, dict) or not isinstance(rep.get("parameters"), list):
        raise ConfigError(f"{where}: {path!r} is not a fatjax-identify report.json (no \"parameters\" list)")
    if rep.get("covariance_log") is None:
        raise ConfigError(f"{where}: {path!r} has no covariance_log (written by an older fatjax-identify); run fatjax-identify again")
    ps = rep["parameters"]
    mine = [i for i, p in enumerate(ps) if p.get("key") == key]
    if not mine:
        fitted = sorted({p.get("key") for p in ps})
        raise ConfigError(f"{name}: {key} was not fitted in {path!r} (it fits {', '.join(map(str, fitted))})")
    for i in mine:
        if not ps[i].get("identified"):
            combos = "; ".join(combination_text(c) for c in rep.get("unidentified_combinations", [])) or "see its report.md"
            raise ConfigError(f"{name}: {ps[i]['name']} is not identified by {path!r}: the data cannot tell apart "
                              f"(sum of weight x log parameter undetermined) {combos}")
    cov = np.asarray(rep["covariance_log"], float)
    if cov.shape != (len(ps), len(ps)) or not np.all(np.isfinite(cov)):
        raise ConfigError(f"{where}: {path!r} has a covariance_log that is not a finite {len(ps)}x{len(ps)} matrix")
    fitted = np.asarray([p["fitted"] for p in ps], float)
    mean_log = np.log(fitted)
    vector = ps[mine[0]].get("index") is not None
    shape = (len(mine),) if vector else ()
    return Distribution("identified", {"index": np.asarray(mine, float), "mean_log": mean_log, "cov_log": cov}, shape,
                        source=_fit_digest(ps, fitted, cov), report=str(path))


def _fit_digest(ps: list, fitted: np.ndarray, cov: np.ndarray) -> str:
    """What names one fit: a digest of the report's parameters (name, key, index), their fitted values
    and the covariance of log p, as the report states them (float64 bytes of the parsed JSON numbers,
    not of anything computed from them, so every machine gets the same digest)."""
    h = hashlib.sha256()
    h.update(json.dumps([[p.get("name"), p.get("key"), p.get("index")] for p in ps]).encode())
    h.update(np.ascontiguousarray(fitted, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(cov, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def parse_distributions(table: Mapping[str, Any], where: str = "sweep.dist") -> dict[str, Distribution]:
    """Validate a {dotted config key: {kind = ..., parameters}} table into Distributions.

    Raises ConfigError (one line naming `where`.key) on an unknown or unbatchable key,
    an unknown distribution, a missing or extra parameter, a negative std, low > high,
    mismatched entry counts, or bad choice weights.
    """

    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: expected a table of distributions, got {table!r}")
    out: dict[str, Distribution] = {}
    for key, body in table.items():
        name = f"{where}.{key}"
        if key not in batchable():
            raise ConfigError(f"{name}: not a config key that can vary per scenario{suggest(key, batchable())}")
        if not isinstance(body, Mapping):
            raise ConfigError(f"{name}: expected a table like {{kind = \"uniform\", low = 0.0, high = 1.0}}, got {body!r}")
        kind = body.get("kind")
        if kind is None:
            raise ConfigError(f"{name}.kind: missing; expected one of {', '.join(DISTRIBUTIONS)}")
        if not isinstance(kind, str) or kind not in DISTRIBUTIONS:  # a list or table here is unhashable: not a kind either
            raise ConfigError(f"{name}.kind: unknown distribution {kind!r}; expected one of {', '.join(DISTRIBUTIONS)}{suggest(str(kind), DISTRIBUTIONS)}")
        fields = DISTRIBUTIONS[kind]
        checked = check_table(name, fields, {p: v for p, v in body.items() if p != "kind"},
                              unknown=f"not a parameter of {kind} (takes {', '.join(fields)})", missing=f"missing parameter of {kind}")
        if kind == "identified":
            out[key] = identified(name, key, checked["report"])
            continue
        params = {p: np.asarray(v, dtype=float) for p, v in checked.items() if v is not None}
        if kind == "choice":
            vals = params["values"]
            shape = tuple(vals.shape[1:])
            if "weights" in params:
                w = params["weights"]
                if w.shape != (vals.shape[0],):
                    raise ConfigError(f"{name}.weights: expected {vals.shape[0]} weights (one per value), got {body['weights']!r}")
                if not w.sum() > 0:  # (each weight is >= 0: DISTRIBUTIONS)
                    raise ConfigError(f"{name}.weights: must be non-negative with a positive sum, got {body['weights']!r}")
        else:
            shapes = {a.shape for a in params.values() if a.ndim}
            if len(shapes) > 1:
                raise ConfigError(f"{name}: parameter lists differ in length ({', '.join(f'{p} has {a.size}' for p, a in params.items())})")
            shape = shapes.pop() if shapes else ()
            a, b = (params[p] for p in fields)  # (std >= 0: DISTRIBUTIONS)
            if kind == "uniform" and np.any(a > b):
                raise ConfigError(f"{name}: low {body['low']!r} exceeds high {body['high']!r}")
            if kind == "lognormal" and np.any(a + 8.0 * b >= np.log(np.finfo(float).max)):
                # mean and std are of log(value): a draw 8 std above the mean would be inf, and the batch
                # would flag every such scenario before refusing the key it cannot name
                raise ConfigError(f"{name}.mean: a lognormal's mean and std are of log(value); exp(mean + 8 std) = "
                                  f"exp({float(np.max(a + 8.0 * b)):.4g}) overflows float64 (did you mean mean = log({body['mean']!r})?)")
        table_name, field = key.split(".")
        if shape and schema()[table_name][field].kind == "float":
            raise ConfigError(f"{name}: {key} is a scalar, but the distribution draws {shape[0]} entries")
        out[key] = Distribution(kind, params, shape)
    return out


def check_shapes(dists: Mapping[str, Distribution], cfg: Config, where: str = "sweep.dist") -> None:
    """ConfigError naming `where`.key when a distribution draws a number of entries that its
    config key (a vector of one entry per joint, or an x, y point) does not have."""
    for key, d in dists.items():
        leaf = np.shape(cfg.get(key))
        if d.shape and d.shape != leaf:
            want = f"{leaf[0]} entries" if leaf else "a scalar"
            raise ConfigError(f"{where}.{key}: the distribution draws {d.shape[0]} entries, but {key} has {want} ({cfg.n_links}-link arm)")


def _stream(seed: int, key: str):
    import jax

    # A stable per-key stream: adding or removing another key leaves this key's draws unchanged.
    return jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(key.encode()) & 0x7FFFFFFF)


_BLOCK = 4096


@functools.cache
def _draw_fn():
    import jax
    import jax.numpy as jnp

    # Draws start .. start + _BLOCK - 1 of a stream; one compile per (shape, kind), whatever n.
    def draws(stream, start, shape: tuple[int, ...], normal: bool, dtype):
        idx = start + jnp.arange(_BLOCK, dtype=jnp.uint32)
        keys = jax.vmap(lambda j: jax.random.fold_in(stream, j))(idx)
        f = jax.random.normal if normal else jax.random.uniform
        return jax.vmap(lambda k: f(k, shape, dtype))(keys)

    return jax.jit(draws, static_argnums=(2, 3, 4))


def sample(dists: Mapping[str, Distribution], n: int, seed: int) -> dict[str, np.ndarray]:
    """n draws of every distribution: {key: float64 array (n,) + dist.shape}.

    Deterministic given (seed, key): draw j of a key uses the key fold_in(fold_in(seed,
    crc32(key)), j), so results do not depend on chunking, on the other keys, or on the
    device, and the first m of n draws equal an m-draw sample.
    """
    import jax
    import jax.numpy as jnp

    check_value("samples", SWEEP["samples"], n)
    check_value("seed", SWEEP["seed"], seed)
    dtype = jnp.result_type(float)
    draw = _draw_fn()
    out: dict[str, np.ndarray] = {}
    with jax.default_device(jax.local_devices(backend="cpu")[0]):
        out.update(_sample_identified({k: d for k, d in dists.items() if d.kind == "identified"}, n, seed, draw, dtype))
        for key in sorted(k for k, d in dists.items() if d.kind != "identified"):
            d = dists[key]
            normal = d.kind in ("normal", "lognormal")
            shape = () if d.kind == "choice" else d.shape
            stream = _stream(seed, key)
            blocks = [np.asarray(draw(stream, jnp.uint32(b), shape, normal, dtype), float) for b in range(0, n, _BLOCK)]
            u = np.concatenate(blocks)[:n]
            p = d.params
            if d.kind == "choice":
                w = p.get("weights", np.ones(p["values"].shape[0]))
                cdf = np.cumsum(w) / np.sum(w)
                idx = np.minimum(np.searchsorted(cdf, u, side="right"), len(w) - 1)
                out[key] = p["values"][idx].astype(float)
            elif d.kind == "uniform":
                out[key] = p["low"] + (p["high"] - p["low"]) * u
            else:
                x = p["mean"] + p["std"] * u
                out[key] = np.exp(x) if d.kind == "lognormal" else x
    return out


def _sample_identified(dists: Mapping[str, Distribution], n: int, seed: int, draw: Any, dtype: Any) -> dict[str, np.ndarray]:
    """The keys of kind "identified", jointly per report: exp(mean + S z) with z standard normal
    and S S^T the report's covariance of log p restricted to the drawn entries (S by eigh: the
    covariance is singular along unidentified directions of other keys). Draw j of a group uses
    the stream of (seed, "identified:" + the fit's digest + the group's keys), fold_in j, as sample's
    do. A group is the keys of one fit (Distribution.source is _fit_digest of the report), not of one
    path, so a report moved or named differently, or named two ways in one table, gives the same
    scenarios."""
    import jax.numpy as jnp

    out: dict[str, np.ndarray] = {}
    for source in sorted({d.source for d in dists.values()}):
        keys = sorted(k for k, d in dists.items() if d.source == source)
        idx = np.concatenate([dists[k].params["index"].astype(int) for k in keys])
        first = dists[keys[0]].params
        mean, cov = first["mean_log"][idx], first["cov_log"][np.ix_(idx, idx)]
        lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
        root = vec * np.sqrt(np.clip(lam, 0.0, None))
        stream = _stream(seed, "identified:" + source + ":" + ",".join(keys))
        blocks = [np.asarray(draw(stream, jnp.uint32(b), (idx.size,), True, dtype), float) for b in range(0, n, _BLOCK)]
        x = np.exp(mean + np.concatenate(blocks)[:n] @ root.T)  # (n, entries)
        at = 0
        for k in keys:
            d = dists[k]
            m = d.params["index"].size
            out[k] = x[:, at:at + m].reshape((n, *d.shape))
            at += m
    return out
