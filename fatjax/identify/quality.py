"""Whether a fit identified anything: a misfit or a parameter on its bound is said, not hidden.

A fit can converge and still explain nothing: a record from a different arm leaves residuals
many times the stated noise (s = residual RMS / noise, about 1 when the model explains the
record), and a constant pushed onto its [identify.bounds] limit is the bound's value, not the
data's. `judge` marks such parameters not identified (so fitted.toml comments them out and the
report never says "identified") and returns the lines the terminal and report.md print.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["BOUND_MARGIN", "MISFIT_LIMIT", "judge"]

MISFIT_LIMIT = 3.0  # s above this: the residuals are far above the stated noise
BOUND_MARGIN = 1e-3  # within this share of log(upper / lower) of a bound: the fit sits on it


def judge(ident: Any) -> tuple[Any, dict[str, Any]]:
    """(the Identification with unc.identified cleared where the fit says nothing, its quality:
    {"s", "misfit_limit", "misfit", "on_bound": [names], "notes": [one line each]})."""
    spec, unc = ident.problem.spec, ident.unc
    s = float(np.sqrt(unc.s2))
    misfit = not (s <= MISFIT_LIMIT)  # NaN counts as a misfit
    lo, hi, p = np.log(spec.lower), np.log(spec.upper), np.log(ident.fitted)
    margin = BOUND_MARGIN * (hi - lo)
    on_bound = (p - lo < margin) | (hi - p < margin)
    notes = []
    if misfit:
        worst = max(ident.rms_norm, key=lambda k: ident.rms_norm[k]) if ident.rms_norm else "-"
        notes.append(f"MISFIT: the residuals are s = {s:.3g} times the stated noise (limit {MISFIT_LIMIT:g}; worst channel {worst}, "
                     f"{ident.rms_norm.get(worst, float('nan')):.3g}x): the model does not explain this record (another arm or plant, "
                     "or identify.noise understated), so no parameter is called identified")
    for i in np.flatnonzero(on_bound):
        side = "lower" if p[i] - lo[i] < margin[i] else "upper"
        notes.append(f"ON A BOUND: {spec.names[i]} = {ident.fitted[i]:.6g} sits on its {side} bound "
                     f"({spec.lower[i] if side == 'lower' else spec.upper[i]:.6g}): the bound set it, not the data; not identified")
    identified = unc.identified & ~on_bound & (not misfit)
    quality = {"s": s, "misfit_limit": MISFIT_LIMIT, "misfit": misfit, "on_bound": [spec.names[i] for i in np.flatnonzero(on_bound)], "notes": notes}
    return ident._replace(unc=unc._replace(identified=identified), quality=quality), quality
