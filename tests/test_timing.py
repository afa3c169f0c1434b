"""fatjax.util.timing: the one timing helper of the benchmarks (wall and CPU seconds, repeats)."""

import time

import jax.numpy as jnp

from fatjax.util.timing import alternated, once, round_ratio, timed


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


def test_alternated_calls_in_turn_rotating_the_first_and_keeps_every_round():
    order = []

    def fn(name, sleep):
        def call():
            order.append(name)
            time.sleep(sleep)
            return name
        return call

    t = alternated({"a": fn("a", 0.002), "b": fn("b", 0.01), "c": fn("c", 0.004)}, rounds=4, warmup=1)
    assert order[:3] == ["a", "b", "c"]  # the warm-up calls, one each
    assert order[3:] == ["a", "b", "c", "b", "c", "a", "c", "a", "b", "a", "b", "c"]  # each round in turn, its first rotated
    for name, sleep in (("a", 0.002), ("b", 0.01), ("c", 0.004)):
        x = t[name]
        assert x["repeats"] == 4 and len(x["walls"]) == len(x["cpus"]) == 4 and x["value"] == name
        assert min(x["walls"]) >= sleep and x["best_wall_s"] == min(x["walls"])
        assert x["first_call_s"] >= sleep  # the first warm-up call, timed (a compilation, in the bench)
    assert alternated({"a": fn("a", 0.0)}, rounds=1, warmup=0)["a"]["first_call_s"] is None
    rr = round_ratio(t["b"], t["a"])
    assert rr["rounds"] == 4 and rr["low"] <= rr["median"] <= rr["high"] and rr["median"] > 1.0


def test_round_ratio_is_the_median_of_the_rounds_not_of_the_medians():
    # A slow spell in rounds 3-4 hits both programs: the rounds' ratios stay 2, the medians' ratio is 3.
    num = {"walls": [2.0, 2.0, 2.0, 20.0, 20.0], "cpus": [1.0, 1.0, 1.0, 1.0, 1.0]}
    den = {"walls": [1.0, 1.0, 1.0, 10.0, 10.0], "cpus": [1.0, 2.0, 2.0, 2.0, 2.0]}
    assert round_ratio(num, den) == {"median": 2.0, "low": 2.0, "high": 2.0, "rounds": 5}
    assert round_ratio(num, den, "cpus", scale=4.0) == {"median": 2.0, "low": 2.0, "high": 4.0, "rounds": 5}
    assert round_ratio(num, {"walls": [1.0, 2.0]}) is None  # other rounds: no ratio round by round
    assert round_ratio({"wall_s": 1.0}, den) is None  # a row timed on its own (an older bench.json)
