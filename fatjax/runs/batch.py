"""Batched scenarios: one compiled, vmapped rollout over per-scenario parameter values.

    metrics = simulate_batch(cfg, {"payload.mass": [0.0, 2.0, 4.0], "wall.stiffness": [1e3, 5e3, 2e4]})
    metrics["mse_task"]            # (3,) one value per scenario

A scenario is a set of dotted config keys (see batchable()) with per-scenario values;
every other parameter stays shared. Keys of the plant tables ([robot], [motor],
[wall], [payload]) change only the TRUE plant: the controller's model (J's link
lengths and H, `ControllerParams.model`) keeps the config's nominal values, so
perturbing them is plant/model mismatch.

The scenario axis is processed in chunks of C scenarios (C a multiple of LANES times
the device count; the last chunk is padded by repeating one of its scenarios and the
padding dropped, so every chunk has the same shape and compiles once) and sharded over
all devices of a one-axis mesh ("batch") with jax.sharding. For a given per-device width a
scenario's result does not depend on where it falls in the batch (bit for bit); a different C
or device count compiles different vectorised code and changes metrics in the last bits
(about 1e-14 relative; see chunk_size).
"""

from __future__ import annotations

import functools
import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import jax
import numpy as np
from jax import Array
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from fatjax.config.load import Config, ConfigError, build, schema
from fatjax.controllers import registry
from fatjax.sim.metrics import METRIC_NAMES, Metrics
from fatjax.sim.rollout import Params, Static, rollout
from fatjax.util.schema import suggest

# Config table -> the Params sub-tree its leaves live in.
_PLANT_GROUPS = {"robot": "arm", "motor": "motor", "wall": "wall", "payload": "payload"}
_NUMERIC = ("float", "vec", "point")


def _static_keys(table: str) -> tuple[str, ...]:
    return registry.get(table).options if table in registry.REGISTRY else ()


@functools.cache
def batchable() -> frozenset[str]:
    """Dotted config keys that may vary per scenario: every numeric key of [robot], [motor],
    [wall], [payload], [impedance], the numeric gains of each registered controller's table,
    and trajectory.start. A controller's static options (basis_terms, reference), kind and the
    other [trajectory] keys are static or shared. Cached (rebuilt by registry.register)."""
    full = schema()
    keys = set()
    for table in (*_PLANT_GROUPS, "impedance", *registry.names()):
        keys.update(f"{table}.{k}" for k, f in full[table].items() if f.kind in _NUMERIC and k not in _static_keys(table))
    keys.add("trajectory.start")
    return frozenset(keys)


registry.on_change(batchable.cache_clear)

DEFAULT_MAX_CHUNK = 4096
# Scenarios per device come in multiples of LANES: XLA's CPU code handles a batch in SIMD
# vectors (4 or 8 doubles) plus a scalar remainder that rounds a few operations differently,
# so a scenario's last bits would otherwise depend on where the chunk boundaries fall.
LANES = 8


def gains_kind(gains: Any) -> str:
    """The registered controller whose gains type ControllerParams.gains is."""
    for name in registry.names():
        if isinstance(gains, registry.get(name).gains):
            return name
    raise TypeError(f"unknown controller gains type {type(gains).__name__}")


def check_keys(keys: Iterable[str], controller_kind: str) -> None:
    """Raise ConfigError (one line, naming the key) unless every key is batchable for this controller.

    A gains key of the other controller's table (standard.Kd while running proposed)
    is an error: it would silently do nothing.
    """
    for key in keys:
        if not isinstance(key, str):
            raise ConfigError(f"scenarios: keys must be dotted config keys (strings), got {key!r}")
        if key not in batchable():
            if _in_schema(key):  # a real key that sets the structure: a near name would mislead
                raise ConfigError(f"{key}: cannot vary per scenario (it is static or shared: it sets the grid, the controller or "
                                  "its structure); set it in the config (load_config overrides) and build again")
            raise ConfigError(f"{key}: is not a config key{suggest(key, batchable())}")
        table = key.split(".")[0]
        if table in registry.REGISTRY and table != controller_kind:
            raise ConfigError(f"{key}: not a gain of the controller being run ({controller_kind})")


def _in_schema(key: str) -> bool:
    table, _, field = key.partition(".")
    return field in schema().get(table, {})


def _leaf(params: Params, key: str) -> Array:
    table, field = key.split(".")
    if table in _PLANT_GROUPS:
        return getattr(getattr(params.plant, _PLANT_GROUPS[table]), field)
    if table == "impedance":
        return getattr(params.controller.impedance, field)
    if table == "trajectory":
        return getattr(params.trajectory, field)
    return getattr(params.controller.gains, field)


def _one_line(value: Any, width: int = 60) -> str:
    """repr(value) on one line, at most `width` characters (an error message is one line)."""
    text = " ".join(repr(value).split())
    return text if len(text) <= width else text[: width - 3] + "..."


def _dtype_kind(value: Any) -> str | None:
    """numpy's dtype kind of a value ('f', 'i', 'b', 'c', 'U', 'O', ...): a JAX array's or tracer's own,
    else what np.asarray makes of it; None where numpy cannot tell (a list holding tracers)."""
    dtype = getattr(value, "dtype", None)
    if dtype is not None:
        try:
            return np.dtype(dtype).kind
        except TypeError:  # a dtype numpy cannot read (a PRNG key's): not numbers
            return "O"
    try:
        return np.asarray(value).dtype.kind
    except Exception:  # a list of tracers: jnp.asarray below converts it or says why not
        return None


def _as_leaf(key: str, leaf: Array, value: Any) -> Array:
    import jax.numpy as jnp

    if isinstance(value, (str, bytes, bool, np.bool_)) or _dtype_kind(value) not in (None, *"iuf"):
        # booleans, strings (a list of them too) and complex numbers are not gains: refused, not cast
        raise ConfigError(f"{key}: expected a number or an array of numbers, got {_one_line(value)}")
    try:
        v = jnp.asarray(value, dtype=leaf.dtype)
    except (TypeError, ValueError):
        raise ConfigError(f"{key}: expected a number or an array of numbers, got {_one_line(value)}") from None
    except OverflowError:  # a Python int beyond float range (10**400)
        raise ConfigError(f"{key}: {str(value)[:20]}... is beyond the range of a {jnp.dtype(leaf.dtype).name}") from None
    if v.shape == leaf.shape:
        return v
    if v.ndim == 0:
        return jnp.broadcast_to(v, leaf.shape)
    raise ConfigError(f"{key}: a value of shape {v.shape}; expected () or {leaf.shape}")


def replace(params: Params, values: Mapping[str, Any]) -> Params:
    """Params with the leaves named by dotted config keys replaced by `values`:
    `fatjax.replace(params, {"proposed.Kp": kp, "payload.mass": m})`.

    Each value is shaped like its leaf or is a scalar broadcast to it. Pure and
    jit/vmap-friendly (errors for unknown keys are raised at trace time). Plant keys
    change params.plant only; params.controller.model (what the controller assumes of
    J and H) is never touched. Gains keys go to params.controller.gains, impedance.*
    to params.controller.impedance, trajectory.start to params.trajectory.start.
    An unknown or static key, a gain of the controller not being run, a wrong shape or a
    non-numeric value is a ConfigError naming the key.
    """
    if not isinstance(params, Params):
        raise ConfigError(f"replace: params must be the Params of fatjax.build(config), got {type(params).__name__}")
    if not isinstance(values, Mapping):
        raise ConfigError(f"replace: expected a mapping of dotted config keys to values, got {type(values).__name__}")
    check_keys(values, gains_kind(params.controller.gains))
    repl: dict[str, dict[str, Array]] = defaultdict(dict)
    for key, value in values.items():
        table, field = key.split(".")
        group = _PLANT_GROUPS.get(table, "gains" if table in registry.REGISTRY else table)
        repl[group][field] = _as_leaf(key, _leaf(params, key), value)

    def put(tree: Any, group: str) -> Any:
        return tree._replace(**repl[group]) if group in repl else tree

    pl, ct = params.plant, params.controller
    plant = pl._replace(**{g: put(getattr(pl, g), g) for g in _PLANT_GROUPS.values()})
    controller = ct._replace(gains=put(ct.gains, "gains"), impedance=put(ct.impedance, "impedance"))
    return Params(plant, controller, put(params.trajectory, "trajectory"))


def share_equal(stacked: Params) -> tuple[Params, Params]:
    """A stacked batch with the leaves its scenarios share taken once: (params, axes).

    stacked: Params whose every leaf has the same leading batch axis B >= 1 (what jnp.stack over B
    Params, or a jax.vmap that returns Params, makes). Each leaf whose B entries are bit for bit
    the same (so -0.0 and 0.0 differ) becomes its first entry; axes is the matching in_axes tree,
    0 for a leaf that varies and None for a shared one, so that

        params, axes = fatjax.share_equal(stacked)
        jax.vmap(f, in_axes=(axes,))(params)     # = jax.vmap(f)(stacked), to rounding

    When every leaf is shared (B identical scenarios), the first leaf in tree order stays batched,
    so that the vmap keeps its B.

    Why: a batch computes a shared leaf's work once. Above all, the time-only signals (h_d and
    the FAT basis at each step's stage times) are the batch's one copy when trajectory.* and the
    basis period are shared, and every scenario's own copy when they are batched
    (`python docs/probes/batch_shared_leaves.py`; docs/sweeps.md, "A Params you stacked yourself").
    Results agree to rounding, not to the bit: unbatched sines are libm's, batched ones
    fatjax.physics.trig's polynomials.

    It compares values, so it takes concrete arrays: call it outside jit and vmap. A TypeError for
    a traced or non-Params input, a ValueError naming the leaf whose leading axis differs or is empty."""
    import jax.numpy as jnp

    if not isinstance(stacked, Params):
        raise TypeError(f"share_equal: expected a stacked Params, got {type(stacked).__name__}")
    flat, treedef = jax.tree_util.tree_flatten_with_path(stacked)
    if any(isinstance(leaf, jax.core.Tracer) for _, leaf in flat):
        raise TypeError("share_equal: compares the scenarios' values, so it needs concrete arrays: call it outside jit and vmap")
    size = None
    for path, leaf in flat:
        shape = np.shape(leaf)
        if not shape or shape[0] == 0 or (size is not None and shape[0] != size):
            raise ValueError(f"share_equal: leaf {jax.tree_util.keystr(path)} has shape {shape}; every leaf needs the leading "
                             f"batch axis{' (of at least one scenario)' if size is None else f' of size {size}'} (a Params of one "
                             "scenario? stack B of them first: jax.tree.map(lambda *x: jnp.stack(x), p1, p2, ...))")
        size = shape[0]
    out, axes = [], []
    for _, leaf in flat:
        a = np.ascontiguousarray(np.asarray(leaf))
        bits = a.reshape(a.shape[0], -1).view(np.uint8)  # bit patterns, one row a scenario
        shared = bool((bits == bits[:1]).all())
        out.append(jnp.asarray(leaf[0]) if shared else jnp.asarray(leaf))
        axes.append(None if shared else 0)
    if all(a is None for a in axes):
        out[0], axes[0] = jnp.asarray(flat[0][1]), 0
    return jax.tree_util.tree_unflatten(treedef, out), jax.tree_util.tree_unflatten(treedef, axes)




# ----------------------------------------------------------------------------- compiled batch
def _scenario_metrics(params: Params, values: Mapping[str, Array], static: Static) -> Metrics:
    return jax.vmap(lambda v: rollout(replace(params, v), static).metrics)(values)


@functools.lru_cache(maxsize=8)
def _mesh(devices: tuple) -> Mesh:
    return Mesh(np.array(devices, dtype=object), ("batch",))


@functools.lru_cache(maxsize=8)
def _compiled(devices: tuple) -> Callable:
    mesh = _mesh(devices)
    rep, bat = NamedSharding(mesh, PartitionSpec()), NamedSharding(mesh, PartitionSpec("batch"))
    return jax.jit(_scenario_metrics, static_argnums=2, in_shardings=(rep, bat), out_shardings=bat)


def batch_function() -> Callable:
    """The jitted `(params, values, static) -> Metrics` for the current devices (its
    `_cache_size()` counts compilations)."""
    return _compiled(tuple(jax.devices()))


def chunk_size(n_scenarios: int, chunk: int | None, n_devices: int) -> int:
    """Scenarios per compiled call: `chunk` (default: all, at most DEFAULT_MAX_CHUNK; never more than
    n_scenarios) rounded up so that each device gets a multiple of LANES scenarios (just one when
    n_scenarios is 1).

    Per-device widths that are multiples of the SIMD width send every lane of a chunk down the
    same vectorised code, so a scenario's result does not depend on its position in the batch.
    Different widths are different XLA programs: results then agree to about 1e-14 relative,
    not bit for bit (tests/test_sweep.py::test_chunk_size_changes_results_only_in_the_last_bits).
    """
    c = min(n_scenarios, DEFAULT_MAX_CHUNK) if chunk is None else chunk
    if not isinstance(c, (int, np.integer)) or isinstance(c, bool) or c < 1:
        raise ConfigError(f"chunk: must be a positive number of scenarios, got {chunk!r}")
    c = min(int(c), n_scenarios)  # never a chunk (compiled shape, memory) wider than the batch
    per_device = math.ceil(int(c) / n_devices)
    if n_scenarios > 1:
        per_device = LANES * math.ceil(per_device / LANES)
    return n_devices * per_device


def _global_array(x: np.ndarray, sharding: NamedSharding) -> Array:
    # Works for one process and for several (jax.distributed): each process fills its own shards.
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def _to_host(x: Array) -> np.ndarray:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def scenario_arrays(params: Params, scenarios: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], int]:
    """Per-key numpy arrays in the leaves' dtypes, each (B,) or (B,) + leaf shape, and B.

    Raises ConfigError naming the key on a ragged batch or a wrongly shaped value."""
    if not isinstance(scenarios, Mapping):
        raise ConfigError(f"scenarios: expected a mapping {{dotted key: values}}, got {type(scenarios).__name__}")
    out, size = {}, None
    for key, value in scenarios.items():
        leaf = _leaf(params, key)
        try:
            raw = np.asarray(value)
            if raw.dtype.kind not in "iuf":  # booleans, strings, objects (ragged lists), complex
                raise TypeError(raw.dtype)
            a = np.asarray(raw, dtype=np.dtype(leaf.dtype))
        except (ValueError, TypeError, OverflowError):
            raise ConfigError(f"{key}: scenario values must be numbers, one per scenario (or one vector each, all the same length); "
                              f"got {_one_line(value)}") from None
        if a.ndim == 0 or a.shape[1:] not in ((), tuple(leaf.shape)):
            want = "(B,)" if leaf.ndim == 0 else f"(B,) or (B, {', '.join(map(str, leaf.shape))})"
            raise ConfigError(f"{key}: scenario values have shape {a.shape}; expected {want}")
        if size is not None and a.shape[0] != size:
            raise ConfigError(f"{key}: {a.shape[0]} scenarios, but other keys have {size}")
        size = a.shape[0]
        out[key] = a
    if not size:
        raise ConfigError("scenarios: at least one key with at least one value is needed")
    return out, size


def batched_metrics(
    params: Params,
    static: Static,
    scenarios: Mapping[str, Any],
    chunk: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Metrics:
    """Metrics of every scenario: each leaf has a leading axis B (numpy arrays).

    scenarios: {dotted key: values of shape (B,) or (B,) + leaf shape}. Runs one jitted
    vmap of the rollout per chunk of C scenarios (see chunk_size), sharded over all
    devices; a second call with the same key set, C and static does not recompile.
    progress(done_chunks, total_chunks) is called after each chunk.
    """
    check_keys(scenarios, gains_kind(params.controller.gains))
    values, size = scenario_arrays(params, scenarios)
    devices = tuple(jax.devices())
    fn, mesh = _compiled(devices), _mesh(devices)
    c = chunk_size(size, chunk, len(devices))
    rep, bat = NamedSharding(mesh, PartitionSpec()), NamedSharding(mesh, PartitionSpec("batch"))
    params_g = jax.tree_util.tree_map(lambda a: _global_array(np.asarray(a), rep), params)
    starts = range(0, size, c)
    parts: list[list[np.ndarray]] = []
    for i, start in enumerate(starts):
        idx = np.arange(start, start + c)
        idx = np.where(idx < size, idx, start)  # pad by repeating this chunk's first scenario
        vals = {k: _global_array(np.ascontiguousarray(v[idx]), bat) for k, v in values.items()}
        out = fn(params_g, vals, static)
        valid = min(c, size - start)
        parts.append([_to_host(leaf)[:valid] for leaf in out])
        if progress is not None:
            progress(i + 1, len(starts))
    return Metrics(*(np.concatenate(col) for col in zip(*parts, strict=True)))


def check_values(scenarios: Mapping[str, np.ndarray]) -> None:
    """The schema's per-key rules (finite; positive / non-negative) on every scenario value."""
    for key, a in scenarios.items():
        table, field = key.split(".")
        check = schema()[table][field].check
        flat = np.asarray(a, float).reshape(len(a), -1)
        bad = ~np.all(np.isfinite(flat), axis=1)
        rule = "finite"
        if check == "positive":
            bad |= ~np.all(flat > 0, axis=1)
            rule = "positive"
        elif check == "nonneg":
            bad |= ~np.all(flat >= 0, axis=1)
            rule = "non-negative"
        if bad.any():
            i = int(np.argmax(bad))
            raise ConfigError(f"{key}: scenario {i} has {a[i].tolist()!r}; values must be {rule}")


INFEASIBLE = "infeasible"
"""Extra key of simulate_batch's result: True for a scenario that cannot be run as given."""


def infeasible_scenarios(config: Config, scenarios: Mapping[str, np.ndarray], size: int) -> tuple[np.ndarray, dict[str, int]]:
    """Scenarios that cannot be run as given, before running them: (bool (B,), {reason: count}).

    The rules of a single run (fatjax.config.plausible.implausible, which load_config applies
    too), per scenario: a trajectory.start out of its arm's reach (robot.link_lengths, elbow up:
    the inverse kinematics would silently clip it), within simulation.singularity_margin of a
    singular pose, or inside the wall; a centre of mass off its link; a payload window that is
    reversed, empty or after the run; a value outside its plausible range. And an arm that
    cannot follow the desired path h_d (when robot.link_lengths vary).
    """
    from fatjax.config.load import desired_path
    from fatjax.config.plausible import implausible, reach

    bad = np.zeros(size, bool)
    reasons: dict[str, int] = {}

    def flag(mask: np.ndarray, reason: str) -> None:
        new = mask & ~bad
        if new.any():
            reasons[reason] = reasons.get(reason, 0) + int(new.sum())
        bad[:] |= mask

    for f in implausible(config, scenarios, size, window_in_run=False):
        flag(f.mask, f"{f.key} {f.reason}")
    if "robot.link_lengths" in scenarios:
        n = config.n_links
        a = np.asarray(scenarios["robot.link_lengths"], float).reshape(size, -1)
        lengths = np.broadcast_to(a, (size, n)) if a.shape[1] == 1 else a
        margin = config["simulation"]["singularity_margin"]
        phi = config["trajectory"]["orientation"]
        path = desired_path(config, 401)[None, :, :]
        for lo in range(0, size, 4096):  # bounded temporaries
            part = lengths[lo : lo + 4096]
            _, u, g = reach(np.broadcast_to(path, (part.shape[0], *path.shape[1:])), part, phi, margin)
            flag(np.pad(u.any(axis=1), (lo, size - lo - u.shape[0])), "h_d out of the arm's reach")
            flag(np.pad(g.any(axis=1), (lo, size - lo - g.shape[0])), "h_d within simulation.singularity_margin of a singular pose")
    return bad, reasons


def simulate_batch(
    config: Config,
    scenarios: Mapping[str, Any],
    chunk: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, np.ndarray]:
    """Run B scenarios of `config`: {metric name: array (B,)} (diverged is bool).

    scenarios: {dotted config key (batchable()): array-like of length B}; a value per
    scenario is a scalar (broadcast over a vector key's entries) or a full vector.
    Diverged scenarios have diverged True and divergence_time the time (s); their
    other metrics are those of the state frozen at divergence (finite, not meaningful).
    The result also has "infeasible" (bool (B,)): scenarios that cannot be run as given
    (see infeasible_scenarios: an unreachable start, a path the arm cannot follow,
    payload.t_off before payload.t_on); their metrics are NaN, never a clipped run's numbers.
    Raises ConfigError (one line naming the key) on bad keys, shapes or values, and
    when the batch will not fit in memory (naming chunk).
    """
    from fatjax.config.load import use_precision
    from fatjax.runs.memory import check_batch, check_run

    if not isinstance(config, Config):
        raise ConfigError(f"simulate_batch: expected the Config of fatjax.load_config(...), got {type(config).__name__}")
    if not isinstance(scenarios, Mapping):
        raise ConfigError(f"scenarios: expected a mapping {{dotted key: values}}, got {type(scenarios).__name__}")
    use_precision(config)
    params, static = build(config, save_every=0, fitted=False)  # simulation.tolerance's pilots after the checks
    check_keys(scenarios, static.controller)
    values, size = scenario_arrays(params, scenarios)
    check_values(values)
    c = chunk_size(size, chunk, len(jax.devices()))
    check_run(config, size, 1, "scenarios")
    check_batch(config, size, c, sum(int(np.prod(v.shape[1:])) for v in values.values()), keys=("scenarios", "chunk"))
    bad, _ = infeasible_scenarios(config, values, size)
    if config["simulation"]["tolerance"] is not None or config["simulation"]["events"] != "none":
        static = build(config, save_every=0)[1]  # the fitted grid (contact anchors, tolerance), shared by the batch
    m = batched_metrics(params, static, values, c, progress)
    out = {name: np.asarray(getattr(m, name), bool if name == "diverged" else float) for name in METRIC_NAMES}
    for name in METRIC_NAMES:
        if name != "diverged":
            out[name][bad] = np.nan
    out["diverged"][bad] = False
    out[INFEASIBLE] = bad
    return out

