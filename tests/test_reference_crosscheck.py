"""The JAX rollout against the independent numpy reading of the model (docs/model.md; fatjax.studies.baselines.numpy_reference),
on cases that are not the paper's: other gains, payload windows, walls, sigma-modification."""

import numpy as np
import pytest

from fatjax import build, load_config, rollout
from fatjax.studies.baselines.numpy_reference import simulate_rk4

CASES = {
    "proposed-filtered": {
        "proposed.Kp": [900.0, 1400.0], "proposed.Kd": [60.0, 80.0], "proposed.Kc": [150.0, 80.0],
        "proposed.sigma_xi": 0.3, "proposed.sigma_f": 0.05, "proposed.lyapunov_q": [2.0, 1.0, 0.5, 3.0],
        "payload.mass": 2.5, "payload.t_on": 0.12, "payload.t_off": 0.37,
        "wall.position": 0.9, "wall.stiffness": 8000.0, "trajectory.start": [0.78, 0.74],
    },
    "proposed-exact": {
        "proposed.reference": "exact", "proposed.gamma_xi": 3e-4, "proposed.gamma_f": 5e-5,
        "proposed.basis_period": 1.5, "payload.mass": 1.0, "payload.t_on": 0.0, "payload.t_off": 0.2,
        "wall.position": 0.85, "wall.stiffness": 3000.0,
    },
    "standard": {
        "controller.kind": "standard", "standard.Lam": [12.0, 8.0], "standard.Kd": [25.0, 15.0],
        "standard.sigma": 0.02, "standard.qg": 50.0, "standard.qf": 5e3,
        "payload.mass": 3.0, "payload.t_on": 0.25, "payload.t_off": 0.4, "wall.position": 0.88,
    },
    "square-proposed": {
        "trajectory.kind": "square", "trajectory.start": [0.3, 0.75], "trajectory.side_time": 0.25,
        "wall.position": 0.48, "payload.mass": 4.0, "payload.t_on": 0.1, "payload.t_off": 0.3,
    },
}


# Full run only: 5000 steps of the numpy reference in Python and a rollout compile per case.
@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_matches_independent_numpy_reference(case):
    # Matched settings: the numpy reference steps a uniform grid.
    over = {"simulation.duration": 0.5, "simulation.dt": 1e-4, **CASES[case]}
    cfg = load_config("configs/circle.toml", over)
    params, static = build(cfg, save_every=0)
    ours = rollout(params, static).metrics
    ref = simulate_rk4(cfg.to_dict())
    assert ours.peak_force > 0  # every case reaches its wall
    for name in ("mse_task", "mse_desired", "mse_reference", "mse_current", "energy", "rms_voltage", "peak_voltage", "peak_force"):
        np.testing.assert_allclose(float(getattr(ours, name)), ref[name], rtol=1e-9, err_msg=name)
    np.testing.assert_allclose(float(ours.first_contact_time), ref["first_contact_time"], atol=1e-12)
