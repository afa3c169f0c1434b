"""The optimisation loop: optax on log-gains, validation, checkpoints and exact resume."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from fatjax.config import Config, build
from fatjax.rollout import Params, Static
from fatjax.simulate import use_precision
from fatjax.sweep import sample
from tuning.objective import Theta, effort_of, gains_of, initial_theta, make_batch_loss, make_value_and_grad, project
from tuning.spec import TuneSpec, parse_tune


def make_optimizer(spec: TuneSpec) -> optax.GradientTransformation:
    """clip_by_global_norm -> adam(schedule), skipping non-finite updates (counted in the state)."""
    if spec.schedule == "cosine":
        lr: Any = optax.cosine_decay_schedule(spec.learning_rate, spec.iterations, alpha=0.05)
    else:
        lr = spec.learning_rate
    opt = optax.chain(optax.clip_by_global_norm(spec.clip_norm), optax.adam(lr))
    return optax.apply_if_finite(opt, max_consecutive_errors=10**9)


def apply_update(opt: optax.GradientTransformation, spec: TuneSpec, theta: Theta, grads: Theta, state: Any) -> tuple[Theta, Any]:
    """One optimiser step then projection into the bounds; a non-finite gradient leaves theta unchanged."""
    updates, state = opt.update(grads, state, theta)
    return project(optax.apply_updates(theta, updates), spec), state


def skipped_steps(state: Any) -> int:
    return int(state.total_notfinite)


@dataclasses.dataclass
class Problem:
    """Everything a tuning run derives from its config (recomputed identically on resume)."""

    config: Config
    spec: TuneSpec
    params: Params
    static: Static
    train: dict[str, jax.Array]
    val: dict[str, jax.Array]
    train_limits: jax.Array
    val_limits: jax.Array
    initial_val_metrics: Any


def _limits(spec: TuneSpec, metrics: Any, n: int) -> jax.Array:
    if spec.voltage_limit == "initial":
        return spec.voltage_margin * effort_of(metrics, spec)
    return jnp.full((n,), float(spec.voltage_limit) * spec.voltage_margin)


def setup(config: Config) -> Problem:
    """Sample the training and validation sets and evaluate the initial gains on both."""
    use_precision(config)
    spec = parse_tune(config)
    params, static = build(config, save_every=0)
    train = {k: jnp.asarray(v) for k, v in sample(spec.dists, spec.train_samples, spec.seed).items()}
    val = {k: jnp.asarray(v) for k, v in sample(spec.dists, spec.validation_samples, spec.validation_seed).items()}
    evaluate = make_evaluator(static, spec)
    theta0 = initial_theta(params, spec)
    ones_t, ones_v = jnp.ones(spec.train_samples), jnp.ones(spec.validation_samples)
    _, (_, m_train) = evaluate(theta0, params, train, ones_t)
    _, (_, m_val) = evaluate(theta0, params, val, ones_v)
    return Problem(
        config, spec, params, static, train, val,
        _limits(spec, m_train, spec.train_samples), _limits(spec, m_val, spec.validation_samples), m_val,
    )


_COMPILED: dict[tuple, tuple[Callable[..., Any], Callable[..., Any]]] = {}


def _spec_key(spec: TuneSpec) -> tuple:
    """Everything the compiled loss and step depend on (the scenario data are arguments)."""
    fields = ("controller", "gains", "objective", "cvar_alpha", "weight_current", "weight_effort", "effort",
              "divergence_loss", "mode", "learning_rate", "schedule", "clip_norm", "iterations")
    return tuple(getattr(spec, f) for f in fields) + (tuple(sorted(spec.bounds.items())),)


def compiled(static: Static, spec: TuneSpec) -> tuple[Callable[..., Any], Callable[..., Any]]:
    """(evaluate, step), jitted once per (static, spec) and reused by setup, train and resume.

    evaluate(theta, params, scenarios, limits) -> (loss, (losses, metrics));
    step(theta, opt_state, params, scenarios, limits) -> (theta, opt_state, loss, grad_norm).
    """
    key = (static, _spec_key(spec))
    if key not in _COMPILED:
        opt = make_optimizer(spec)
        vg = make_value_and_grad(static, spec)

        def step(theta: Theta, opt_state: Any, params: Params, scenarios: Any, limits: jax.Array):
            loss, grads = vg(theta, params, scenarios, limits)
            theta, opt_state = apply_update(opt, spec, theta, grads, opt_state)
            return theta, opt_state, loss, optax.tree.norm(grads)

        _COMPILED[key] = (jax.jit(make_batch_loss(static, spec)), jax.jit(step))
    return _COMPILED[key]


def make_evaluator(static: Static, spec: TuneSpec) -> Callable[..., Any]:
    return compiled(static, spec)[0]


def config_fingerprint(config: Config) -> str:
    text = json.dumps(config.to_dict(), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- checkpoints
def save_checkpoint(out: Path, theta: Theta, opt_state: Any, meta: dict[str, Any]) -> None:
    """DIR/checkpoint.npz (arrays, bit-exact) + DIR/checkpoint.json (step, history, best), atomically."""
    leaves = jax.tree_util.tree_leaves((theta, opt_state, meta.pop("best_theta")))
    arrays = {f"leaf{i}": np.asarray(x) for i, x in enumerate(leaves)}
    tmp = out / "checkpoint.tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, out / "checkpoint.npz")
    tmpj = out / "checkpoint.tmp.json"
    tmpj.write_text(json.dumps(meta))
    os.replace(tmpj, out / "checkpoint.json")


def load_checkpoint(out: Path, theta_like: Theta, opt_state_like: Any) -> tuple[Theta, Any, Theta, dict[str, Any]]:
    from fatjax.cli import UsageError

    if not (out / "checkpoint.npz").exists():
        raise UsageError(f"--resume: no checkpoint in {out}")
    meta = json.loads((out / "checkpoint.json").read_text())
    data = np.load(out / "checkpoint.npz")
    treedef = jax.tree_util.tree_structure((theta_like, opt_state_like, theta_like))
    like = jax.tree_util.tree_leaves((theta_like, opt_state_like, theta_like))
    leaves = [jnp.asarray(data[f"leaf{i}"], dtype=jnp.asarray(x).dtype) for i, x in enumerate(like)]
    theta, opt_state, best = jax.tree_util.tree_unflatten(treedef, leaves)
    return theta, opt_state, best, meta


# ----------------------------------------------------------------------------- loop
@dataclasses.dataclass
class TuneResult:
    problem: Problem
    theta: Theta
    best_theta: Theta
    history: list[dict[str, Any]]
    skipped: int
    wall_time: float


def train(
    config: Config,
    out: str | Path,
    resume: bool = False,
    stop_after: int | None = None,
    progress: bool = True,
    problem: Problem | None = None,
) -> TuneResult:
    """Tune the gains named in [tune]; checkpoint to `out` every tune.checkpoint_every steps.

    stop_after: end after this many total steps (as an interruption would), leaving a
    checkpoint that `resume=True` continues exactly (bitwise on CPU).
    """
    from fatjax.cli import UsageError
    from fatjax.progress import Progress

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    pb = problem or setup(config)
    spec = pb.spec
    opt = make_optimizer(spec)
    evaluate, step_fn = compiled(pb.static, spec)

    theta = initial_theta(pb.params, spec)
    opt_state = opt.init(theta)
    best_theta, best_val, history, start = theta, float("inf"), [], 0
    fingerprint = config_fingerprint(config)
    if resume:
        theta, opt_state, best_theta, meta = load_checkpoint(out, theta, opt_state)
        if meta["fingerprint"] != fingerprint:
            raise UsageError(f"--resume: the checkpoint in {out} was made with a different config")
        start, best_val, history = meta["step"], meta["best_val"], meta["history"]
    key = jax.random.key(spec.seed)
    end = spec.iterations if stop_after is None else min(stop_after, spec.iterations)

    def validate(th: Theta) -> float:
        return float(evaluate(th, pb.params, pb.val, pb.val_limits)[0])

    if start == 0 and not history:
        best_val = validate(theta)
        best_theta = theta
        history.append(_row(0, float("nan"), float("nan"), best_val, best_val, 0, theta))

    bar = Progress(spec.iterations, "tuning") if progress else None
    if bar:
        bar.count = start
    for step in range(start, end):
        if spec.batch < spec.train_samples:
            idx = jax.random.choice(jax.random.fold_in(key, step), spec.train_samples, (spec.batch,), replace=False)
        else:
            idx = jnp.arange(spec.train_samples)
        batch = {k: v[idx] for k, v in pb.train.items()}
        theta, opt_state, loss, gnorm = step_fn(theta, opt_state, pb.params, batch, pb.train_limits[idx])
        n = step + 1
        val = float("nan")
        if n % spec.validate_every == 0 or n == spec.iterations:
            val = validate(theta)
            if val < best_val:
                best_val, best_theta = val, theta
        history.append(_row(n, float(loss), float(gnorm), val, best_val, skipped_steps(opt_state), theta))
        if n % spec.checkpoint_every == 0 or n == end:
            meta = {"fingerprint": fingerprint, "step": n, "best_val": best_val, "history": history, "best_theta": best_theta}
            save_checkpoint(out, theta, opt_state, meta)
        if bar:
            note = f"loss {float(loss):.4g} |g| {float(gnorm):.3g}" + (f" val {val:.4g}" if val == val else "") + f" best {best_val:.4g}"
            bar.update(1, note)
    return TuneResult(pb, theta, best_theta, history, skipped_steps(opt_state), time.perf_counter() - t_start)


def _row(step: int, loss: float, gnorm: float, val: float, best: float, skipped: int, theta: Theta) -> dict[str, Any]:
    row: dict[str, Any] = {"step": step, "loss": loss, "grad_norm": gnorm, "val_loss": val, "best_val_loss": best, "skipped": skipped}
    for k, v in gains_of(theta).items():
        vals = np.atleast_1d(np.asarray(v))
        for i, x in enumerate(vals):
            row[f"{k}[{i}]" if vals.size > 1 else k] = float(x)
    return row
