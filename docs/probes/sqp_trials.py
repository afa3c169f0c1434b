# Diagnostic probe behind docs/tuning.md ("Why sqp crawls on the standard controller"); run from the repository root:
#     python docs/probes/sqp_trials.py configs/tune_standard.toml out/race_s90_s12 45 30 [KEY=VALUE ...]
# (RACE: a `fatjax-tune race ... --methods ...,cmaes --out RACE` folder; STEP: an iteration of its cmaes history;
# N: sqp iterations; KEY=VALUE: config overrides, e.g. 'tune.sqp.hessian="bfgs"')
"""sqp (the config's [tune.sqp], explore = 0) from CMA-ES's point at iteration STEP: each iteration's loss and
radius, and each trial's smooth part and largest voltage limit c as measured against the model's prediction
(the smooth part's quadratic, c's linearisation), so that what rejects a trial is visible."""

import json
import sys
import time

import numpy as np

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults(whole_loops=True)  # as `fatjax-tune race` compiles

from fatjax.config.load import load_config  # noqa: E402
from tuning.methods import Box, Sqp, _limit_rows  # noqa: E402
from tuning.objective import initial_theta  # noqa: E402
from tuning.train import objective_of, setup  # noqa: E402

cfg_path, race_dir, step, iterations = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
pb = setup(load_config(cfg_path, ["tune.sqp.explore=0", *sys.argv[5:]]))
obj = objective_of(pb)
theta0 = initial_theta(pb.params, pb.spec)
box = Box(dict(pb.spec.bounds), theta0)
row = json.load(open(f"{race_dir}/race.json"))["results"]["cmaes"]["history"][step]
theta_a = {k: np.log(np.asarray([row[f"{k}[{i}]"] for i in range(np.size(theta0[k]))] if f"{k}[0]" in row else row[k], dtype=float))
           for k in theta0}
method = Sqp(pb.spec, obj, pb.spec.seed, box)
state = method.init(theta_a)
measure = method._cost_limits


def spy(z: np.ndarray) -> tuple[float, np.ndarray | None]:
    """The trial's loss and limits, and beside them what the model predicted at that step."""
    f, c = measure(z)
    d, u, jac, h = z - state["z"], state["u"], state["jac"], state["h"]
    b = len(c)
    smooth = f - method.weight / b * float(np.sum(np.maximum(c, 0.0) ** 2))
    _, rows = _limit_rows(len(u), obj.n)
    c_model = float((u[rows] + jac[rows] @ d).max())
    trials.append(float(c.max()))
    print(f"   trial |d| {np.abs(d).max():.2e}: smooth change {smooth - u[0]:+.3e} (model {jac[0] @ d + 0.5 * d @ h @ d:+.3e}); "
          f"largest c {c.max():+.2e} (model {c_model:+.2e}); penalty {f - smooth:.2e}", flush=True)
    return f, c


method._cost_limits = spy
z_a = np.clip(box.from_theta(theta_a), 0, 1)
trials: list[float] = []
rejected = []  # the largest measured c of each rejected trial (z unchanged after it)
t0 = time.perf_counter()
for k in range(iterations):
    before, n_trials = state["z"].copy(), len(trials)
    state, info = method.step(state, k)
    if len(trials) > n_trials and np.array_equal(state["z"], before):
        rejected.append(trials[-1])
    print(f"{k:3d} {time.perf_counter() - t0:6.1f} s  loss {float(state['f']):.5e}  radius {float(state['radius']):.2e}  "
          f"moved {np.abs(state['z'] - z_a).max():.3f} of the box", flush=True)
    if info.done:
        break
print(f"{len(rejected)} rejected trials, {sum(c > 0.0 for c in rejected)} of them with a limit measured above it (largest c > 0)")
