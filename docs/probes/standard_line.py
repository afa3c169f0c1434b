# Diagnostic probe behind docs/tuning.md ("Why sqp crawls on the standard controller"); run from the repository root:
#     python docs/probes/standard_line.py configs/tune_standard.toml out/race_s90_s12 45
# (RACE: a `fatjax-tune race ... --methods ...,cmaes --out RACE` folder; STEP: an iteration of its cmaes history)
"""The training loss and the largest voltage limit c = effort / limit - 1 along two lines from CMA-ES's
point at iteration STEP (A): towards CMA-ES's final point (B), and along the steepest descent of the
smooth part (mean mse_task) at A, each at four scales: (f - f(A)) / f(A) and the largest c at 11 points."""

import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults(whole_loops=True)  # as `fatjax-tune race` compiles

from fatjax.config.load import load_config  # noqa: E402
from tuning.methods import Box  # noqa: E402
from tuning.objective import initial_theta  # noqa: E402
from tuning.train import objective_of, setup  # noqa: E402

cfg_path, race_dir, step = sys.argv[1], sys.argv[2], int(sys.argv[3])
pb = setup(load_config(cfg_path))
obj = objective_of(pb)
theta0 = initial_theta(pb.params, pb.spec)
box = Box(dict(pb.spec.bounds), theta0)
race = json.load(open(f"{race_dir}/race.json"))["results"]["cmaes"]


def z_of(gains: dict) -> np.ndarray:
    return np.clip(box.from_theta({k: np.log(np.asarray(gains[k], dtype=float)) for k in theta0}), 0, 1)


row = race["history"][step]
z_a = z_of({k: [row[f"{k}[{i}]"] for i in range(np.size(theta0[k]))] if f"{k}[0]" in row else row[k] for k in theta0})
z_b = z_of(race["best_gains"])
parts = jax.jit(lambda z: obj.parts(box.to_theta(z), obj.data))
weight = float(pb.spec.weight_effort)


def loss(z: np.ndarray) -> tuple[float, np.ndarray]:
    smooth, c = parts(jnp.asarray(z))
    c = np.asarray(c)
    return float(smooth) + weight / len(c) * float(np.sum(np.maximum(c, 0.0) ** 2)), c


f_a, c_a = loss(z_a)
f_b, c_b = loss(z_b)
print(f"A (cmaes iteration {step}): loss {f_a:.6e}, largest c {c_a.max():+.4f}; z {np.round(z_a, 3)}")
print(f"B (cmaes final):           loss {f_b:.6e}, largest c {c_b.max():+.4f}; z {np.round(z_b, 3)}")
g = np.asarray(jax.grad(lambda z: parts(z)[0])(jnp.asarray(z_a)))
lines = (("towards B, t in [0, s] of B - A", z_b - z_a, (1.0, 0.1, 0.01, 0.001)),
         ("steepest descent of the smooth part, t in [0, s] of a unit step", -g / np.linalg.norm(g), (0.1, 0.01, 1e-3, 1e-4)))
for name, direction, scales in lines:
    slope = float(np.dot(g, direction)) / f_a
    print(f"{name}: directional derivative of the smooth part / f(A) = {slope:+.3e} per unit of t, "
          f"{slope / np.linalg.norm(direction):+.3e} per unit of length (|direction| = {np.linalg.norm(direction):.3f})")
    for s in scales:
        out = [loss(np.clip(z_a + t * direction, 0.0, 1.0)) for t in np.linspace(0.0, s, 11)]
        print(f"  s = {s:g}: (f - f(A))/f(A)", " ".join(f"{(f - f_a) / f_a:+.2e}" for f, _ in out))
        print(f"  {' ' * len(f's = {s:g}')}  largest c     ", " ".join(f"{c.max():+.4f}" for _, c in out))
