"""A record made by another simulator of the same arm and motors: the independent numpy
reference (fatjax.studies.baselines.numpy_reference, a separate reading of the model written without the
JAX package) in closed loop with its own controller, integrated by scipy's solve_ivp (DOP853,
adaptive, tight tolerances) and sampled at a uniform rate. Pinocchio is not installed here; the
reference's closed-form 2-link dynamics (eq 43) play its part.

The record holds t, q, qd, current, voltage (the controller's output at the sample instants, the
replay's input) and force, like `fatjax simulate`'s trajectory.npz. Only 2-link arms.
"""

from __future__ import annotations

import numpy as np

from fatjax.config.load import Config, ConfigError


def independent_record(
    cfg: Config, rate: float = 5000.0, duration: float | None = None, rtol: float = 1e-10, atol: float = 1e-10,
    times: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Simulate cfg with the numpy reference + solve_ivp; sample every 1/rate s over the config's
    duration (or at `times`, (N,) s, increasing, from 0). Returns the record's arrays: t (N,) s;
    q, qd, current, voltage, force (N, 2)."""
    from scipy.integrate import solve_ivp

    from fatjax.studies.baselines.numpy_reference import ReferenceModel

    if cfg.n_links != 2:
        raise ConfigError("robot.link_lengths: the independent reference simulates 2-link arms only")
    raw = cfg.to_dict()
    raw["simulation"] = dict(raw["simulation"], dt=1e-4)  # the reference reads dt (unused by solve_ivp)
    model = ReferenceModel(raw)
    T = float(cfg["simulation"]["duration"] if duration is None else duration)
    t_eval = np.arange(int(np.floor(T * rate + 1e-9))) / rate if times is None else np.asarray(times, float)
    T = max(T, float(t_eval[-1]) + 1e-12)
    pay = cfg["payload"]
    cuts = [0.0]
    if pay["mass"] > 0:  # the payload's mass jumps: integrate each piece with its flag fixed
        cuts += [c for c in (pay["t_on"], pay["t_off"]) if 0.0 < c < T]
    cuts.append(T)
    y = model.initial_state()
    ys = np.empty((t_eval.size, y.size))
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        on = pay["mass"] > 0 and pay["t_on"] <= 0.5 * (a + b) < pay["t_off"]
        sel = (t_eval >= a) & (t_eval < b)
        sol = solve_ivp(lambda t, yy, on=on: model.rhs_t(t, yy, on), (a, b), y, method="DOP853", rtol=rtol, atol=atol,
                        dense_output=True)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed: {sol.message}")
        ys[sel] = sol.sol(t_eval[sel]).T
        y = sol.y[:, -1]
    u = np.empty((t_eval.size, 2))
    f = np.zeros((t_eval.size, 2))
    for k, t in enumerate(t_eval):
        on = pay["mass"] > 0 and pay["t_on"] <= t < pay["t_off"]
        hd, hd1, hd2 = model.desired(np.array(t))
        _, uk, fk = model.deriv(ys[k], model.time_basis(np.array(t)), hd, hd1, hd2, on)
        u[k], f[k, 0] = uk, fk
    return {"t": t_eval, "q": ys[:, 0:2], "qd": ys[:, 2:4], "current": ys[:, 4:6], "voltage": u, "force": f}
