# Diagnostic probe behind docs/tuning.md ("Peaks as candidates"); run from the repository root:
#     python docs/probes/sqp_trace.py configs/tune_proposed.toml 110 tune.sqp.exact_model=false
#     python docs/probes/sqp_trace.py configs/tune_proposed.toml 70 tune.sqp.correct=true
"""The shipped sqp method run for N iterations on a config's training objective (the race's XLA setting),
printing every trial: the trust-region radius, the step's infinity norm and its three largest
coordinates (Box order), the model's predicted and the actual decrease and their ratio, whether a
second-order correction was tried, and the loss; at the end the BFGS matrix's eigenvalues."""

import sys
import time

import numpy as np

from fatjax.util.xla import use_cpu_defaults

use_cpu_defaults(whole_loops=True)  # as `fatjax-tune race` compiles
from scipy.optimize import minimize  # noqa: E402

from fatjax.config.load import load_config  # noqa: E402
from tuning.methods import make_method, sqp_model, sqp_penalty_qp  # noqa: E402
from tuning.objective import initial_theta  # noqa: E402
from tuning.train import objective_of, setup  # noqa: E402


def main(config: str, iterations: int, sets: list[str]) -> None:
    pb = setup(load_config(config, sets) if sets else load_config(config))
    obj, th0 = objective_of(pb), initial_theta(pb.params, pb.spec)
    m = make_method("sqp", pb.spec, obj, th0)
    m.warmup(th0)
    rec: dict = {}
    model_step, cost = m.model_step, m._cost_limits

    def traced_step(st, u=None):
        d = model_step(st, u)
        if u is not None:
            rec["corrected"] = True
            return d
        rec["d"], rec["r"] = d, float(st["radius"])
        rec["pred"] = float(st["f"]) - sqp_model(d, st["u"], st["jac"], st["h"], m.weight, m.spec, m.obj.n)[0]
        return d

    def traced_cost(z):
        f, c = cost(z)
        rec.setdefault("ft", f)
        return f, c

    m.model_step, m._cost_limits = traced_step, traced_cost
    st, t0 = m.init(th0), time.perf_counter()
    for k in range(iterations):
        before = float(st["f"])
        rec.clear()
        st, info = m.step(st, k)
        if "d" in rec:
            d, act = rec["d"], before - rec.get("ft", np.nan)
            big = np.argsort(-np.abs(d))[:3]
            rho = act / rec["pred"] if rec["pred"] else 0.0
            print(f"{k:3d} {time.perf_counter() - t0:5.1f} s  r {rec['r']:.2e}  |d| {np.abs(d).max():.2e}  pred {rec['pred']:.2e}  "
                  f"actual {act:+.2e}  rho {rho:+.2f}  corrected {rec.get('corrected', False)}  loss {float(st['f']):.8e}  "
                  f"d {[(int(i), round(float(d[i]), 5)) for i in big]}", flush=True)
        if info.done:
            print("done at", k)
            break
    print("BFGS eigenvalues", np.round(np.linalg.eigvalsh(st["h"]), 9).tolist())
    # The last state's model minimised both ways over box and trust region: the descent solve's step
    # (scipy's L-BFGS-B, as without exact_model) and the exact one (sqp_penalty_qp).
    z, r = st["z"], float(st["radius"])
    lo, hi = np.maximum(0.0, z - r) - z, np.minimum(1.0, z + r) - z
    args = (st["u"], st["jac"], st["h"], m.weight, m.spec, m.obj.n)
    m0 = sqp_model(np.zeros_like(z), *args)[0]
    res = minimize(sqp_model, np.zeros_like(z), args=args, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi, strict=True)),
                   options={"ftol": 1e-15, "gtol": 1e-14, "maxiter": 500})
    dq = sqp_penalty_qp(st["u"], st["jac"], st["h"], m.weight, m.obj.n, lo, hi)
    for name, d in (("descent solve (L-BFGS-B)", np.clip(res.x, lo, hi)), ("exact solve (sqp_penalty_qp)", dq)):
        big = np.argsort(-np.abs(d))[:3]
        print(f"at the last point, radius {r:.2e}: {name}: |d| {np.abs(d).max():.2e}, model change {sqp_model(d, *args)[0] - m0:+.3e}, "
              f"d {[(int(i), round(float(d[i]), 5)) for i in big]}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), sys.argv[3:])
