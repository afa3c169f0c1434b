"""Probe: the tuning loss's forward and value-and-gradient programs with inline and rolled stages
(simulation.stages), under the thunk runtime and under whole-loop kernels: Python tracing and
lowering, XLA compilation, and the median of 5 calls, each setting in a fresh process, in turn:

    FATJAX_CACHE_DIR=off python docs/probes/rolled_stages.py configs/tune_proposed.toml [ROUNDS] [--forward] [KEY=VALUE ...]

--forward times the forward only; KEY=VALUE are config overrides (tune.train_samples=80: a CMA-ES
generation's batch). One process: `python docs/probes/rolled_stages.py CONFIG --one STAGES [--forward]
[KEY=VALUE ...]` (the process's XLA_FLAGS decide the code generation). Every program is the config's own (its training set at its initial gains, the
paper gains' voltage limits); inline's forward is the fast formulation (what `rollout` computes values with in
either layout), rolled's the straightforward one (rollout_reference), timed for the comparison.
"""

import os
import statistics
import subprocess
import sys
import time


def one(config: str, stages: str, forward_only: bool, overrides: list[str]) -> None:
    import dataclasses

    import jax

    from fatjax.util.xla import codegen_summary, use_cpu_defaults

    use_cpu_defaults()
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import tuning.objective as objective
    from fatjax.config.load import build, load_config
    from fatjax.studies.sweep import sample
    from tuning.spec import parse_tune

    if stages == "rolled":  # the straightforward formulation's forward, rolled (rollout's values stay the fast one's)
        from fatjax.sim.rollout import rollout_reference

        objective.rollout_for = lambda theta, spec: rollout_reference
    cfg = load_config(config, overrides)
    spec = parse_tune(cfg)
    params, static = build(cfg, save_every=0)
    static = dataclasses.replace(static, stages=stages)
    train = {k: jnp.asarray(v) for k, v in sample(spec.dists, spec.train_samples, spec.seed).items()}
    theta = objective.initial_theta(params, spec)
    batch_loss = objective.make_batch_loss(static, spec)
    ones = jnp.ones(spec.train_samples)
    limits = objective.effort_of(jax.jit(batch_loss)(theta, params, train, ones)[1][1], spec)  # the paper gains' own

    def loss(th, *a):
        return batch_loss(th, *a)[0]

    out = [codegen_summary(), stages]
    programs = [("forward", jax.jit(loss))] + ([] if forward_only else [("value_and_grad", jax.jit(jax.value_and_grad(loss)))])
    for name, fn in programs:
        t0 = time.perf_counter()
        lowered = fn.trace(theta, params, train, limits).lower()
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        calls = []
        for _ in range(5):
            a = time.perf_counter()
            value = jax.block_until_ready(compiled(theta, params, train, limits))
            calls.append(time.perf_counter() - a)
        v = value[0] if isinstance(value, tuple) else value
        out.append(f"{name} {t1 - t0:.2f} {t2 - t1:.2f} {statistics.median(calls):.4f} {float(v):.12e}")
    print("|".join(out), flush=True)


def main(config: str, rounds: int, extra: list[str]) -> None:
    from fatjax.util.xla import FLAG, LOOP_FLAG

    settings = [(codegen, stages) for codegen in ("thunk", "whole") for stages in ("inline", "rolled")]
    rows: dict[tuple[str, str], list[list[float]]] = {s: [] for s in settings}
    for r in range(rounds):
        for codegen, stages in settings if r % 2 == 0 else settings[::-1]:
            env = {**os.environ, "XLA_FLAGS": FLAG if codegen == "thunk" else f"{FLAG} {LOOP_FLAG}", "FATJAX_CACHE_DIR": "off"}
            res = subprocess.run([sys.executable, __file__, config, "--one", stages, *extra], env=env, capture_output=True, text=True, check=True)
            line = [x for x in res.stdout.splitlines() if "|" in x][-1]
            parts = line.split("|")
            nums = [float(x) for p in parts[2:] for x in p.split()[1:4]]
            rows[(codegen, stages)].append(nums)
            print(f"  round {r + 1}: {codegen:5s} {stages:6s} " + "  ".join(p for p in parts[2:]), flush=True)
    print("\nmedians over the rounds (s): forward trace+lower, compile, call | value_and_grad trace+lower, compile, call")
    for key, runs in rows.items():
        med = [statistics.median(col) for col in zip(*runs, strict=True)]
        tail = ("  | " + " ".join(f"{x:7.3f}" for x in med[3:])) if len(med) > 3 else ""
        print(f"  {key[0]:5s} {key[1]:6s}  " + " ".join(f"{x:7.3f}" for x in med[:3]) + tail)


if __name__ == "__main__":
    args = sys.argv[1:]
    fwd = "--forward" in args
    if "--one" in args:
        i = args.index("--one")
        stages = args[i + 1]
        rest = [a for a in args[1:i] + args[i + 2 :] if a != "--forward"]
        one(args[0], stages, fwd, rest)
    else:
        rounds = int(args[1]) if len(args) > 1 and args[1].isdigit() else 2
        rest = [a for a in args[1:] if not a.isdigit()]
        main(args[0], rounds, rest)
