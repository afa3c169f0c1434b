import json
import subprocess
import sys

import numpy as np
import pytest

from fatjax import load_config, simulate
from fatjax.config.load import build

PAPER_MSE_TASK = 0.001534  # Section 5, Fig 1


@pytest.mark.slow
def test_circle_reproduces_the_paper():
    cfg = load_config("configs/circle.toml")
    res = simulate(cfg)
    m = res.metrics
    assert not m["diverged"]
    assert abs(m["mse_task"] - PAPER_MSE_TASK) / PAPER_MSE_TASK < 0.25, m["mse_task"]
    # the contact the paper describes: first touch near t = 0.27-0.34 s, a real press
    assert 0.25 < m["first_contact_time"] < 0.4
    assert m["peak_force"] > 10.0
    tr = res.trajectory
    static = build(cfg)[1]
    assert tr["h"].shape == (static.n_steps // static.save_every, 2) and np.all(np.isfinite(tr["f_true"]))
    assert np.all(np.diff(tr["t"]) > 0) and tr["t"][0] == 0.0


@pytest.mark.slow
def test_simulate_cli_writes_outputs(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "fatjax.cli.main", "simulate", "configs/circle.toml", "--set", "simulation.duration=0.4", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "mse_task" in proc.stdout
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("mse_task", "mse_desired", "mse_reference", "mse_current", "peak_voltage", "rms_voltage",
                "peak_force", "first_contact_time", "diverged", "divergence_time"):
        assert key in metrics
    assert metrics["divergence_time"] is None and metrics["diverged"] is False
    traj = np.load(tmp_path / "trajectory.npz")
    static = build(load_config("configs/circle.toml", {"simulation.duration": 0.4}))[1]
    assert traj["t"].shape == (static.n_steps // static.save_every,)
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert len(pngs) == 6 and all(p.startswith("circle_proposed_") for p in pngs)


@pytest.mark.slow
def test_precision_float32_after_float64_in_one_process():
    """simulation.precision = "float32" is honoured after a float64 run in the same process (it used
    to come out float64 then), and build honours it too; float64 comes back after it."""
    import jax

    from fatjax.config.load import build

    short = {"simulation.duration": 0.05, "simulation.integrator": "euler"}  # the dtype is under test, not the integrator
    try:
        a = simulate(load_config("configs/circle.toml", short))
        b = simulate(load_config("configs/circle.toml", {**short, "simulation.precision": "float32"}))
        assert a.trajectory["q"].dtype == np.float64 and b.trajectory["q"].dtype == np.float32
        assert abs(b.metrics["mse_task"] - a.metrics["mse_task"]) < 1e-4 * a.metrics["mse_task"]
        jax.config.update("jax_enable_x64", True)  # as after any float64 run
        params, _ = build(load_config("configs/circle.toml", {**short, "simulation.precision": "float32"}))
        assert params.plant.arm.link_lengths.dtype == np.float32
        params, _ = build(load_config("configs/circle.toml", short))
        assert params.plant.arm.link_lengths.dtype == np.float64
    finally:
        jax.config.update("jax_enable_x64", True)  # the suite runs in float64 (conftest)


def test_save_is_atomic_and_checks_its_directory(tmp_path):
    """SimResult.save writes through fatjax.util.io (no temporary left) and refuses a file as its directory."""
    from fatjax.config.load import ConfigError
    from fatjax.runs.simulate import SimResult

    res = SimResult({"mse_task": 1.5, "diverged": False}, {"t": np.arange(3.0)}, load_config("configs/circle.toml"))
    files = res.save(tmp_path / "o")
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["metrics.json", "trajectory.npz"]
    assert json.loads(files[0].read_text())["mse_task"] == 1.5 and np.load(files[1])["t"].tolist() == [0.0, 1.0, 2.0]
    (tmp_path / "f").write_text("x")
    with pytest.raises(ConfigError, match="^out: "):
        res.save(tmp_path / "f")
