# Diagnostic probe behind docs/tuning.md ("Diagnosis"); run from the repository root: python docs/probes/<name>.py CONFIG N [--set-style overrides]
"""Variants of the shipped lbfgsb (screening, initial_step) on one process's compiled objective."""

import sys
import time

import numpy as np

from fatjax.config.load import load_config
from tuning.methods import Box, Lbfgsb
from tuning.objective import initial_theta
from tuning.spec import parse_tune
from tuning.train import drive, objective_of, setup

cfg_path = sys.argv[1]
nev = int(sys.argv[2])
variants = sys.argv[3:]  # each: 'tune.lbfgsb={...}'
t0 = time.perf_counter()
pb = setup(load_config(cfg_path))
print("setup", round(time.perf_counter() - t0, 1), flush=True)
obj = objective_of(pb)
theta0 = initial_theta(pb.params, pb.spec)
box = Box(dict(pb.spec.bounds), theta0)
v0 = None
for v in variants:
    spec = parse_tune(load_config(cfg_path, [v]))
    m = Lbfgsb(spec, obj, spec.seed, box)
    t0 = time.perf_counter()
    m.warmup(theta0)
    cw = time.perf_counter() - t0
    t0 = time.perf_counter()
    p0 = time.process_time()
    _, best, hist, sk = drive(pb, m, iterations=nev, validate_every=1, progress=False)
    w = time.perf_counter() - t0
    c = time.process_time() - p0
    v0 = hist[0]["val_loss"]
    print(
        f"{v}: warmup {cw:.1f}s; run wall {w:.1f}s cpu {c:.1f}s (inside steps {hist[-1]['wall_s']:.1f}s) rollouts {hist[-1]['rollouts']}"
    )
    print("  best val x by iter:", " ".join(f"{r['best_val_loss'] / v0:.3g}" for r in hist[1:]))
    print("  step wall:", " ".join(f"{r['wall_s']:.1f}" for r in hist[1:]))
    print("  gains:", {k: np.round(np.exp(np.asarray(x)), 6).tolist() for k, x in best.items()}, flush=True)
