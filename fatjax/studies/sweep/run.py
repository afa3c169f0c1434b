"""Running a sweep: every sampled scenario for every controller, batched (run_sweep), its memory and
work budget checked first (check_sweep_memory), and the batched throughput (measure_throughput)."""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from fatjax.config.load import Config, ConfigError, time_grid
from fatjax.controllers.registry import REGISTRY as KINDS
from fatjax.runs.batch import chunk_size, infeasible_scenarios, simulate_batch
from fatjax.studies.sweep.distributions import check_shapes, sample
from fatjax.studies.sweep.spec import SweepSpec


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
    for kind, ck in controller_configs(cfg, spec):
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


def controller_configs(cfg: Config, spec: SweepSpec) -> Iterator[tuple[str, Config]]:
    """(kind, the config run under that controller) for each of the sweep's controllers."""
    for kind in spec.controllers:
        yield kind, (cfg if cfg["controller"]["kind"] == kind else cfg.with_values({"controller.kind": kind}))


def _values_per_scenario(cfg: Config, spec: SweepSpec) -> int:
    """How many numbers a scenario's draws hold (a vector key counts its entries)."""
    return sum(int(np.prod(np.shape(cfg.get(k)) or (1,))) for k in spec.dists)


def check_sweep_memory(cfg: Config, spec: SweepSpec, chunk: int) -> None:
    """ConfigError naming sweep.samples / sweep.chunk when the sweep will not fit in memory (fatjax.runs.memory)."""
    from fatjax.runs.memory import check_batch, check_run

    per = _values_per_scenario(cfg, spec)
    for _, ck in controller_configs(cfg, spec):
        check_run(ck, spec.samples, 1, "sweep.samples (--samples)")  # the work budget
        check_batch(ck, spec.samples, chunk, per, len(spec.controllers), keys=("sweep.samples (--samples)", "sweep.chunk (--chunk)"))


def check_throughput(cfg: Config, spec: SweepSpec, sizes: list[int], repeats: int) -> None:
    """ConfigError naming --throughput when its batches (each run 1 + repeats times, one chunk each) exceed
    the work budget or memory (fatjax.runs.memory), before anything is sampled or compiled."""
    from fatjax.runs.memory import check_batch, check_run

    per = _values_per_scenario(cfg, spec)
    for _, ck in controller_configs(cfg, spec):
        check_run(ck, sum(sizes), 1 + repeats, "--throughput (with --repeats)")
        check_batch(ck, max(sizes), max(sizes), per, 1, keys=("--throughput", "--throughput"))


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
    for kind, ck in controller_configs(cfg, spec):
        steps = time_grid(ck).n_steps  # the controllers' graded grids differ (their dt_max defaults do)
        for b in sizes:
            vals = {k: v[:b] for k, v in keys_for(kind, values).items()}
            first = once(lambda ck=ck, vals=vals, b=b: simulate_batch(ck, vals, b))[0]
            t = timed(lambda ck=ck, vals=vals, b=b: simulate_batch(ck, vals, b), repeats, warmup=0)
            best, cpu = t["best_wall_s"], t["best_cpu_s"]
            yield {"controller": kind, "B": b, "steps": steps, "first_s": first, "run_s": best, "cpu_s": cpu, "steps_per_s": b * steps / best}
