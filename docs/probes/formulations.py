"""Probe: does the fast formulation pay for itself? The bench's case (the paper's circle with the 4 kg
payload, proposed controller, the default grid) by each formulation, in several fresh processes.

    python docs/probes/formulations.py [N] [B] [inline|rolled]

Runs N (default 6) subprocesses; each times `rollout` (values from the fast formulation) and
`rollout_reference` (the straightforward one), one rollout (B = 1, the default) or a jitted vmap over B
payload masses 0..4 kg, the straightforward formulation's stages inline (the default) or rolled (as
fatjax-tune's training differentiates it under whole-loop kernels), no compilation cache: since 2026-12-24 the two called in turn for 9 rounds after
a warm-up (fatjax.util.timing.alternated; before, 9 calls of one and then 9 of the other), the round's
first alternated between processes. Prints each process's medians (wall and CPU ms) and the median of
its rounds' ratios straightforward / fast, then the median over the processes. `fatjax bench` keeps the
fast formulation while its one-rollout ratio is at least 2 (docs/performance.md).
"""

import os
import statistics
import subprocess
import sys

CODE = """
import sys
import jax
import jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from fatjax.util.xla import use_cpu_defaults
use_cpu_defaults()
from fatjax.runs.batch import replace
from fatjax.studies.bench import _problem
from fatjax.sim.rollout import rollout, rollout_reference
from fatjax.util.timing import alternated, round_ratio
import dataclasses
params, static = _problem()
static = dataclasses.replace(static, stages=sys.argv[3])  # the straightforward formulation's stage layout
b = int(sys.argv[2])
if b == 1:
    fns = {"fast": lambda: rollout(params, static).metrics, "straightforward": lambda: rollout_reference(params, static).metrics}
else:
    m = jnp.linspace(0.0, 4.0, b)
    def batched(run):
        f = jax.jit(jax.vmap(lambda x: run(replace(params, {"payload.mass": x}), static).metrics.mse_task))
        return lambda: f(m)
    fns = {"fast": batched(rollout), "straightforward": batched(rollout_reference)}
if sys.argv[1] == "1":
    fns = dict(reversed(list(fns.items())))
res = alternated(fns, 9)
f, s = res["fast"], res["straightforward"]
print("ROW", f["wall_s"], f["cpu_s"], s["wall_s"], s["cpu_s"], round_ratio(s, f)["median"], round_ratio(s, f, "cpus")["median"])
"""


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 6
    b = int(sys.argv[2]) if len(sys.argv) > 2 else 1
    stages = sys.argv[3] if len(sys.argv) > 3 else "inline"
    env = dict(os.environ, FATJAX_CACHE_DIR="off")
    ratios = []
    for i in range(n):
        out = subprocess.run([sys.executable, "-c", CODE, str(i % 2), str(b), stages], capture_output=True, text=True, check=True, env=env).stdout
        fw, fc, sw, sc, rw, rc = (float(x) for x in next(line for line in out.splitlines() if line.startswith("ROW")).split()[1:])
        ratios.append(rw)
        first = "fast first in the odd rounds" if i % 2 == 0 else "straightforward first in the odd rounds"
        print(f"process {i + 1} ({first}, B = {b}, straightforward stages {stages}): fast {1e3 * fw:.1f} ms (cpu {1e3 * fc:.1f}), straightforward {1e3 * sw:.1f} ms "
              f"(cpu {1e3 * sc:.1f}); straightforward / fast, the median of 9 rounds: {rw:.2f}x wall, {rc:.2f}x cpu", flush=True)
    print(f"median ratio {statistics.median(ratios):.2f}x wall (range {min(ratios):.2f}-{max(ratios):.2f}) over {n} processes")


if __name__ == "__main__":
    main()
