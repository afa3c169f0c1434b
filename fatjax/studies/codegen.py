"""XLA:CPU's two code generators on the rollout, side by side: compile time, one rollout, a batch.

    python -m fatjax.studies.codegen configs/circle_payload.toml --batch 256 --repeats 5

Each setting (XLA's default fusion emitters, and `--xla_cpu_use_fusion_emitters=false`, which the
command lines use: fatjax.util.xla) runs in a fresh subprocess (XLA reads its flags once per
process), alternating, `--rounds` times; the table prints the median over rounds of each
subprocess's medians, wall and CPU seconds, and the metrics' largest relative difference.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from collections.abc import Sequence

from fatjax.util.xla import FLAG

SETTINGS = {"fusion emitters (XLA default)": "", "loop emitters (fatjax CLI)": FLAG}


def _measure(path: str, batch: int, repeats: int) -> dict:
    """In this process: compile + time one rollout and a payload-mass batch of `batch` scenarios."""
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from fatjax.config.load import build, load_config
    from fatjax.runs.batch import replace
    from fatjax.sim.rollout import rollout
    from fatjax.util.timing import once, timed

    params, static = build(load_config(path))
    one = jax.jit(lambda p: rollout(p, static).metrics)
    masses = jnp.linspace(0.0, 4.0, batch)
    many = jax.jit(jax.vmap(lambda m: rollout(replace(params, {"payload.mass": m}), static).metrics))
    c1_wall, c1_cpu, m1 = once(lambda: one(params))
    r1 = timed(lambda: one(params), repeats, warmup=0)
    cb_wall, cb_cpu, _ = once(lambda: many(masses))
    rb = timed(lambda: many(masses), max(1, repeats // 2), warmup=0)
    return {
        "first_call_wall_s": c1_wall, "first_call_cpu_s": c1_cpu, "rollout_wall_s": r1["wall_s"], "rollout_cpu_s": r1["cpu_s"],
        "batch_first_call_cpu_s": cb_cpu, "batch_wall_s": rb["wall_s"], "batch_cpu_s": rb["cpu_s"],
        "us_per_scenario_step": 1e6 * rb["wall_s"] / (batch * static.n_steps), "n_steps": static.n_steps,
        "metrics": {k: float(v) for k, v in m1._asdict().items() if jnp.ndim(v) == 0},
    }


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fatjax.studies.codegen", description=__doc__.splitlines()[0])
    p.add_argument("config")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.batch < 1 or a.repeats < 1 or a.rounds < 1:
        p.error("--batch, --repeats and --rounds must be >= 1")
    if a.worker:
        print(json.dumps(_measure(a.config, a.batch, a.repeats)))
        return 0
    runs: dict[str, list[dict]] = {name: [] for name in SETTINGS}
    for r in range(a.rounds):
        for name, flag in (SETTINGS.items() if r % 2 == 0 else reversed(SETTINGS.items())):
            env = {**os.environ, "XLA_FLAGS": flag, "FATJAX_XLA_DEFAULTS": "off"}
            cmd = [sys.executable, "-m", "fatjax.studies.codegen", a.config, "--worker",
                   "--batch", str(a.batch), "--repeats", str(a.repeats)]
            out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            runs[name].append(json.loads(out.stdout.strip().splitlines()[-1]))
            print(f"round {r + 1}/{a.rounds}: {name} done", file=sys.stderr, flush=True)
    keys = [("first_call_cpu_s", "first call (compile) CPU s", 1), ("rollout_wall_s", "one rollout wall ms", 1e3),
            ("rollout_cpu_s", "one rollout CPU ms", 1e3), ("batch_first_call_cpu_s", f"B={a.batch} first call CPU s", 1),
            ("batch_wall_s", f"B={a.batch} run wall s", 1), ("us_per_scenario_step", "us per scenario-step", 1)]
    names = list(SETTINGS)
    print(f"{a.config}: {runs[names[0]][0]['n_steps']} steps, medians of {a.rounds} rounds (each a median of {a.repeats})")
    print(f"| measure | {' | '.join(names)} | ratio |")
    print("|---|" + "---|" * (len(names) + 1))
    for key, label, scale in keys:
        med = [statistics.median(r[key] for r in runs[n]) * scale for n in names]
        print(f"| {label} | " + " | ".join(f"{v:.4g}" for v in med) + f" | {med[1] / med[0]:.2f} |")
    m0, m1 = runs[names[0]][0]["metrics"], runs[names[1]][0]["metrics"]
    diff = max(abs(m1[k] - m0[k]) / max(abs(m0[k]), 1e-300) for k in m0 if m0[k] == m0[k] and abs(m0[k]) != float("inf"))
    print(f"largest relative difference of a metric: {diff:.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
