import jax.numpy as jnp
import numpy as np
import pytest

from fatjax import load_config, simulate
from fatjax.physics.contact import WallParams, wall_force
from fatjax.physics.impedance import ImpedanceParams, steady_state


def test_wall_force_is_one_sided_spring():
    w = WallParams(jnp.array(0.95), jnp.array(5000.0))
    np.testing.assert_allclose(wall_force(w, jnp.array([0.96, 1.0])), [50.0, 0.0], rtol=1e-12)
    np.testing.assert_allclose(wall_force(w, jnp.array([0.90, 1.0])), [0.0, 0.0])


HOLD = {
    "trajectory.kind": "hold",
    "trajectory.center": [1.0, 1.0],  # 5 cm behind the wall at 0.95 m
    "trajectory.start": [0.9, 1.0],
    "simulation.duration": 3.0,
}


@pytest.mark.parametrize(
    "over, rtol",
    [
        # rtol: a tracking error h - h_t of 0.2 mm already moves ke (h - xe) by 1 N (1.7%).
        ({"controller.kind": "standard"}, 0.03),
        # The proposed law's static error is (Xi - Xi_hat)/Kp; with the paper's Q = I the Xi
        # estimate adapts too slowly to remove it in 3 s, so weight the position error in Q.
        ({"proposed.lyapunov_q": [1000.0, 1000.0, 1.0, 1.0], "proposed.gamma_xi": 1e-5}, 0.03),
        # The nominal computed torque cancels the measured force: h tracks h_t up to the current lag.
        ({"controller.kind": "nominal"}, 0.03),
    ],
)
@pytest.mark.slow
def test_steady_contact_force_matches_impedance_model(over, rtol):
    cfg = load_config("configs/circle.toml", {**HOLD, **over})
    res = simulate(cfg)
    imp = ImpedanceParams(*(jnp.array(cfg["impedance"][k]) for k in ("inertia", "damping", "stiffness")))
    x_pred, f_pred = steady_state(imp, jnp.array([1.0, 1.0]), jnp.array(0.95), jnp.array(5000.0))
    tr = res.trajectory
    late = tr["t"] > 2.5
    f_late = tr["force"][late, 0].mean()
    assert not res.metrics["diverged"]
    assert f_pred > 50.0  # a real press, not a graze
    np.testing.assert_allclose(f_late, float(f_pred), rtol=rtol)
    np.testing.assert_allclose(tr["h_target"][late, 0].mean(), float(x_pred), atol=1e-3)
