"""tuning/figures.py: compare.png's scenario, its responses and the figure itself."""

import math

import numpy as np
import pytest

from fatjax.config.load import load_config
from fatjax.studies.sweep.distributions import Distribution, parse_distributions
from tuning.figures import Response, compare_figure, response_figure, responses, scenario_title, scenario_values, typical


def test_the_typical_scenario_of_each_distribution_kind():
    table = {
        "payload.mass": {"kind": "uniform", "low": 1.0, "high": 3.0},
        "wall.stiffness": {"kind": "normal", "mean": 5000.0, "std": 100.0},
        "payload.t_on": {"kind": "lognormal", "mean": math.log(0.5), "std": 0.1},
        "payload.t_off": {"kind": "choice", "values": [1.2, 1.4]},
        "motor.inductance": {"kind": "choice", "values": [0.01, 0.02, 0.03], "weights": [1.0, 3.0, 2.0]},
        "robot.link_masses": {"kind": "choice", "values": [[1.0, 2.0], [3.0, 4.0]]},
    }
    values = scenario_values(parse_distributions(table, where="tune.dist"))
    assert values["payload.mass"] == pytest.approx(0.5 * (1.0 + 3.0))
    assert values["wall.stiffness"] == pytest.approx(5000.0)
    assert values["payload.t_on"] == pytest.approx(0.5)
    assert values["payload.t_off"] == pytest.approx(1.2)  # equal weights: the first
    assert values["motor.inductance"] == pytest.approx(0.02)  # the likeliest
    assert values["robot.link_masses"] == pytest.approx([1.0, 2.0])
    title = scenario_title(values)
    assert "payload.mass = 2," in title and "wall.stiffness = 5000," in title and "robot.link_masses = [1, 2]" in title
    assert scenario_title({}) == "the config's own scenario"


def test_an_identified_keys_fit_comes_back_shaped_as_one_draw():
    """kind = "identified" keeps a key's entries as a (k,) index into the fit, also for a scalar key:
    its typical value is a float there, a list for a vector key."""
    mean_log = np.log([5000.0, 2.0, 3.0])
    scalar = Distribution("identified", {"mean_log": mean_log, "cov_log": np.eye(3), "index": np.array([0])}, ())
    vector = Distribution("identified", {"mean_log": mean_log, "cov_log": np.eye(3), "index": np.array([1, 2])}, (2,))
    assert isinstance(typical(scalar), float) and typical(scalar) == pytest.approx(5000.0)
    assert typical(vector) == pytest.approx([2.0, 3.0])


def test_responses_run_the_reports_gains_and_the_initial_peak_sets_the_limit():
    """The initial response is the config's own run (fatjax.runs.simulate, another route), the tuned one
    runs the report's tuned gains, and an "initial" limit is the margin times the initial run's peak."""
    from fatjax.runs.simulate import simulate

    cfg = load_config("configs/tune_proposed.toml", overrides={"simulation.duration": 0.3})
    kp = list(cfg["proposed"]["Kp"])
    report = {"controller": "proposed",
              "gains": {"initial": {"Kp": kp}, "tuned": {"Kp": [2.0 * k for k in kp]}},
              "voltage_limit": {"setting": "initial", "effort": "peak", "margin": 1.25}}
    init, tuned = responses(cfg, report)
    own = simulate(cfg)
    assert init.label == "proposed initial" and tuned.label == "proposed tuned"
    assert init.mse_task == pytest.approx(own.metrics["mse_task"], rel=1e-12)
    np.testing.assert_allclose(init.traj["h"], own.trajectory["h"], rtol=1e-12, atol=1e-15)
    doubled = simulate(cfg.with_values({"proposed.Kp": [2.0 * k for k in kp]}))
    assert tuned.mse_task == pytest.approx(doubled.metrics["mse_task"], rel=1e-12)
    assert tuned.mse_task != pytest.approx(init.mse_task, rel=1e-6)
    assert init.limit == tuned.limit == pytest.approx(1.25 * own.metrics["peak_voltage"], rel=1e-12)
    fixed = responses(cfg, {**report, "voltage_limit": {"setting": 50.0, "effort": "peak", "margin": 2.0}})
    assert fixed[0].limit == pytest.approx(2.0 * 50.0)
    rms = responses(cfg, {**report, "voltage_limit": {"setting": "initial", "effort": "rms", "margin": 1.0}})
    assert rms[0].limit is None  # a peak line would misstate an rms limit


def test_the_scenario_values_reach_the_true_plant_only(tmp_path):
    """compare_figure's scenario is set as training sets its draws (fatjax.runs.batch.replace on the
    built params): the response equals that rollout, a scalar over a vector key broadcasts, and the
    controller's model stays the config's (unlike a config rebuilt with the values)."""
    import jax.numpy as jnp

    from fatjax.config.load import build
    from fatjax.runs.batch import replace
    from fatjax.sim.rollout import rollout

    cfg = load_config("configs/tune_proposed.toml", overrides={"simulation.duration": 0.3})
    values = {"payload.mass": 2.5, "wall.stiffness": 8000.0, "motor.resistance": 1.5}  # a scalar for the (2,) resistance
    report = {"controller": "proposed", "gains": {"initial": {}, "tuned": {"Kd": [40.0, 40.0]}}}
    init, tuned = responses(cfg, report, values)
    params, static = build(cfg)
    want = rollout(replace(params, {k: jnp.asarray(v) for k, v in values.items()}), static).metrics.mse_task
    assert init.mse_task == pytest.approx(float(want), rel=1e-12)
    want_t = rollout(replace(params, {**{k: jnp.asarray(v) for k, v in values.items()}, "proposed.Kd": jnp.asarray([40.0, 40.0])}),
                     static).metrics.mse_task
    assert tuned.mse_task == pytest.approx(float(want_t), rel=1e-12)
    assert init.mse_task != pytest.approx(responses(cfg, report)[0].mse_task, rel=1e-6)  # the values changed the run
    assert init.limit is None  # no "voltage_limit" in this report: no limit line
    path = compare_figure([cfg], parse_distributions({"payload.mass": {"kind": "uniform", "low": 2.0, "high": 3.0}}, where="tune.dist"),
                          [report], tmp_path / "compare.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_response_figure_writes_a_png(tmp_path):
    t = np.linspace(0.0, 1.0, 50)
    h = np.stack([np.cos(t), np.sin(t)], axis=1)

    def run(label, scale, limit):
        controller, gains = label.split()
        traj = {"t": t, "h": h, "h_target": h + scale, "force": np.stack([scale * t, 0 * t], 1),
                "voltage": np.stack([1 + t, 2 + t], 1), "payload_on": (t > 0.5)}
        return Response(controller, gains, traj, float(scale**2), limit)

    path = response_figure([run("proposed initial", 0.01, 5.0), run("proposed tuned", 0.001, 5.0),
                            run("standard initial", 0.02, None), run("standard tuned", 0.002, None)],
                           "a title", tmp_path / "compare.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _job_dir(path, cfg, report_extra=None):
    """A finished job's directory as `fatjax-tune plot` reads it: report.json with the config's tables."""
    import json

    path.mkdir()
    kp = list(cfg["proposed"]["Kp"])
    report = {"controller": "proposed", "config": str(cfg.source), "config_tables": cfg.to_dict(),
              "gains": {"initial": {"Kp": kp}, "tuned": {"Kp": [1.5 * k for k in kp]}},
              "voltage_limit": {"setting": "initial", "effort": "peak", "margin": 1.0}, **(report_extra or {})}
    (path / "report.json").write_text(json.dumps(report))
    return path


@pytest.mark.slow  # two 0.2 s rollouts' compiles (11 s); the fast tier keeps plot's refusals and the figure's parts
def test_plot_draws_a_jobs_responses_from_its_report_as_it_ran(tmp_path, monkeypatch, capsys):
    """fatjax-tune plot DIR: response.png from report.json, the config rebuilt from its "config_tables"
    (so the job's --set overrides hold: here a 0.3 s run, where the file says 2 s) on the typical scenario
    of its [tune.dist]; a compare run's directory redraws compare.png."""
    import json

    import tuning.figures as fig
    from tuning.cli import main as tune_main

    cfg = load_config("configs/tune_proposed.toml", overrides={"simulation.duration": 0.3})
    seen = []
    real = fig.response_figure
    monkeypatch.setattr(fig, "response_figure", lambda runs, title, path: (seen.append((runs, title)), real(runs, title, path))[1])
    job = _job_dir(tmp_path / "job", cfg)
    assert tune_main(["plot", str(job)]) == 0
    assert (job / "response.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    runs, title = seen[-1]
    assert [r.label for r in runs] == ["proposed initial", "proposed tuned"]
    assert runs[1].mse_task != pytest.approx(runs[0].mse_task, rel=1e-6)  # the tuned gains ran, not the initial twice
    assert runs[0].traj["t"][-1] <= 0.3 + 1e-12  # the report's tables, not the file's 2 s
    assert "payload.mass = 2," in title  # the midpoint of tune_proposed's 0-4 kg
    cmp_dir = _job_dir(tmp_path / "cmp", cfg)  # a compare run's directory: compare.json wins over a report.json beside it
    report = json.loads((cmp_dir / "report.json").read_text())
    (cmp_dir / "compare.json").write_text(json.dumps([report]))
    assert tune_main(["plot", str(cmp_dir)]) == 0
    assert (cmp_dir / "compare.png").is_file() and not (cmp_dir / "response.png").exists()
    old = _job_dir(tmp_path / "old", cfg)  # a report from before config_tables: the config file, said so
    report = json.loads((old / "report.json").read_text())
    del report["config_tables"]
    (old / "report.json").write_text(json.dumps(report))
    seen.clear()
    capsys.readouterr()
    assert tune_main(["plot", str(old)]) == 0
    assert seen[-1][0][0].traj["t"][-1] > 0.3  # the file's 2 s, not the job's 0.3 s
    assert "has no config_tables" in capsys.readouterr().err


def _no_rollout(*_):
    raise AssertionError("a rollout ran before the bad input was refused")


@pytest.mark.parametrize("case, needle", [
    ("missing", "is not a directory"),
    ("empty", "neither report.json"),
    ("garbled", "not readable JSON"),
    ("no-gains", "missing gains"),
    ("bad-tables", "simulation.duration"),
    ("other-controller", "runs the standard controller"),
    ("empty-list", "holds no report"),
    ("gain-not-a-number", "proposed.Kp: expected a number"),
    ("unknown-gain", "proposed.Kq"),
    ("gains-a-list", "gains.initial: expected a table"),
    ("limit-a-number", "voltage_limit: expected a table"),
    ("limit-bad-setting", "voltage_limit.setting"),
    ("null-required", "tune.dist.payload.mass.low: missing"),
    ("figure-is-a-dir", "is a directory"),
    ("gain-nan", "gains.tuned.Kp: expected positive finite numbers"),
    ("gain-negative", "gains.initial.Kp: expected positive finite numbers"),
    ("margin-beyond-float", "voltage_limit.margin"),
])
def test_plot_refuses_what_it_cannot_draw_in_one_line(tmp_path, capsys, monkeypatch, case, needle):
    import json

    from tuning.cli import main as tune_main

    cfg = load_config("configs/tune_proposed.toml", overrides={"simulation.duration": 0.3})
    d = tmp_path / "d"
    if case == "empty":
        d.mkdir()
    elif case == "garbled":
        d.mkdir()
        (d / "report.json").write_text("{not json")
    elif case != "missing":
        _job_dir(d, cfg)
        report = json.loads((d / "report.json").read_text())
        if case == "no-gains":
            del report["gains"]
        elif case == "bad-tables":
            report["config_tables"]["simulation"]["duration"] = -1.0
        elif case == "other-controller":
            report["config_tables"]["controller"]["kind"] = "standard"
        elif case == "gain-not-a-number":
            report["gains"]["tuned"]["Kp"] = "fast"
        elif case == "unknown-gain":
            report["gains"]["tuned"] = {"Kq": 1.0}
        elif case == "gains-a-list":
            report["gains"]["initial"] = [1.0]
        elif case == "limit-a-number":
            report["voltage_limit"] = 480.0
        elif case == "limit-bad-setting":
            report["voltage_limit"]["setting"] = "lots"
        elif case == "null-required":
            report["config_tables"]["tune"]["dist"]["payload.mass"]["low"] = None
        elif case == "figure-is-a-dir":
            (d / "response.png").mkdir()
        elif case == "gain-nan":
            report["gains"]["tuned"]["Kp"] = [float("nan"), 1.0]  # json writes NaN, and reads it back
        elif case == "gain-negative":
            report["gains"]["initial"]["Kp"] = -5.0
        elif case == "margin-beyond-float":
            report["voltage_limit"]["margin"] = 10**400
        (d / "report.json").write_text(json.dumps(report) if case != "empty-list" else "[]")
    monkeypatch.setattr("fatjax.sim.rollout.rollout", _no_rollout)  # every refusal comes before a rollout
    assert tune_main(["plot", str(d)]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.count("\n") == 1, err
    assert case == "figure-is-a-dir" or not (tmp_path / "d" / "response.png").exists()


@pytest.mark.slow
def test_a_real_jobs_report_carries_the_config_it_ran_and_plot_draws_it(tmp_path):
    """write_outputs puts the validated config, overrides in, into report.json ("config_tables"); it
    survives JSON and validation unchanged, and fatjax-tune plot draws that job."""
    import json

    from cases import short_tune

    from fatjax.config.load import validate
    from tuning.cli import main as tune_main
    from tuning.report import write_outputs
    from tuning.train import train

    cfg = short_tune(**{"tune.iterations": 2, "payload.t_on": 0.02})
    out = tmp_path / "job"
    out.mkdir()
    (out / "response.png").write_bytes(b"an earlier job's figure")
    write_outputs(train(cfg, out, progress=False), out)
    assert not (out / "response.png").exists()  # stale once the job's results are rewritten
    assert (out / "loss_curve.png").is_file()  # removed last, after every output
    tables = json.loads((out / "report.json").read_text())["config_tables"]
    assert validate(tables, "report").to_dict() == cfg.to_dict()
    assert tune_main(["plot", str(out)]) == 0 and (out / "response.png").is_file()
