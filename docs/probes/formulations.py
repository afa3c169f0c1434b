"""Probe: does the fast formulation pay for itself? One rollout of the bench's case by each formulation,
timed in the same fresh process, in several processes.

    python docs/probes/formulations.py [N]

Runs N (default 6) subprocesses; each times `rollout` (values from the fast formulation) and
`rollout_reference` (the straightforward one) on the bench's case (the paper's circle with the 4 kg payload,
proposed controller, the default grid), medians of 9 calls after a warm-up, no compilation cache, the order
alternated between processes, and prints each process's medians (wall and CPU ms) and the ratio
straightforward / fast, then the median ratio. `fatjax bench` keeps the fast formulation while that ratio
is at least 2 (docs/performance.md).
"""

import os
import statistics
import subprocess
import sys

CODE = """
import sys
import jax
jax.config.update("jax_enable_x64", True)
from fatjax.util.xla import use_cpu_defaults
use_cpu_defaults()
from fatjax.studies.bench import _problem
from fatjax.sim.rollout import rollout, rollout_reference
from fatjax.util.timing import timed
params, static = _problem()
order = [("fast", rollout), ("straightforward", rollout_reference)]
res = {name: timed(lambda f=f: f(params, static).metrics, 9) for name, f in (order if sys.argv[1] == "0" else order[::-1])}
f, s = res["fast"], res["straightforward"]
print("ROW", f["wall_s"], f["cpu_s"], s["wall_s"], s["cpu_s"])
"""


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 6
    env = dict(os.environ, FATJAX_CACHE_DIR="off")
    ratios = []
    for i in range(n):
        out = subprocess.run([sys.executable, "-c", CODE, str(i % 2)], capture_output=True, text=True, check=True, env=env).stdout
        fw, fc, sw, sc = (float(x) for x in next(line for line in out.splitlines() if line.startswith("ROW")).split()[1:])
        ratios.append(sw / fw)
        first = "fast first" if i % 2 == 0 else "straightforward first"
        print(f"process {i + 1} ({first}): fast {1e3 * fw:.1f} ms (cpu {1e3 * fc:.1f}), straightforward {1e3 * sw:.1f} ms "
              f"(cpu {1e3 * sc:.1f}); straightforward / fast {sw / fw:.2f}x wall, {sc / fc:.2f}x cpu", flush=True)
    print(f"median ratio {statistics.median(ratios):.2f}x wall (range {min(ratios):.2f}-{max(ratios):.2f}) over {n} processes")


if __name__ == "__main__":
    main()
