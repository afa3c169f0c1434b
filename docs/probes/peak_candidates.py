# Diagnostic probe behind docs/tuning.md ("Peaks as candidates"); run from the repository root:
#     python docs/probes/peak_candidates.py configs/tune_proposed.toml out/race_p_cma/race.json cmaes best
#     python docs/probes/peak_candidates.py configs/tune_standard.toml out/race_s_cma/race.json cmaes 139
"""How well a linear model predicts the peak voltage near a method's gains (its best, or its point at an
iteration of race.json's history), on the first training scenario over the first 30 ms (where the
shipped jobs' peaks are): the largest step-start sample of |u_j| / limit - 1 at z + d, for random d of
infinity norm r in box coordinates, against (a) the linearisation of the sample that is largest at z
(what sqp models without candidates), (b) the largest of the linearisations of every local maximum in
time above -0.1 (the candidates), (c) the largest of the linearisations of every sample. Medians of 6
directions per radius."""

import dataclasses
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults()
jax.config.update("jax_enable_x64", True)
from fatjax.config.load import load_config  # noqa: E402
from fatjax.runs.batch import replace  # noqa: E402
from fatjax.sim.rollout import rollout  # noqa: E402
from tuning.methods import Box  # noqa: E402
from tuning.objective import initial_theta, with_gains  # noqa: E402
from tuning.train import setup  # noqa: E402


def gains_at(result: dict, which: str, theta0: dict) -> dict:
    if which == "best":
        return result["best_gains"]
    row = result["history"][int(which)]
    return {k: [row[f"{k}[{i}]"] for i in range(np.size(theta0[k]))] if f"{k}[0]" in row else row[k] for k in theta0}


def main(config: str, race_json: str, method: str, which: str) -> None:
    pb = setup(load_config(config))
    theta0 = initial_theta(pb.params, pb.spec)
    box = Box(dict(pb.spec.bounds), theta0)
    g = gains_at(json.load(open(race_json))["results"][method], which, theta0)
    z0 = box.from_theta({k: np.log(np.asarray(g[k], float)) for k in theta0})
    g0 = pb.static.grid
    short = dataclasses.replace(g0, duration=0.03, anchors=tuple(a for a in g0.anchors if a < 0.03))
    st = dataclasses.replace(pb.static, save_every=1, grid=short)
    limit = float(pb.train_limits[0])
    scenario = {k: v[0] for k, v in pb.train.items()}

    def samples(z):
        p = replace(with_gains(pb.params, box.to_theta(z), pb.static.controller), scenario)
        return jnp.abs(rollout(p, st).trajectory.voltage) / limit - 1.0  # (N, n)

    v0 = np.asarray(jax.jit(samples)(jnp.asarray(z0)))
    jac = np.asarray(jax.jit(jax.jacfwd(samples))(jnp.asarray(z0))).reshape(v0.size, -1)
    flat, n, joints = v0.ravel(), v0.shape[0], v0.shape[1]
    cand = [i * joints + j for j in range(joints) for i in range(n)
            if (i == 0 or v0[i, j] >= v0[i - 1, j]) and (i == n - 1 or v0[i, j] >= v0[i + 1, j]) and v0[i, j] > -0.1]
    top = int(flat.argmax())
    print(f"{method} {which}: peak / limit - 1 = {flat[top]:+.3e}; local maxima above -0.1 (step, joint, value):",
          [(c // joints, c % joints, round(float(flat[c]), 5)) for c in cand])
    rng = np.random.default_rng(0)
    true_of = jax.jit(lambda z: jnp.max(samples(z)))
    for r in (1e-3, 3e-3, 1e-2, 3e-2, 1e-1):
        errs = [], [], []
        for _ in range(6):
            d = rng.normal(size=z0.size)
            d *= r / np.abs(d).max()
            true = float(true_of(jnp.asarray(z0 + d)))
            lin = flat + jac @ d
            for e, model in zip(errs, (lin[top], max(lin[c] for c in cand), lin.max()), strict=True):
                e.append(abs(model - true))
        print(f"  r = {r:g}: |error| of the peak's linearisation {np.median(errs[0]):.2e}, "
              f"the candidates' largest {np.median(errs[1]):.2e}, every sample's largest {np.median(errs[2]):.2e}")


if __name__ == "__main__":
    main(*sys.argv[1:5])
