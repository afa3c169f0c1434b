"""Probe: the bench's one-rollout time in several fresh processes (the same compiled program each time).

    python docs/probes/rollout_processes.py [N]

Runs N (default 6) subprocesses, each timing fatjax's default rollout of the bench's case (median of 9
calls after a warm-up, no compilation cache) and diffrax Tsit5 rtol 1e-4 on the same vector field (median
of 5), and prints each process's medians and their ratio, then the spread. A process's time is a property
of the process as much as of the program: compare ratios taken in one process.
"""

import statistics
import subprocess
import sys

CODE = """
import jax
jax.config.update("jax_enable_x64", True)
from fatjax.util.xla import use_cpu_defaults
use_cpu_defaults()
from fatjax.studies.bench import _problem
from fatjax.studies.peers import diffrax_solve
from fatjax.sim.rollout import rollout
from fatjax.util.timing import timed
params, static = _problem()
t = timed(lambda: rollout(params, static).metrics, 9)
fn = jax.jit(lambda p: diffrax_solve(p, static, 1e-4, 1e-7, "tsit5"))
d = timed(lambda: fn(params), 5)
print("ROW", t["wall_s"], t["cpu_s"], d["wall_s"], d["cpu_s"])
"""


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 6
    env = {"FATJAX_CACHE_DIR": "off"}
    import os

    env = {**os.environ, **env}
    rows = []
    for i in range(n):
        out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, env=env, check=True).stdout
        fw, fc, dw, dc = (float(x) for x in next(ln for ln in out.splitlines() if ln.startswith("ROW")).split()[1:])
        rows.append((fw, dw))
        print(f"process {i + 1}: fatjax {1e3 * fw:6.1f} ms (cpu {1e3 * fc:6.1f})  diffrax {1e3 * dw:6.1f} ms (cpu {1e3 * dc:6.1f})  "
              f"ratio {dw / fw:4.1f}x", flush=True)
    f = [r[0] * 1e3 for r in rows]
    d = [r[1] * 1e3 for r in rows]
    print(f"fatjax {min(f):.1f}-{max(f):.1f} ms (median {statistics.median(f):.1f}), diffrax {min(d):.1f}-{max(d):.1f} ms "
          f"(median {statistics.median(d):.1f}); ratio {min(b / a for a, b in rows):.1f}-{max(b / a for a, b in rows):.1f}x")


if __name__ == "__main__":
    main()
