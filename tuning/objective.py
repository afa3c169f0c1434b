"""The tuning objective over a batch of scenarios, differentiable in log-gains.

theta = {gain name: log(gain)} (arrays shaped like the gains). For scenario i,

    loss_i = mse_task + w_c mse_current + w_e hinge(effort_i / limit_i - 1)^2,

with hinge = relu (tune.hinge = "relu": C1, flat below the limit, so a start at the limit has no
slope towards it) or softplus(s x) / s (tune.hinge = "softplus", s = tune.hinge_sharpness: smooth,
>= relu, within ln 2 / s of it, slope 1/2 at the limit),

or `divergence_loss` (a constant) if the rollout diverged; the batch loss is the mean,
or CVaR_alpha: the mean of the worst ceil((1 - alpha) B) scenario losses.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
from jax import Array

from fatjax.runs.batch import replace
from fatjax.sim.rollout import Params, Static, rollout
from tuning.spec import TuneSpec

Theta = dict[str, Array]


def initial_theta(params: Params, spec: TuneSpec) -> Theta:
    """log of the configured gains (parse_tune refuses gains outside [tune.bounds]: nothing is clipped)."""
    g = params.controller.gains
    return {k: jnp.log(jnp.asarray(getattr(g, k), dtype=float)) for k in spec.gains}  # strong dtype: one compile


def project(theta: Theta, spec: TuneSpec) -> Theta:
    """Back into the box bounds (projected gradient descent in log space)."""
    return {k: jnp.clip(v, math.log(spec.bounds[k][0]), math.log(spec.bounds[k][1])) for k, v in theta.items()}


def gains_of(theta: Theta) -> dict[str, Array]:
    return {k: jnp.exp(v) for k, v in theta.items()}


def with_gains(params: Params, theta: Theta, controller: str) -> Params:
    """params with the tuned gains exp(theta) of `controller` (its config table's names)."""
    return replace(params, {f"{controller}.{k}": v for k, v in gains_of(theta).items()})


def effort_of(metrics: Any, spec: TuneSpec) -> Array:
    return metrics.peak_voltage if spec.effort == "peak" else metrics.rms_voltage


def hinge(x: Array, spec: TuneSpec) -> Array:
    """The effort penalty's hinge of x = effort / limit - 1 (dimensionless), by tune.hinge."""
    if spec.hinge == "relu":
        return jax.nn.relu(x)
    s = spec.hinge_sharpness
    return jax.nn.softplus(s * x) / s


def aggregate(losses: Array, spec: TuneSpec) -> Array:
    """Mean or CVaR_alpha of per-scenario losses (B,)."""
    if spec.objective == "mean":
        return jnp.mean(losses)
    k = max(1, math.ceil((1.0 - spec.cvar_alpha) * losses.shape[0]))
    return jnp.mean(jnp.sort(losses)[-k:])


def make_batch_loss(static: Static, spec: TuneSpec) -> Callable[..., tuple[Array, tuple[Array, Any]]]:
    """loss(theta, params, scenarios, limits) -> (batch loss, (per-scenario losses (B,), Metrics (B,)))."""

    def per_scenario(theta: Theta, params: Params, scenario: Mapping[str, Array], limit: Array) -> tuple[Array, Any]:
        m = rollout(replace(with_gains(params, theta, static.controller), scenario), static).metrics
        penalty = jnp.square(hinge(effort_of(m, spec) / limit - 1.0, spec))
        loss = m.mse_task + spec.weight_current * m.mse_current + spec.weight_effort * penalty
        return jnp.where(m.diverged, spec.divergence_loss, loss), m

    def batch_loss(theta: Theta, params: Params, scenarios: Mapping[str, Array], limits: Array) -> tuple[Array, tuple[Array, Any]]:
        losses, m = jax.vmap(per_scenario, in_axes=(None, None, 0, 0))(theta, params, scenarios, limits)
        return aggregate(losses, spec), (losses, m)

    return batch_loss


# mode = "auto": forward mode (one tangent per tuned scalar, no tape) for at most this many tuned
# scalars, reverse mode above. Measured by `python -m tuning.sensitivity configs/tune_proposed.toml`
# (docs/tuning.md, "Gradients"), which prints both modes' times against the number of tuned scalars.
FORWARD_MAX_SCALARS = 2


def n_scalars(theta: Mapping[str, Any]) -> int:
    """Tuned scalars in theta (a 2-vector gain counts 2); static: from the shapes only."""
    return sum(math.prod(jnp.shape(v)) for v in theta.values())


def pick_mode(mode: str, theta: Mapping[str, Any]) -> str:
    """"forward" or "reverse": tune.mode, with "auto" resolved by the number of tuned scalars."""
    if mode != "auto":
        return mode
    return "forward" if n_scalars(theta) <= FORWARD_MAX_SCALARS else "reverse"


def make_value_and_grad(static: Static, spec: TuneSpec) -> Callable[..., tuple[Array, Theta]]:
    """(theta, params, scenarios, limits) -> (loss, d loss / d theta), by spec.mode.

    reverse: jax.value_and_grad through the checkpointed scan (memory: one state per step);
    forward: jax.jacfwd, one tangent per tuned scalar (cheap for a few gains, no tape);
    auto: forward for at most FORWARD_MAX_SCALARS tuned scalars, else reverse.
    """
    batch_loss = make_batch_loss(static, spec)

    def scalar(theta: Theta, *args: Any) -> tuple[Array, Array]:
        loss = batch_loss(theta, *args)[0]
        return loss, loss

    def vg(theta: Theta, *args: Any) -> tuple[Array, Theta]:
        if pick_mode(spec.mode, theta) == "reverse":  # static: decided at trace time from theta's shapes
            return jax.value_and_grad(lambda th: batch_loss(th, *args)[0])(theta)
        grad, loss = jax.jacfwd(scalar, has_aux=True)(theta, *args)
        return loss, grad

    return vg
