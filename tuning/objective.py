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

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
from jax import Array

from fatjax.runs.batch import replace
from fatjax.sim.reference import stage_residuals
from fatjax.sim.rollout import Params, Static, rollout, rollout_direct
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


@jax.custom_jvp
def _relu_seen_at_zero(x: Array) -> Array:
    return jax.nn.relu(x)


@_relu_seen_at_zero.defjvp
def _relu_seen_at_zero_jvp(primals: tuple[Array], tangents: tuple[Array]) -> tuple[Array, Array]:
    (x,), (t,) = primals, tangents
    # Slope 1 from just below the limit on: a start at the limit (voltage_limit = "initial") has its
    # hinge at zero, where relu's slope is 0 and a Gauss-Newton model would not see the limit at all.
    return jax.nn.relu(x), jnp.where(x > -1e-9, t, jnp.zeros_like(t))


def hinge_residual(x: Array, spec: TuneSpec) -> Array:
    """hinge(x) as a residual: the same value; for relu, the slope is 1 from x > -1e-9 on (a one-sided
    linearisation, so that Gauss-Newton's model sees a limit it starts on)."""
    return _relu_seen_at_zero(x) if spec.hinge == "relu" else hinge(x, spec)


def aggregate(losses: Array, spec: TuneSpec) -> Array:
    """Mean or CVaR_alpha of per-scenario losses (B,)."""
    if spec.objective == "mean":
        return jnp.mean(losses)
    k = max(1, math.ceil((1.0 - spec.cvar_alpha) * losses.shape[0]))
    return jnp.mean(jnp.sort(losses)[-k:])


def rollout_for(theta: Theta, spec: TuneSpec) -> Callable[..., Any]:
    """The rollout whose derivatives suit tune.mode for theta (static, from its shapes): rollout_direct in
    forward mode (jvp through the fast formulation: cheaper for a few tangents), rollout in reverse mode.
    Their values are the same."""
    return rollout_direct if pick_mode(spec.mode, theta) == "forward" else rollout


def scenario_metrics(theta: Theta, params: Params, scenario: Mapping[str, Array], static: Static, spec: TuneSpec) -> Any:
    """One scenario's Metrics at the gains exp(theta), through rollout_for's rollout."""
    return rollout_for(theta, spec)(replace(with_gains(params, theta, static.controller), scenario), static).metrics


def make_batch_loss(static: Static, spec: TuneSpec) -> Callable[..., tuple[Array, tuple[Array, Any]]]:
    """loss(theta, params, scenarios, limits) -> (batch loss, (per-scenario losses (B,), Metrics (B,)))."""

    def per_scenario(theta: Theta, params: Params, scenario: Mapping[str, Array], limit: Array) -> tuple[Array, Any]:
        m = scenario_metrics(theta, params, scenario, static, spec)
        smooth, c = parts_of(m, limit, spec)
        return jnp.where(m.diverged, spec.divergence_loss, smooth + spec.weight_effort * jnp.square(hinge(c, spec))), m

    def batch_loss(theta: Theta, params: Params, scenarios: Mapping[str, Array], limits: Array) -> tuple[Array, tuple[Array, Any]]:
        losses, m = jax.vmap(per_scenario, in_axes=(None, None, 0, 0))(theta, params, scenarios, limits)
        return aggregate(losses, spec), (losses, m)

    return batch_loss



DIVERGED_LIMIT = -1e6  # c of a diverged scenario in make_batch_parts: relu 0, softplus(-1e6 s) / s = 0 in float64


def parts_of(m: Any, limit: Array, spec: TuneSpec) -> tuple[Array, Array]:
    """(smooth, c) of one scenario's Metrics m (or of a batch's, limit (B,)): smooth = mse_task +
    weight_current x mse_current, c = effort / limit - 1; a diverged scenario's: divergence_loss and
    DIVERGED_LIMIT, a limit far inside (hinge 0 under relu and, to rounding, under softplus)."""
    smooth = m.mse_task + spec.weight_current * m.mse_current
    c = effort_of(m, spec) / limit - 1.0
    return jnp.where(m.diverged, spec.divergence_loss, smooth), jnp.where(m.diverged, DIVERGED_LIMIT, c)


def make_batch_parts(static: Static, spec: TuneSpec) -> Callable[..., tuple[Array, Array]]:
    """parts(theta, params, scenarios, limits) -> (smooth, c): the "mean" batch loss split as

        loss = smooth + (weight_effort / B) sum_i hinge(c_i)^2,

    smooth (scalar) the mean over scenarios of mse_task + weight_current x mse_current (a diverged
    scenario: divergence_loss), c (B,) each scenario's effort / limit - 1 (a diverged one:
    DIVERGED_LIMIT, no penalty). The sqp method models smooth by BFGS and each c_i by its linearisation, so that the
    voltage limit, a wall of the penalty only ~1e-3 wide in box coordinates, is modelled exactly."""
    if spec.objective != "mean":
        raise ValueError(f"tune.objective: {spec.objective!r} does not split per scenario (sqp needs \"mean\")")

    def per_scenario(theta: Theta, params: Params, scenario: Mapping[str, Array], limit: Array) -> tuple[Array, Array]:
        return parts_of(scenario_metrics(theta, params, scenario, static, spec), limit, spec)

    def parts(theta: Theta, params: Params, scenarios: Mapping[str, Array], limits: Array) -> tuple[Array, Array]:
        smooth, c = jax.vmap(per_scenario, in_axes=(None, None, 0, 0))(theta, params, scenarios, limits)
        return jnp.mean(smooth), c

    return parts


def make_batch_parts_jacobian(static: Static, spec: TuneSpec, peaks: int = 0, gauss_newton: bool = False) -> Callable[..., tuple[Array, ...]]:
    """jac(theta, params, scenarios, limits) -> (u (1 + B + B peaks,), J (1 + B + B peaks, d)[, A (d, d)]): u = [smooth,
    c_1 .. c_B] of make_batch_parts, then (peaks > 0) each scenario's `peaks` other candidate peaks, and
    J = du / dx, x = ravel_pytree(theta) (the flat log-gains, jax.flatten_util's order). Scenario i's rows
    depend on its own rollout only, so J is built per scenario: by reverse mode (one backward pass per
    row: 2 + peaks a scenario) or by forward mode (one tangent per tuned scalar), by spec.mode (pick_mode:
    "auto" takes reverse above FORWARD_MAX_SCALARS); J's first row is the mean of the smooth rows.

    The candidates (effort = "peak" only): c_i is the largest step-start sample of |u_j| / limit_i - 1
    over the steps t_k and joints j. Where two local maxima of that sample in time are near each other
    in height (the initial transient's peaks at t = 0 and at ~1 ms, the tuned gains' optimum balances
    them), c_i is the maximum of smooth functions with a kink where they cross, and its linearisation
    alone holds over ~1e-3 of the box (docs/tuning.md, "Peaks as candidates"). Rows 1 + B + i peaks + j
    are the j-th highest of scenario i's other local maxima (the global one, c_i itself, excluded), each
    |u_j(t_k)| / limit_i - 1 at its own sample: the sqp model bounds each of them, so its prediction of
    c_i is the largest of several linearisations. A scenario with fewer local maxima repeats its lowest
    one (with the peak its only one, as on a 1-link arm, some other sample: still below c_i); a diverged scenario's candidates are DIVERGED_LIMIT with zero rows, as its c_i.

    gauss_newton: jac returns (u, J, A) with A (d, d) the Gauss-Newton matrix of the smooth part in x,
    (1 / B) sum_i R_i^T R_i, R_i = dr_i / dx the Jacobian of scenario i's step-start residuals
    r_k = sqrt(h_k / 2) (h - h_t)(t_k) (and sqrt(weight_current h_k / 2) (I - I_d)(t_k)), whose squares sum
    to mse_task (+ weight_current x mse_current) by the rectangle rule on the grid: the recorded rollout's
    own tangents, so J and A come from one forward-mode pass (forward mode whatever spec.mode; a
    diverged scenario adds nothing). A approximates the smooth part's Hessian / 2; its gradient stays J's
    exact first row."""
    from jax.flatten_util import ravel_pytree

    if peaks and spec.effort != "peak":
        raise ValueError(f"tune.sqp.peaks: candidate peaks need tune.effort = \"peak\", got {spec.effort!r}")
    parts = make_batch_parts(static, spec)
    recorded = dataclasses.replace(static, save_every=1)  # every step start: the samples the peak is taken over
    with_current = spec.weight_current > 0.0
    # sqrt(h_k / 2): the rectangle rule's weight of step start k (static: the grid's own steps)
    root_w = jnp.sqrt(0.5 * recorded.grid.steps(jnp.arange(recorded.n_steps)))[:, None]

    def candidates(v: Array) -> Array:
        """Indices into the flat (N x n) samples v of the `peaks` highest local maxima in time below the highest."""
        s = v.reshape(-1, static.n_links)
        low = jnp.full((1, static.n_links), -jnp.inf, s.dtype)
        is_max = (s >= jnp.concatenate([low, s[:-1]])) & (s >= jnp.concatenate([s[1:], low]))
        _, idx = jax.lax.top_k(jnp.where(is_max, s, -jnp.inf).ravel(), peaks + 1)
        keep = jnp.minimum(jnp.arange(1, peaks + 1), jnp.maximum(jnp.sum(is_max) - 1, 1))  # fewer maxima: repeat the lowest
        return idx[keep]

    def jac(theta: Theta, params: Params, scenarios: Mapping[str, Array], limits: Array) -> tuple[Array, ...]:
        flat, unravel = ravel_pytree(theta)

        def u_one(x: Array, scenario: Mapping[str, Array], limit: Array) -> Array:
            """[smooth, c] of this scenario; with peaks, then every sample |u_j(t_k)| / limit - 1 (N n); with
            gauss_newton, then the step-start residuals (N n, and N n of the current)."""
            if not peaks and not gauss_newton:
                smooth, c = parts(unravel(x), params, {k: v[None] for k, v in scenario.items()}, limit[None])
                return jnp.concatenate([smooth[None], c])
            th = unravel(x)
            roll = rollout_direct if gauss_newton else rollout_for(th, spec)  # gauss_newton: forward mode always
            res = roll(replace(with_gains(params, th, static.controller), scenario), recorded)
            smooth, c = parts_of(res.metrics, limit, spec)
            rows = [smooth[None], c[None]]
            if peaks:
                rows.append(jnp.where(res.metrics.diverged, DIVERGED_LIMIT, jnp.abs(res.trajectory.voltage) / limit - 1.0).ravel())
            if gauss_newton:
                tr = res.trajectory
                r = [root_w * (tr.h - tr.h_target)]
                if with_current:
                    r.append(math.sqrt(spec.weight_current) * root_w * (tr.current - tr.current_ref))
                rows.append(jnp.where(res.metrics.diverged, 0.0, jnp.concatenate(r, axis=1)).ravel())
            return jnp.concatenate(rows)

        n_samples = recorded.n_steps * static.n_links
        n_res = n_samples * (2 if with_current else 1)

        def gn_matrix(jacobian: Array) -> Array:
            """R^T R of one scenario's residual rows (the last n_res of u)."""
            r = jacobian[-n_res:]
            return r.T @ r

        def value_and_jacobian(scenario: Mapping[str, Array], limit: Array) -> tuple[Array, ...]:
            if pick_mode(spec.mode, theta) == "reverse" and not gauss_newton:
                u, pullback = jax.vjp(lambda x: u_one(x, scenario, limit), flat)
                rows = jnp.arange(2) if not peaks else jnp.concatenate([jnp.arange(2), 2 + candidates(u[2:])])
                return u[rows], jax.vmap(lambda r: pullback(jax.nn.one_hot(r, u.shape[0], dtype=u.dtype))[0])(rows)
            jacobian, u = jax.jacfwd(lambda x: (u_one(x, scenario, limit),) * 2, has_aux=True)(flat)
            rows = jnp.arange(2) if not peaks else jnp.concatenate([jnp.arange(2), 2 + candidates(u[2:2 + n_samples])])
            if not gauss_newton:
                return u[rows], jacobian[rows]
            return u[rows], jacobian[rows], gn_matrix(jacobian)

        u, jacobian, *gn = jax.vmap(value_and_jacobian)(scenarios, limits)  # (B, 2 + peaks), (B, 2 + peaks, d)[, (B, d, d)]
        out = (jnp.concatenate([jnp.mean(u[:, 0])[None], u[:, 1], u[:, 2:].ravel()]),
               jnp.concatenate([jnp.mean(jacobian[:, 0], axis=0)[None], jacobian[:, 1],
                                jacobian[:, 2:].reshape(-1, flat.shape[0])]))
        return out + (jnp.mean(gn[0], axis=0),) if gauss_newton else out

    return jac


def make_batch_residuals(static: Static, spec: TuneSpec) -> Callable[..., Array]:
    """residuals(theta, params, scenarios, limits) -> r (B * (M + 1),): the batch loss as a sum of
    squares, sum(r**2) = make_batch_loss's value to rounding, for the "mean" objective (CVaR is not
    a sum of squares: parse_tune refuses gauss_newton with it).

    Scenario i contributes its stage_residuals (the tracking error, and the current error x
    sqrt(weight_current), at every RK stage, weighted by the step's quadrature: M of them) and
    sqrt(weight_effort) hinge(effort_i / limit_i - 1) (hinge_residual: its Jacobian sees a limit the
    scenario sits on), all over sqrt(B); a diverged scenario
    contributes zeros and sqrt(divergence_loss) (a constant: no slope), so the mean is the same."""
    if spec.objective != "mean":
        raise ValueError(f"tune.objective: {spec.objective!r} is not a sum of squares (gauss_newton needs \"mean\")")
    w_c = float(spec.weight_current)

    def per_scenario(theta: Theta, params: Params, scenario: Mapping[str, Array], limit: Array) -> Array:
        p = replace(with_gains(params, theta, static.controller), scenario)
        r, res = stage_residuals(p, static, w_c)
        m = res.metrics
        pen = math.sqrt(spec.weight_effort) * hinge_residual(effort_of(m, spec) / limit - 1.0, spec)
        r = jnp.concatenate([r.reshape(-1), pen[None]])
        dead = jnp.zeros_like(r).at[-1].set(math.sqrt(spec.divergence_loss))
        return jnp.where(m.diverged, dead, r)

    def residuals(theta: Theta, params: Params, scenarios: Mapping[str, Array], limits: Array) -> Array:
        rows = jax.vmap(per_scenario, in_axes=(None, None, 0, 0))(theta, params, scenarios, limits)
        return rows.reshape(-1) / math.sqrt(rows.shape[0])

    return residuals


# mode = "auto": forward mode (one tangent per tuned scalar, no tape) for at most this many tuned
# scalars, reverse mode above. Measured by `fatjax-tune grad-cost configs/tune_proposed.toml --subset ...`
# (docs/tuning.md, "Gradients"), which prints both modes' times against the number of tuned scalars:
# since forward mode runs through rollout_direct (the fast formulation) the two tie at 5 scalars
# (2 before, through the straightforward formulation's jvp).
FORWARD_MAX_SCALARS = 4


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
