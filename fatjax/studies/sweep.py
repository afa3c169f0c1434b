"""Monte Carlo robustness sweeps: sample scenario parameters from distributions, run them batched.

The [sweep] table of a config (kept raw by load_config and validated here, by sweep_spec, before any compilation):

    [sweep]
    samples = 256                            # N scenarios
    seed = 0
    chunk = 128                              # scenarios per compiled call (memory bound)
    controllers = ["proposed", "standard"]   # default: [controller.kind]
    [sweep.dist."payload.mass"]
    kind = "uniform"                         # uniform(low, high) | normal(mean, std)
    low = 0.0                                # | lognormal(mean, std) of log | choice(values[, weights])
    high = 4.0

A parameter may be a list (one entry per joint, or x and y) to draw each entry
independently; with scalar parameters one draw is broadcast over a vector key.
`parse_distributions` and `sample` hold no sweep-only state, so other tables (the
tuner's [tune]) reuse them with their own `where` and seeds.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import math
import sys
import zlib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fatjax.config.load import Config, ConfigError, schema, time_grid
from fatjax.config.owned import DISTRIBUTIONS, SWEEP
from fatjax.controllers.registry import REGISTRY as KINDS
from fatjax.runs.batch import INFEASIBLE, batchable, chunk_size, infeasible_scenarios, simulate_batch
from fatjax.sim.metrics import METRIC_NAMES
from fatjax.util.schema import check_table, check_value, suggest

# The fields of [sweep] and of a distribution's table (kinds, defaults, checks, docs) are declared in
# fatjax.config.owned (SWEEP, DISTRIBUTIONS) and checked by fatjax.util.schema.check_table.
SUMMARY_METRICS = tuple(m for m in METRIC_NAMES if m not in ("diverged", "divergence_time"))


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


# ----------------------------------------------------------------------------- the [sweep] table
@dataclasses.dataclass(frozen=True)
class SweepSpec:
    samples: int
    seed: int
    chunk: int | None
    controllers: tuple[str, ...]
    dists: Mapping[str, Distribution]


def parse_sweep(table: Mapping[str, Any], default_controller: str) -> SweepSpec:
    """Validate a [sweep] table (see the module docstring)."""
    t = check_table("sweep", SWEEP, table)
    ctrls = t["controllers"] or [default_controller]
    if not t["dist"]:
        raise ConfigError('sweep.dist: no distributions; add e.g. [sweep.dist."payload.mass"] kind = "uniform", low = 0.0, high = 4.0')
    dists = parse_distributions(t["dist"], "sweep.dist")
    for key in dists:
        table_name = key.split(".")[0]
        if table_name in KINDS and table_name not in ctrls:
            raise ConfigError(f"sweep.dist.{key}: a gain of {table_name}, which is not in sweep.controllers {ctrls!r}")
    return SweepSpec(t["samples"], t["seed"], t["chunk"], tuple(ctrls), dists)


def sweep_spec(cfg: Config, samples: int | None = None, seed: int | None = None, chunk: int | None = None) -> SweepSpec:
    """The config's [sweep] table, with command-line overrides applied."""
    if "sweep" not in cfg.tables:
        raise ConfigError(f"sweep: {cfg.source} has no [sweep] table (see configs/sweep.toml)")
    spec = parse_sweep(cfg["sweep"], cfg["controller"]["kind"])
    check_shapes(spec.dists, cfg, "sweep.dist")
    over = {k: v for k, v in (("samples", samples), ("seed", seed), ("chunk", chunk)) if v is not None}
    for k, v in over.items():
        check_value(f"--{k}", SWEEP[k], v)
    return dataclasses.replace(spec, **over)


# ----------------------------------------------------------------------------- running
@dataclasses.dataclass(frozen=True)
class SweepResult:
    """values: {key: (N,) or (N, k)} sampled; metrics: {controller: {metric: (N,)}}."""

    spec: SweepSpec
    values: Mapping[str, np.ndarray]
    metrics: Mapping[str, Mapping[str, np.ndarray]]
    config: Config
    chunk: int
    devices: int


def keys_for(controller: str, values: Mapping[str, Any]) -> dict[str, Any]:
    """The scenario keys that apply to `controller` (gains of the other controller dropped)."""
    return {k: v for k, v in values.items() if k.split(".")[0] not in KINDS or k.split(".")[0] == controller}


def extreme_warnings(cfg: Config, values: Mapping[str, np.ndarray]) -> list[str]:
    """Config checks (dt stability, workspace, ...) at each key's sampled min and max, others nominal.

    The sweep still runs (divergence is flagged per scenario); these lines say why some may diverge.
    """
    notes = []
    for key, a in values.items():
        leaf = np.asarray(cfg.get(key), float)
        for what, ext in (("minimum", a.min(axis=0)), ("maximum", a.max(axis=0))):
            v = np.broadcast_to(ext, leaf.shape)
            try:
                cfg.with_values({key: v.tolist() if leaf.ndim else float(v)})
            except ConfigError as err:
                notes.append(f"at the sampled {what} of {key} ({np.round(ext, 6).tolist()}): {err}")
    return notes


def run_sweep(cfg: Config, spec: SweepSpec, show_progress: bool = True) -> SweepResult:
    """Sample spec.dists and run every scenario for every controller of spec.controllers."""
    import jax

    from fatjax.config.load import use_precision
    from fatjax.util.progress import Progress

    check_shapes(spec.dists, cfg, "sweep.dist")
    n_dev = len(jax.devices())
    c = chunk_size(spec.samples, spec.chunk, n_dev)
    check_sweep_memory(cfg, spec, c)
    use_precision(cfg)
    values = sample(spec.dists, spec.samples, spec.seed)
    n_chunks = math.ceil(spec.samples / c)
    metrics = {}
    for kind in spec.controllers:
        ck = cfg if cfg["controller"]["kind"] == kind else cfg.with_values({"controller.kind": kind})
        vals = keys_for(kind, values)
        if show_progress:
            for note in extreme_warnings(ck, vals):
                sys.stderr.write(f"fatjax: warning: {kind}: {note}\n")
            _, reasons = infeasible_scenarios(ck, vals, spec.samples)
            for why, count in reasons.items():
                sys.stderr.write(f"fatjax: warning: {kind}: {count} scenario(s) infeasible ({why}): flagged in scenarios.csv, excluded from the statistics\n")
            with Progress(n_chunks, f"sweep {kind} ({spec.samples} scenarios, chunks of {c})") as bar:
                metrics[kind] = simulate_batch(ck, vals, c, progress=lambda done, total: bar.update(1))
        else:
            metrics[kind] = simulate_batch(ck, vals, c)
    return SweepResult(spec, values, metrics, cfg, c, n_dev)


def check_sweep_memory(cfg: Config, spec: SweepSpec, chunk: int) -> None:
    """ConfigError naming sweep.samples / sweep.chunk when the sweep will not fit in memory (fatjax.runs.memory)."""
    from fatjax.runs.memory import check_batch, check_run

    per = sum(int(np.prod(np.shape(cfg.get(k)) or (1,))) for k in spec.dists)
    for kind in spec.controllers:
        ck = cfg if cfg["controller"]["kind"] == kind else cfg.with_values({"controller.kind": kind})
        check_run(ck, spec.samples, 1, "sweep.samples (--samples)")  # the work budget
        check_batch(ck, spec.samples, chunk, per, len(spec.controllers), keys=("sweep.samples (--samples)", "sweep.chunk (--chunk)"))


def measure_throughput(cfg: Config, spec: SweepSpec, sizes: list[int], repeats: int = 1) -> Iterator[dict[str, Any]]:
    """Scenario-steps per second of the batched rollout, per controller and batch size B.

    Uses the first B scenarios sampled from spec (one chunk of B) and yields one row per
    (controller, B). Each B runs once to compile (timed as `first_s`), then `repeats` more times; the fastest gives run_s (wall),
    cpu_s (this process's CPU time, all threads) and steps_per_s = B steps / run_s.
    """
    from fatjax.config.load import use_precision
    from fatjax.util.timing import once, timed

    use_precision(cfg)
    values = sample(spec.dists, max(sizes), spec.seed)
    for kind in spec.controllers:
        ck = cfg if cfg["controller"]["kind"] == kind else cfg.with_values({"controller.kind": kind})
        steps = time_grid(ck).n_steps  # the controllers' graded grids differ (their dt_max defaults do)
        for b in sizes:
            vals = {k: v[:b] for k, v in keys_for(kind, values).items()}
            first = once(lambda ck=ck, vals=vals, b=b: simulate_batch(ck, vals, b))[0]
            t = timed(lambda ck=ck, vals=vals, b=b: simulate_batch(ck, vals, b), repeats, warmup=0)
            best, cpu = t["best_wall_s"], t["best_cpu_s"]
            yield {"controller": kind, "B": b, "steps": steps, "first_s": first, "run_s": best, "cpu_s": cpu, "steps_per_s": b * steps / best}


def value_columns(values: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Flatten sampled values into CSV columns: "key" for scalar draws, "key[i]" per entry otherwise."""
    cols = {}
    for key in sorted(values):
        a = values[key]
        if a.ndim == 1:
            cols[key] = a
        else:
            for i in range(a.shape[1]):
                cols[f"{key}[{i}]"] = a[:, i]
    return cols


def summarize(metrics: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Per-metric statistics over the scenarios that neither diverged nor were infeasible (and finite values only).

    Returns {"scenarios", "diverged", "fraction_diverged", "infeasible", "fraction_infeasible",
    "metrics": {name: {"count", "mean", "std", "p5", "p50", "p95", "max"} or None when no value
    qualifies}}. std is the population std.
    """
    div = np.asarray(metrics["diverged"], bool)
    inf = np.asarray(metrics.get(INFEASIBLE, np.zeros_like(div)), bool)
    n = int(div.size)
    out: dict[str, Any] = {
        "scenarios": n, "diverged": int(div.sum()), "fraction_diverged": float(div.mean()) if n else 0.0,
        "infeasible": int(inf.sum()), "fraction_infeasible": float(inf.mean()) if n else 0.0,
    }
    stats = {}
    for name in SUMMARY_METRICS:
        v = np.asarray(metrics[name], float)[~(div | inf)]
        v = v[np.isfinite(v)]
        if v.size == 0:
            stats[name] = None
            continue
        p5, p50, p95 = np.percentile(v, [5, 50, 95])
        stats[name] = {
            "count": int(v.size), "mean": float(v.mean()), "std": float(v.std()),
            "p5": float(p5), "p50": float(p50), "p95": float(p95), "max": float(v.max()),
        }
    out["metrics"] = stats
    return out


def _fmt(x: Any) -> str:
    if isinstance(x, (bool, np.bool_)):
        return "True" if x else "False"
    return repr(float(x))


def write_csv(result: SweepResult, path: Path) -> Path:
    """One row per (controller, scenario): its sampled values and its metrics (floats in repr form)."""
    import io

    from fatjax.util.io import atomic_write_text

    cols = value_columns(result.values)
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    names = (*METRIC_NAMES, INFEASIBLE)
    w.writerow(["controller", "scenario", *cols, *names])
    for kind, m in result.metrics.items():
        m = {INFEASIBLE: np.zeros(result.spec.samples, bool), **m}
        for i in range(result.spec.samples):
            w.writerow([kind, i, *(_fmt(c[i]) for c in cols.values()), *(_fmt(m[name][i]) for name in names)])
    return atomic_write_text(path, fh.getvalue())


def summary(result: SweepResult) -> dict[str, Any]:
    s = result.spec
    return {
        "config": result.config.source,
        "samples": s.samples,
        "seed": s.seed,
        "chunk": result.chunk,
        "devices": result.devices,
        "duration": result.config["simulation"]["duration"],
        "distributions": {k: d.describe() for k, d in sorted(s.dists.items())},
        "controllers": {kind: summarize(m) for kind, m in result.metrics.items()},
    }


def _safe_name(col: str) -> str:
    return col.replace("[", "_").replace("]", "").replace(".", "_")


def _counted(m: Mapping[str, np.ndarray]) -> np.ndarray:
    """The scenarios the statistics and figures count: neither diverged nor infeasible."""
    div = np.asarray(m["diverged"], bool)
    return ~(div | np.asarray(m.get(INFEASIBLE, np.zeros_like(div)), bool))


def write_plots(result: SweepResult, out: Path) -> list[Path]:
    """Histograms of mse_task and peak_voltage; mse_task against each sampled column (non-diverged only)."""
    from fatjax.studies.plots import plt, save_figure

    name = Path(result.config.source).stem
    files = []
    for metric, unit in (("mse_task", "m$^2$ s"), ("peak_voltage", "V")):
        fig, ax = plt.subplots(figsize=(6, 4))
        ok = {k: np.asarray(m[metric])[_counted(m)] for k, m in result.metrics.items()}
        allv = np.concatenate([v[np.isfinite(v)] for v in ok.values()])
        bins = np.linspace(allv.min(), allv.max(), 31) if allv.size and allv.max() > allv.min() else 30
        for kind, v in ok.items():
            nd = int((~_counted(result.metrics[kind])).sum())
            ax.hist(v[np.isfinite(v)], bins=bins, alpha=0.55, label=f"{kind} ({nd} diverged or infeasible, excluded)")
        ax.set_xlabel(f"{metric} [{unit}]")
        ax.set_ylabel("scenarios")
        ax.set_title(f"{metric} over {result.spec.samples} scenarios — {name}")
        ax.legend(fontsize=8)
        files.append(save_figure(fig, out / f"hist_{metric}.png"))
    for col, x in value_columns(result.values).items():
        fig, ax = plt.subplots(figsize=(6, 4))
        for kind, m in result.metrics.items():
            ok = _counted(m)
            ax.scatter(x[ok], m["mse_task"][ok], s=8, alpha=0.6, label=kind)
        ax.set_xlabel(col)
        ax.set_ylabel("mse_task [m$^2$ s]")
        ax.set_title(f"mse_task against {col} — {name}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        files.append(save_figure(fig, out / f"mse_task_vs_{_safe_name(col)}.png"))
    return files


def output_names(spec: SweepSpec, plots: bool = True) -> list[str]:
    """The file names write_outputs writes (checked before the sweep runs: fatjax.util.io.check_output_dir)."""
    names = ["scenarios.csv", "summary.json"]
    if plots:
        names += [f"hist_{m}.png" for m in ("mse_task", "peak_voltage")]
        for key in sorted(spec.dists):
            shape = spec.dists[key].shape
            cols = [key] if not shape else [f"{key}[{i}]" for i in range(shape[0])]
            names += [f"mse_task_vs_{_safe_name(c)}.png" for c in cols]
    return names


def write_outputs(result: SweepResult, out: str | Path, plots: bool = True) -> list[Path]:
    """DIR/scenarios.csv, DIR/summary.json and (plots) the figures; returns the paths."""
    from fatjax.util.io import atomic_write_text, check_output_dir, json_safe

    out = check_output_dir(out, "out", output_names(result.spec, plots))
    out.mkdir(parents=True, exist_ok=True)
    files = [write_csv(result, out / "scenarios.csv")]
    files.append(atomic_write_text(out / "summary.json", json.dumps(json_safe(summary(result)), indent=2) + "\n"))
    if plots:
        files += write_plots(result, out)
    return files


def format_summary(summ: Mapping[str, Any], metrics: tuple[str, ...] = ("mse_task", "mse_desired", "peak_voltage", "rms_voltage", "peak_force", "energy")) -> str:
    """A plain-text table per controller of the summary's statistics."""
    lines = []
    head = f"  {'metric':<14}" + "".join(f"{h:>12}" for h in ("mean", "std", "p5", "p50", "p95", "max"))
    for kind, s in summ["controllers"].items():
        infeasible = f", {s['infeasible']} infeasible ({100 * s['fraction_infeasible']:.1f}%)" if s.get("infeasible") else ""
        lines.append(f"{kind}: {s['scenarios']} scenarios, {s['diverged']} diverged ({100 * s['fraction_diverged']:.1f}%){infeasible}, excluded from the statistics")
        lines.append(head)
        for name in metrics:
            st = s["metrics"].get(name)
            if st is None:
                lines.append(f"  {name:<14}" + f"{'-':>12}" * 6)
            else:
                lines.append(f"  {name:<14}" + "".join(f"{st[k]:>12.4g}" for k in ("mean", "std", "p5", "p50", "p95", "max")))
    return "\n".join(lines)
