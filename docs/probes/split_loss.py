"""Probe: the training's loss as one value-and-gradient program against tuning.train.SplitLoss (the forward
by jax.vjp, which is also the evaluator, then the backward), and the evaluator the training had before
(jit of the batch loss), under fatjax-tune's training setting (whole-loop kernels, rolled stages, reverse
mode), each in a fresh process, ROUNDS rounds in alternating order (medians, s):

    FATJAX_CACHE_DIR=off python docs/probes/split_loss.py configs/tune_proposed.toml [ROUNDS]

The programs are the config's own: its training set at its initial gains, on placeholder voltage limits (1 V,
as setup compiles them: the limits are data, so the loss value printed is not the job's).
"""

import os
import statistics
import subprocess
import sys
import time

SETTINGS = ("joint", "split", "evaluator")


def one(config: str, what: str) -> None:
    import dataclasses

    from fatjax.util.xla import use_cpu_defaults

    use_cpu_defaults(whole_loops=True)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import tuning.train as tt
    from fatjax.config.load import build, load_config
    from fatjax.studies.sweep import sample
    from tuning.objective import initial_theta, make_batch_loss
    from tuning.spec import parse_tune

    cfg = load_config(config)
    spec = dataclasses.replace(parse_tune(cfg), mode="reverse")
    params, static = build(cfg, save_every=0)
    static = dataclasses.replace(static, stages="rolled")
    train = {k: jnp.asarray(v) for k, v in sample(spec.dists, spec.train_samples, spec.seed).items()}
    theta = initial_theta(params, spec)
    limits = jnp.ones(spec.train_samples)  # placeholder limits, as setup's: data, so the programs are the run's own
    args = (theta, params, train, limits)

    def timed(fn, *a):
        calls = []
        for _ in range(5):
            t = time.perf_counter()
            out = jax.block_until_ready(fn(*a))
            calls.append(time.perf_counter() - t)
        return statistics.median(calls), out

    batch_loss = make_batch_loss(static, spec)
    if what == "joint":
        t0 = time.perf_counter()
        lowered = jax.jit(jax.value_and_grad(lambda th, *a: batch_loss(th, *a)[0])).trace(*args).lower()
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        call, (value, _) = timed(compiled, *args)
        print(f"RESULT joint {t1 - t0:.3f} {t2 - t1:.3f} {call:.4f} {float(value):.12e}")
    elif what == "split":
        split = tt.split_loss(static, spec)
        t0 = time.perf_counter()
        traced = split.forward.trace(*args)
        f_low = traced.lower()
        t1 = time.perf_counter()
        b_low = split.backward.trace(traced.out_info[1], traced.out_info[0]).lower()
        t2 = time.perf_counter()
        f_c = f_low.compile()
        t3 = time.perf_counter()
        b_c = b_low.compile()
        t4 = time.perf_counter()
        f_call, (value, pullback, _) = timed(f_c, *args)
        b_call, _ = timed(b_c, pullback, value)
        size = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(pullback)) / 1e6
        print(f"RESULT split {t1 - t0:.3f} {t3 - t2:.3f} {f_call:.4f} {t2 - t1:.3f} {t4 - t3:.3f} {b_call:.4f} {size:.1f} {float(value):.12e}")
    else:
        t0 = time.perf_counter()
        lowered = jax.jit(batch_loss).trace(*args).lower()
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        call, (value, _) = timed(compiled, *args)
        print(f"RESULT evaluator {t1 - t0:.3f} {t2 - t1:.3f} {call:.4f} {float(value):.12e}")


def main(config: str, rounds: int) -> None:
    rows: dict[str, list[list[float]]] = {s: [] for s in SETTINGS}
    for r in range(rounds):
        for what in SETTINGS if r % 2 == 0 else SETTINGS[::-1]:
            env = {**os.environ, "FATJAX_CACHE_DIR": "off"}
            res = subprocess.run([sys.executable, __file__, config, "--one", what], env=env, capture_output=True, text=True, check=True)
            line = [x for x in res.stdout.splitlines() if x.startswith("RESULT")][-1].split()
            rows[what].append([float(x) for x in line[2:-1]])
            print(f"  round {r + 1}: {' '.join(line[1:])}", flush=True)
    med = {k: [statistics.median(c) for c in zip(*v, strict=True)] for k, v in rows.items()}
    j, s, e = med["joint"], med["split"], med["evaluator"]
    print(f"\nmedians of {rounds} rounds (s; the same loss value in every program, printed per round above):")
    print(f"  value_and_grad, one program:  trace + lower {j[0]:.2f}, compile {j[1]:.2f}, call {j[2]:.4f}")
    print(f"  SplitLoss forward (vjp):      trace + lower {s[0]:.2f}, compile {s[1]:.2f}, call {s[2]:.4f}")
    print(f"  SplitLoss backward:           trace + lower {s[3]:.2f}, compile {s[4]:.2f}, call {s[5]:.4f}  (its residuals {s[6]:.1f} MB)")
    print(f"  the evaluator before (jit):   trace + lower {e[0]:.2f}, compile {e[1]:.2f}, call {e[2]:.4f}")


if __name__ == "__main__":
    a = sys.argv[1:]
    if "--one" in a:
        one(a[0], a[a.index("--one") + 1])
    else:
        main(a[0], int(a[1]) if len(a) > 1 else 3)
