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
