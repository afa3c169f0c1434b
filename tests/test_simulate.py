import json
import subprocess
import sys

import numpy as np

from fatjax import load_config, simulate

PAPER_MSE_TASK = 0.001534  # Section 5, Fig 1


def test_circle_reproduces_the_paper():
    res = simulate(load_config("configs/circle.toml"))
    m = res.metrics
    assert not m["diverged"]
    assert abs(m["mse_task"] - PAPER_MSE_TASK) / PAPER_MSE_TASK < 0.25, m["mse_task"]
    # the contact the paper describes: first touch near t = 0.27-0.34 s, a real press
    assert 0.25 < m["first_contact_time"] < 0.4
    assert m["peak_force"] > 10.0
    tr = res.trajectory
    assert tr["h"].shape == (2000, 2) and np.all(np.isfinite(tr["f_true"]))


def test_simulate_cli_writes_outputs(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "fatjax.cli", "simulate", "configs/circle.toml", "--set", "simulation.duration=0.4", "--out", str(tmp_path)],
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
    assert traj["t"].shape == (400,)
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert len(pngs) == 6 and all(p.startswith("circle_proposed_") for p in pngs)
