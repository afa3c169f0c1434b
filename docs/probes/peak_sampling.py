# Diagnostic probe behind docs/tuning.md ("The voltage wall: why the gradient methods stop short of CMA-ES"); run from the repository root:
#     python docs/probes/peak_sampling.py configs/tune_proposed.toml out/race_p90_s8/race.json lbfgsb sqp cmaes
"""Each named method's tuned gains from a race.json: the first training scenario's peak voltage over its limit
on the config's grid and on a grid of 1 us steps over the first 3.9 ms (where the tuned gains put the peak): the
peak voltage is the largest step-start sample, so it misses a peak that falls between grid points."""

import dataclasses
import json
import sys

import jax.numpy as jnp

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()
from fatjax.config.load import load_config  # noqa: E402
from fatjax.runs.batch import replace  # noqa: E402
from fatjax.sim.grid import TimeGrid  # noqa: E402
from fatjax.sim.rollout import rollout  # noqa: E402
from tuning.objective import initial_theta, with_gains  # noqa: E402
from tuning.train import setup  # noqa: E402

pb = setup(load_config(sys.argv[1]))
theta0 = initial_theta(pb.params, pb.spec)
results = json.load(open(sys.argv[2]))["results"]
g0 = pb.static.grid
fine = dataclasses.replace(pb.static, grid=TimeGrid(duration=g0.duration, dt_max=1e-6, dt_min=1e-7, growth=1.01, anchors=g0.anchors, limit=4000))
for name in sys.argv[3:]:
    gains = results[name]["best_gains"]
    theta = {k: jnp.log(jnp.asarray(gains[k], float)) for k in theta0}
    p = replace(with_gains(pb.params, theta, pb.static.controller), {k: v[0] for k, v in pb.train.items()})
    limit = float(pb.train_limits[0])
    coarse = float(rollout(p, pb.static).metrics.peak_voltage) / limit - 1.0
    finer = float(rollout(p, fine).metrics.peak_voltage) / limit - 1.0
    print(f"{name}: peak / limit - 1 on the config's grid {coarse:+.4e}, on the fine grid {finer:+.4e}")
