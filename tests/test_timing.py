"""fatjax.util.timing: the one timing helper of the benchmarks (wall and CPU seconds, repeats)."""

import time

import jax.numpy as jnp

from fatjax.util.timing import once, timed


def test_once_waits_and_measures_wall_and_cpu():
    wall, cpu, value = once(lambda: (time.sleep(0.05), jnp.ones(3) * 2)[1])
    assert wall >= 0.05  # the sleep is inside the timed call
    assert cpu < wall  # sleeping costs no CPU time
    assert float(value.sum()) == 6.0


def test_timed_warmup_repeats_and_statistics():
    calls = []

    def fn():
        calls.append(None)
        time.sleep(0.01 * len(calls))  # later calls are slower: the statistics must tell them apart
        return len(calls)

    t = timed(fn, repeats=3, warmup=2)
    assert len(calls) == 5 and t["value"] == 5 and t["repeats"] == 3
    assert 0.03 <= t["best_wall_s"] < t["wall_s"]  # the fastest repeat is the first timed one (third call)
    assert t["wall_s"] >= 0.04  # median of the three timed calls (0.03, 0.04, 0.05 s of sleep)
    assert t["best_cpu_s"] <= t["best_wall_s"] + 0.01
