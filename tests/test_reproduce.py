"""`fatjax reproduce`: the paper's configs, the payload window, every case bounded, the report."""

import json

import numpy as np
import pytest

from fatjax import Sample, build, load_config, replace, rollout
from fatjax.cli.main import main
from fatjax.config.load import desired_path
from fatjax.studies.paper import paper_matrices
from fatjax.studies.reproduce import (
    PAPER,
    PAPER_CONTROLLERS,
    SCENARIOS,
    CaseResult,
    build_report,
    controllers,
    format_markdown,
    load_cases,
    measure_costs,
    run_cases,
    trajectory_dict,
)


@pytest.fixture(scope="module")
def results():
    """The full-length cases (4 scenarios x every registered controller), run once without
    recording (circle and circle_payload share a Static, and so do square and square_payload)."""
    return run_cases(load_cases(), save_every=0, stream=None)


def _fake_trajectory(n_samples=200, duration=2.0, seed=0):
    """Smooth synthetic signals with every key a recorded trajectory has (for the figure wiring only)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, duration, n_samples, endpoint=False)
    wave = lambda: np.stack([np.sin(2 * np.pi * t / duration + rng.uniform(0, 6)) for _ in range(2)], axis=1)  # noqa: E731
    keys = [k for k in Sample._fields if k not in ("t", "payload_on")] + ["f_true"]
    traj = {k: wave() for k in keys}
    traj["h"] = traj["h_desired"] = traj["h_target"] = np.stack([0.8 + 0.2 * np.sin(np.pi * t), 1.0 - 0.2 * np.cos(np.pi * t)], axis=1)
    traj["t"], traj["payload_on"] = t, (t >= 0.8) & (t < 1.5)
    return traj


def test_configs_are_the_papers_cases():
    """docs/model.md §5, §7, §16: payload 4 kg on the paper's windows, wall and duration of each scenario."""
    expect = {
        "circle": (0.0, 0.95, 2.0, "circle"),
        "circle_payload": (4.0, 0.95, 2.0, "circle"),
        "square": (0.0, 0.48, 4.0, "square"),
        "square_payload": (4.0, 0.48, 4.0, "square"),
    }
    off = {"circle": 1.5, "square": 2.5}
    for name, (mass, wall, duration, kind) in expect.items():
        cfg = load_config(f"configs/{name}.toml")
        assert cfg["payload"]["mass"] == mass and cfg["wall"]["position"] == wall
        assert cfg["simulation"]["duration"] == duration and cfg["trajectory"]["kind"] == kind
        assert (cfg["payload"]["t_on"], cfg["payload"]["t_off"]) == (0.8, off[kind])
        path = desired_path(cfg)
        start = np.asarray(cfg["trajectory"]["start"])
        # the robot starts 5 cm below h_d(0), as on the paper's circle
        np.testing.assert_allclose(path[0] - start, [0.0, 0.05], atol=1e-12)
        depth = path[:, 0].max() - wall  # how far h_d reaches past the wall
        np.testing.assert_allclose(depth, 0.05 if kind == "circle" else 0.02, atol=1e-6)
    # everything but the scenario keys is the same as circle.toml (the same controller gains)
    base = load_config("configs/circle.toml")
    for name in expect:
        cfg = load_config(f"configs/{name}.toml")
        for table in ("robot", "motor", "impedance", "proposed", "standard", "controller"):
            assert dict(cfg[table]) == dict(base[table]), (name, table)


@pytest.mark.slow
def test_payload_window_is_exactly_the_step_window():
    """The plant's mass changes on the step-index window [round(t_on/dt), round(t_off/dt)):
    a run with the payload matches the payload-free run bit for bit up to the state that starts
    step k_on and differs from the next one on; it matches a run whose payload is never removed
    up to the state that starts step k_off and differs after."""
    cfg = load_config("configs/circle.toml", {"simulation.duration": 0.03, "payload.mass": 4.0, "simulation.dt": 1e-4,
                                              "payload.t_on": 0.01, "payload.t_off": 0.02,  # a window inside the run
                                              "simulation.integrator": "euler"})  # the window is under test, not the integrator
    params, static = build(cfg, save_every=1)  # a uniform grid: the window is a step-index window
    dt = static.dt
    t_on, t_off = 0.01004, 0.02  # t_on off the step grid: rounds to step 100
    k_on, k_off = round(t_on / dt), round(t_off / dt)
    assert (k_on, k_off) == (100, 200)

    def run(mass, off):
        p = replace(params, {"payload.mass": mass, "payload.t_on": t_on, "payload.t_off": off})
        tr = trajectory_dict(rollout(p, static).trajectory, cfg)
        assert tr["f_true"].shape == tr["current"].shape == (static.n_steps, 2)
        return np.concatenate([tr["q"], tr["qd"], tr["current"]], axis=1), tr["payload_on"]

    with_load, on = run(4.0, t_off)
    no_load, _ = run(0.0, t_off)
    kept, _ = run(4.0, 1.0)
    k = np.arange(static.n_steps)
    np.testing.assert_array_equal(on, (k >= k_on) & (k < k_off))
    # sample k is the state at the start of step k
    np.testing.assert_array_equal(with_load[: k_on + 1], no_load[: k_on + 1])
    assert np.all(np.any(with_load[k_on + 1 :] != no_load[k_on + 1 :], axis=1))
    np.testing.assert_array_equal(with_load[: k_off + 1], kept[: k_off + 1])
    assert np.any(with_load[k_off + 1] != kept[k_off + 1])


@pytest.mark.slow
def test_both_controllers_stay_bounded_on_all_cases(results):
    """No divergence on any case (no state beyond simulation.divergence_threshold, no
    NaN), and physically bounded signals: the contact force stays below ke times the depth h_d
    reaches past the wall (the force of a robot that tracked h_d rigidly; the impedance makes the
    contact softer); the RMS distance to h_d, sqrt(2 mse_desired / T), stays below 5 cm; the
    voltages stay below 1 kV (the largest is the t = 0 current-error spike, Kc |I_d(0)|)."""
    assert [(r.case.scenario, r.case.controller) for r in results] == [(s.name, c) for s in SCENARIOS for c in controllers()]
    for r in results:
        m, cfg = r.metrics, r.case.config
        assert r.trajectory is None
        assert not m["diverged"] and np.isinf(m["divergence_time"]), r.case.label
        for k, v in m.items():
            if k not in ("diverged", "divergence_time", "first_contact_time"):
                assert np.isfinite(v), (r.case.label, k)
        assert m["first_contact_time"] < cfg["simulation"]["duration"], r.case.label  # every case meets its wall
        depth = desired_path(cfg)[:, 0].max() - cfg["wall"]["position"]
        assert 0 < m["peak_force"] < cfg["wall"]["stiffness"] * depth, r.case.label
        assert np.sqrt(2 * m["mse_desired"] / cfg["simulation"]["duration"]) < 0.05, r.case.label
        assert m["peak_voltage"] < 1000.0, r.case.label


@pytest.mark.slow
def test_report_beside_the_paper(results):
    report = build_report(results)
    rows = report["cases"]
    assert len(rows) == len(SCENARIOS) * len(controllers()) and set(PAPER_CONTROLLERS) < set(controllers())
    for row, r in zip(rows, results, strict=True):
        paper = PAPER.get((r.case.scenario, r.case.controller), {"mse_task": None, "mse_current": None})
        assert row["paper"] == {"mse_task": paper["mse_task"], "mse_current": paper["mse_current"]}
        assert row["ours"]["mse_task"] == r.metrics["mse_task"]
        if paper["mse_task"] is None:  # a baseline the paper does not run
            assert r.case.controller not in PAPER_CONTROLLERS and row["ratio"]["mse_task"] is None
        else:
            assert row["ratio"]["mse_task"] == pytest.approx(r.metrics["mse_task"] / paper["mse_task"], rel=1e-15)
        if paper["mse_current"] is None:
            assert row["ratio"]["mse_current"] is None
    n, beta = 2, 11
    c = report["controllers"]
    assert c["proposed"]["num_weights"] == 2 * (n * beta) * n  # W_xi, W_f: (n beta) x n each
    assert c["standard"]["num_weights"] == 2 * n * n * beta + 2 * n * beta  # m_ij, c_ij, g_i, f_i: beta each
    # measured ranks: Z = 1_n (x) z lets only n beta coefficients per proposed matrix act; all standard ones act
    assert c["proposed"]["independent_weights"] == 2 * n * beta
    assert c["standard"]["independent_weights"] == c["standard"]["num_weights"]
    for kind in controllers():
        assert c[kind]["paper_matrix_entries"] == sum(a * b for _, a, b in paper_matrices(kind, n, beta))
        assert sum(np.prod(s) for s in c[kind]["weights"].values()) == c[kind]["num_weights"]
    md = format_markdown(report)
    assert md.count("| circle + payload (4 kg, 0.8-1.5 s) |") == 3  # 2 table rows + the comparison row
    assert c["nominal"]["num_weights"] == 0 and "mse_task nominal" in md  # the baseline: an extra column
    assert "—" in md  # the paper's missing payload mse_current
    for row in rows:
        assert f"{row['ours']['mse_task']:.4g}" in md


@pytest.mark.slow
def test_cli_writes_report_and_figures(results, tmp_path, monkeypatch, capsys):
    """The command end to end on the fixture's circle results, given synthetic trajectories (runner
    and timing stubbed): report files, one PNG per figure, the table on stdout."""
    import fatjax.studies.reproduce as rep

    circle = [CaseResult(r.case, r.metrics, _fake_trajectory(seed=i), r.seconds) for i, r in enumerate(results) if r.case.scenario == "circle"]
    monkeypatch.setattr(rep, "run_cases", lambda cases, save_every=None, stream=None, on_result=None: circle)
    costs = {k: {"rollout_us_per_step": 7.0, "controller_us_per_eval": 1.0} for k in controllers()}
    monkeypatch.setattr(rep, "measure_costs", lambda cases, repeats=5, stream=None: costs)
    assert main(["reproduce", "--out", str(tmp_path), "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    assert "| circle | proposed |" in out and "| circle | standard |" in out
    data = json.loads((tmp_path / "report.json").read_text())
    assert [c["ours"]["mse_task"] for c in data["cases"]] == [r.metrics["mse_task"] for r in circle]
    assert data["controllers"]["standard"]["cost"]["rollout_us_per_step"] == 7.0
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    # 6 (proposed: path, force, current, voltage, xi, f) + 5 (standard: no xi) + 4 (nominal: no
    # estimates) + 4 comparison + summary
    assert len(pngs) == 20 and len(data["figures"]) == 20
    assert "circle_compare_path.png" in pngs and "circle_standard_f.png" in pngs
    assert all((tmp_path / p).stat().st_size > 10_000 for p in pngs)
    assert (tmp_path / "report.md").read_text().startswith("# Reproduction")


@pytest.mark.slow
def test_measure_costs(results):
    """Cost per step of both controllers (the circle's rollouts are already compiled by the fixture)."""
    cases = load_cases(scenarios=["circle"])
    costs = measure_costs(cases, repeats=2, controller_evals=200, stream=None)
    assert set(costs) == set(controllers())
    steps = {c.controller: build(c.config)[1].n_steps for c in cases}
    for kind, c in costs.items():
        assert c["steps"] == steps[kind] and c["repeats"] == 2
        assert 0 < c["rollout_us_per_step_min"] <= c["rollout_us_per_step"] < 1e4
        assert 0 < c["controller_us_per_eval_min"] <= c["controller_us_per_eval"] < 1e4
    md = format_markdown(build_report(results[:2], costs))
    assert f"{costs['standard']['rollout_us_per_step']:.3g} ({costs['standard']['rollout_us_per_step_min']:.3g})" in md


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--set", "controller.kind=standard"], "controller.kind"),
        (["--configs", "/nonexistent-dir"], "--configs"),
        (["--repeats", "0"], "--repeats"),
        (["--set", "proposed.Kp=[1.0]"], "proposed.Kp"),
    ],
)
def test_cli_rejects_bad_input(argv, message, tmp_path, capsys):
    assert main(["reproduce", "--out", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fatjax: error: ") and message in err[0]


@pytest.mark.slow
def test_output_names_are_the_files_reproduce_writes(tmp_path):
    """The names reproduce checks before running (output_names) are exactly the figures make_figures
    writes plus the two reports, so a directory in the way is found before any case runs."""
    from fatjax.studies.reproduce import REPORT_FILES, load_cases, make_figures, output_names

    cases = load_cases(scenarios=["circle"])
    from fatjax.sim.metrics import METRIC_NAMES

    m = {k: (False if k == "diverged" else 1e-3) for k in METRIC_NAMES}
    fake = [CaseResult(c, dict(m), _fake_trajectory(seed=i), 0.0) for i, c in enumerate(cases)]
    files = make_figures(fake, tmp_path, stream=None)
    assert sorted({f.name for f in files} | set(REPORT_FILES)) == sorted(output_names(cases))
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(f.name for f in files)  # atomic: no temporaries left


def test_the_default_configs_are_found_from_any_working_directory(tmp_path, monkeypatch):
    """`fatjax reproduce` without --configs, run outside the repository: the repository's configs/ (the
    layout move had left the lookup one folder short, so it failed everywhere but the repository root)."""
    from pathlib import Path

    from fatjax.studies.reproduce import SCENARIOS, default_config_dir

    repo_configs = Path(__file__).resolve().parents[1] / "configs"
    monkeypatch.chdir(tmp_path)
    found = default_config_dir()
    assert found == repo_configs
    assert all((found / f"{s.name}.toml").is_file() for s in SCENARIOS)
