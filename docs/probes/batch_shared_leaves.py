"""Probe: a B-scenario batch by how its Params are batched, each way in fresh processes, alternated.

    python docs/probes/batch_shared_leaves.py [ROUNDS] [B] [WAY,WAY,...] [full]

The bench's case cut to 0.3 s (payload window 0.1-0.2 s, 744 steps, as docs/probes/batch_profile.py),
over B payload masses 0..4 kg (default 1024), ROUNDS alternations (default 2) of the ways below (default all;
`full`: the bench's whole 2 s case, 2971 steps, instead of the cut):
- stacked: every leaf batched, jax.vmap over the stacked Params (the bench's "every parameter batched" rows);
- mass: only payload.mass batched, fatjax.replace inside the vmapped function (fatjax.simulate_batch's way);
- time-shared: stacked, but trajectory.* and the basis period passed unbatched (in_axes None);
- share_equal: stacked, through fatjax.share_equal (every leaf equal across the batch unbatched);
- stacked-einsum: stacked, with the weights' projections under a batched basis one einsum (a batched matrix
  product, the code before 2026-12-24) instead of fatjax.sim.scalar's K multiply-adds.
Prints the median of 3 calls per scenario-step (wall and CPU, us), and the largest relative difference of
mse_task from the stacked way's in its latest round (the shipped code; the ways must agree to rounding).
"""

import os
import subprocess
import sys
import tempfile

import numpy as np

WAYS = ("stacked", "mass", "time-shared", "share_equal", "stacked-einsum")
CODE = r'''
import sys
import numpy as np
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from fatjax.util.xla import use_cpu_defaults
use_cpu_defaults()
from fatjax.runs.batch import replace, share_equal
from fatjax.sim.rollout import rollout
from fatjax.studies.bench import _payload_batch, _problem
from fatjax.util.timing import timed
way, b = sys.argv[1], int(sys.argv[2])
params, static = _problem({} if sys.argv[4] == "full" else {"simulation.duration": 0.3, "payload.t_on": 0.1, "payload.t_off": 0.2})
stacked = _payload_batch(params, b)
f = lambda p: rollout(p, static).metrics.mse_task
if way == "stacked-einsum":
    import fatjax.sim.scalar as sc

    @sc._project_dispatch.def_vmap
    def _einsum(axis_size, in_batched, w, z):
        spec = {(True, False): "brk,mk->brm", (True, True): "brk,bmk->brm", (False, True): "rk,bmk->brm"}[tuple(in_batched)]
        return jnp.einsum(spec, w, z, precision=jax.lax.Precision.HIGHEST), True
if way == "mass":
    fn, x = jax.jit(jax.vmap(lambda m: f(replace(params, {"payload.mass": m})))), jnp.linspace(0.0, 4.0, b)
elif way in ("stacked", "stacked-einsum"):
    fn, x = jax.jit(jax.vmap(f)), stacked
elif way == "time-shared":
    axes = jax.tree_util.tree_map(lambda _: 0, params)
    axes = axes._replace(trajectory=jax.tree_util.tree_map(lambda _: None, params.trajectory),
                         controller=axes.controller._replace(gains=axes.controller.gains._replace(basis_period=None)))
    x = stacked._replace(trajectory=params.trajectory, controller=stacked.controller._replace(
        gains=stacked.controller.gains._replace(basis_period=params.controller.gains.basis_period)))
    fn = jax.jit(jax.vmap(f, in_axes=(axes,)))
else:
    x, axes = share_equal(stacked)
    fn = jax.jit(jax.vmap(f, in_axes=(axes,)))
t = timed(lambda: fn(x), 3)
per = 1e6 / (b * static.n_steps)
np.save(sys.argv[3], np.asarray(t["value"]))
print("ROW", t["wall_s"] * per, t["cpu_s"] * per)
'''


def main() -> None:
    rounds = int(sys.argv[1]) if len(sys.argv) > 1 else 2
    b = sys.argv[2] if len(sys.argv) > 2 else "1024"
    ways = sys.argv[3].split(",") if len(sys.argv) > 3 else WAYS
    case = sys.argv[4] if len(sys.argv) > 4 else "cut"
    print(f"B = {b}, {'the whole case' if case == 'full' else '744 steps'}; per scenario-step, median of 3 calls: wall us (CPU us), max relative difference from stacked")
    tmp = tempfile.mkdtemp()
    for r in range(rounds):
        for way in ways:
            path = os.path.join(tmp, f"{way}.npy")
            out = subprocess.run([sys.executable, "-c", CODE, way, b, path, case], capture_output=True, text=True, check=True).stdout
            wall, cpu = (float(v) for v in out.split("ROW")[1].split())
            ref = os.path.join(tmp, "stacked.npy")
            dev = "n/a (no stacked run yet)"
            if os.path.exists(ref):
                x, y = np.load(path), np.load(ref)
                dev = f"{float(np.max(np.abs(x - y) / np.abs(y))):.1e}"
            print(f"round {r + 1}  {way:16s} {wall:7.3f} ({cpu:.3f})   {dev}", flush=True)


if __name__ == "__main__":
    main()
