"""A sweep's distributions: parsing a {config key: {kind, parameters}} table (parse_distributions,
check_shapes) and drawing from it (sample), deterministic per (seed, key). They hold no sweep-only
state: the tuner's [tune.dist] reuses them with its own `where` and seeds."""

from __future__ import annotations

import dataclasses
import functools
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

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, **{k: v.tolist() for k, v in self.params.items()}}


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
        for key in sorted(dists):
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
