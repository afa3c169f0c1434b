"""One way to time a call: wall and process-CPU seconds, JAX results waited for.

The benchmarks (fatjax.studies.bench, scaling, the sweep's throughput, tuning's race) run on
machines shared with other jobs, so each timing reports the process CPU time beside the wall
time and the median (or the fastest) of repeats. JAX dispatches asynchronously: the clock
stops only after jax.block_until_ready on the result (numpy and Python leaves pass through).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any


def once(fn: Callable[[], Any]) -> tuple[float, float, Any]:
    """(wall s, process CPU s, value) of one call of fn(), its result waited for."""
    import jax

    c0, t0 = time.process_time(), time.perf_counter()
    value = jax.block_until_ready(fn())
    return time.perf_counter() - t0, time.process_time() - c0, value


def timed(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> dict[str, Any]:
    """fn() run `warmup` times untimed (compilation), then `repeats` (>= 1) times timed.

    Returns {"wall_s", "cpu_s": medians over the repeats; "best_wall_s" and "best_cpu_s": the
    fastest repeat's wall time and that repeat's CPU time; "repeats"; "value": the last result}.
    """
    import jax

    value = None
    for _ in range(warmup):
        value = jax.block_until_ready(fn())
    runs = []
    for _ in range(max(repeats, 1)):
        wall, cpu, value = once(fn)
        runs.append((wall, cpu))
    best = min(runs)
    return {
        "wall_s": statistics.median(w for w, _ in runs),
        "cpu_s": statistics.median(c for _, c in runs),
        "best_wall_s": best[0],
        "best_cpu_s": best[1],
        "repeats": repeats,
        "value": value,
    }


def alternated(fns: dict[Any, Callable[[], Any]], rounds: int, warmup: int = 1) -> dict[Any, dict[str, Any]]:
    """Each fn() of `fns` timed once a round for `rounds` (>= 1) rounds, in turn, after `warmup`
    untimed calls each.

    A ratio of two programs' medians timed one after the other is the ratio of two spells of a
    shared machine, whose speed can change by 2x within a minute; called in turn, a change falls
    on every program alike, and the ratio of each round's two times (`round_ratio`) cancels it.
    The round's first program rotates, so none always runs first.

    Returns, per name, `timed`'s dict plus "walls" and "cpus": each round's wall and process-CPU
    seconds, in round order (the same rounds for every name), and "first_call_s": the wall seconds
    of its first warm-up call (compilation included; None without a warm-up).
    """
    names = list(fns)
    value, first = {}, {}
    for name in names:
        for i in range(warmup):
            wall, _, value[name] = once(fns[name])
            if i == 0:
                first[name] = wall
    runs: dict[str, list[tuple[float, float]]] = {name: [] for name in names}
    for i in range(max(rounds, 1)):
        for name in names[i % len(names):] + names[: i % len(names)]:
            wall, cpu, value[name] = once(fns[name])
            runs[name].append((wall, cpu))
    out = {}
    for name in names:
        walls, cpus = [w for w, _ in runs[name]], [c for _, c in runs[name]]
        best = min(runs[name])
        out[name] = {"wall_s": statistics.median(walls), "cpu_s": statistics.median(cpus), "best_wall_s": best[0],
                     "best_cpu_s": best[1], "repeats": len(walls), "walls": walls, "cpus": cpus, "value": value.get(name),
                     "first_call_s": first.get(name)}
    return out


def round_ratio(num: dict[str, Any], den: dict[str, Any], key: str = "walls", scale: float = 1.0) -> dict[str, float] | None:
    """scale * num / den in each round of an `alternated` timing (key "walls" or "cpus"): their
    median, smallest and largest ({"median", "low", "high", "rounds": how many rounds counted, a
    round whose den is not positive left out}); None when the two rows were not timed in the
    same rounds (no such key, or other lengths) or no round counts."""
    a, b = num.get(key), den.get(key)
    if not a or not b or len(a) != len(b):
        return None
    r = [scale * x / y for x, y in zip(a, b, strict=True) if y > 0]
    if not r:
        return None
    return {"median": statistics.median(r), "low": min(r), "high": max(r), "rounds": len(r)}
