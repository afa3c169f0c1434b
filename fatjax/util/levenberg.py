"""Levenberg-Marquardt's damping policy, shared by the project's two least-squares fits: the plant
identification (fatjax.identify.fit, a Schur-reduced multiple-shooting system) and the Gauss-Newton
gain tuner (tuning.methods.GaussNewton, a d x d system in box coordinates). Each solves its own
damped system; both judge a trial step and move the damping lambda by these rules (Nielsen's
update: H. B. Nielsen, "Damping parameter in Marquardt's method", IMM-REP-1999-05), so the two fits
cannot drift apart in how they accept steps.
"""

from __future__ import annotations

import math

INITIAL_DAMPING = 1e-3  # lambda at the start, x diag(J^T J) (Marquardt's scaling)


def gain_ratio(cost: float, cost_new: float, predicted: float) -> float:
    """rho = actual / predicted decrease of the cost; -1 when the model predicts no decrease or the
    trial's cost is not finite (both: a rejected step)."""
    if not predicted > 0.0 or not math.isfinite(cost_new):
        return -1.0
    return (cost - cost_new) / predicted


def accepted(rho: float) -> bool:
    """A trial step is taken when it lowers the cost at all (rho > 0)."""
    return rho > 0.0


def after_accept(lam: float, rho: float) -> tuple[float, float]:
    """(lambda, nu) after an accepted step: lambda x max(1/3, 1 - (2 rho - 1)^3), nu reset to 2."""
    return lam * max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3), 2.0


def after_reject(lam: float, nu: float) -> tuple[float, float]:
    """(lambda, nu) after a rejected step: lambda x nu, nu doubled (the damping grows ever faster)."""
    return lam * nu, nu * 2.0
