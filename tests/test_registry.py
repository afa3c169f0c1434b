"""The controller registry (fatjax/controllers/registry.py): every registered controller is
complete, a new one is one file plus one registry line, and the nominal baseline runs through
simulate, sweep, tune and reproduce's loaders."""

import sys
import textwrap

import numpy as np
import pytest

from fatjax import build, load_config, replace, rollout
from fatjax.cli.main import main as fatjax_main
from fatjax.config import load as config
from fatjax.controllers import registry
from fatjax.runs.batch import batchable
from fatjax.util.schema import ConfigError


# One controller in the fast tier (each case compiles its own rollout); all of them in the full run.
@pytest.mark.parametrize("name", [n if n == "proposed" else pytest.param(n, marks=pytest.mark.slow) for n in registry.names()])
def test_every_registered_controller_is_complete(name):
    spec = registry.get(name)
    assert spec.name == name and spec.summary
    assert set(spec.options) <= set(spec.table)
    assert spec.tunable and set(spec.default_tuned) <= set(spec.tunable) <= set(spec.table) - set(spec.options)
    assert 0.0 < spec.dt_max_share < 1.0
    assert set(spec.estimates) <= {"xi", "f"}
    cfg = load_config("configs/circle.toml", {"controller.kind": name, "simulation.duration": 0.01})
    lam = spec.modes(cfg)
    assert lam and all(v > 0 for v, _ in lam)
    params, static = build(cfg, save_every=0)
    assert isinstance(params.controller.gains, spec.gains) and static.controller == name
    for key in spec.tunable:  # every tunable gain is a leaf of the gains, sized as its table entry
        np.testing.assert_array_equal(np.asarray(getattr(params.controller.gains, key)), np.asarray(cfg[name][key]))
    m = rollout(params, static).metrics
    assert not m.diverged and np.isfinite(float(m.mse_task))


def test_unregistered_controller_is_one_line_naming_the_key(capsys):
    with pytest.raises(ConfigError, match=r"^controller\.kind: 'pid' is not a registered controller \(registered: proposed, standard, nominal\)"):
        load_config("configs/circle.toml", {"controller.kind": "pid"})
    assert fatjax_main(["simulate", "configs/circle.toml", "--set", "controller.kind=pid"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "controller.kind" in err and "nominal" in err


# A complete new controller, as a user writes it: one module ...
TASK_PD = '''
"""Task-space PD through J^T with a P current loop (a registry test's controller)."""
from typing import NamedTuple

from jax import Array

from fatjax.physics import arm
from fatjax.controllers.base import Controller, ControllerDef, ControlOutput, current_loop_modes
from fatjax.util.schema import vector


class Gains(NamedTuple):
    Kp: Array
    Kd: Array
    Kc: Array


def make(n, options):
    def init(params, inputs):
        return ()

    def step(params, state, inputs):
        g, m, d = params.gains, inputs.meas, inputs.ref.desired
        jac = arm.jacobian(params.model.link_lengths, m.q)
        i_d = arm.matvec_t(jac, g.Kp * (d.pos - m.h) - g.Kd * m.hd) / params.model.torque_constant
        u = g.Kc * (i_d - m.current)
        return (), ControlOutput(u, i_d, d.pos, d.pos, 0.0 * u, 0.0 * u)

    return Controller("task_pd", init, step, num_weights=0)


CONTROLLER = ControllerDef(
    name="task_pd", summary="task-space PD (test)", gains=Gains, make=make,
    table={"Kp": vector([400.0, 400.0]), "Kd": vector([40.0, 40.0]), "Kc": vector([50.0, 50.0])},
    tunable=("Kp", "Kd", "Kc"), default_tuned=("Kp", "Kd"), dt_max_share=0.5,
    modes=lambda cfg: current_loop_modes(cfg, cfg["task_pd"]["Kc"]),
)
'''


def test_a_new_controller_is_one_file_and_one_registry_line(tmp_path, monkeypatch):
    (tmp_path / "task_pd.py").write_text(textwrap.dedent(TASK_PD))
    monkeypatch.syspath_prepend(str(tmp_path))
    registry.register("task_pd", "task_pd")  # ... and one registry line (here at run time)
    try:
        cfg = load_config("configs/circle.toml", {"controller.kind": "task_pd", "task_pd.Kp": [300.0, 300.0], "simulation.duration": 0.05})
        params, static = build(cfg, save_every=0)
        m = rollout(params, static).metrics
        assert not m.diverged and 0 < float(m.mse_task) < 1.0
        # its gains are config keys everywhere: fatjax.replace, batches, sweeps
        stiffer = rollout(replace(params, {"task_pd.Kp": [900.0, 900.0]}), static).metrics
        assert float(stiffer.mse_task) != float(m.mse_task)
        assert "task_pd.Kd" in batchable()
        from fatjax.config.reference import render
        from tuning.spec import parse_tune

        assert "## [task_pd]" in render() and "`task_pd.Kp`" in render()
        tune = load_config("configs/tune_nominal.toml", {"controller.kind": "task_pd", "tune.gains": ["Kp", "Kc"], "tune.bounds": {}})
        assert parse_tune(tune).gains == ("Kp", "Kc")
        with pytest.raises(ConfigError, match="tune.gains: 'Kp2' is not a tunable gain of the task_pd controller"):
            parse_tune(tune.with_values({"tune.gains": ["Kp2"]}))
    finally:
        registry.unregister("task_pd")
        sys.modules.pop("task_pd", None)
    with pytest.raises(ConfigError, match="controller.kind"):
        load_config("configs/circle.toml", {"controller.kind": "task_pd"})
    assert "task_pd.Kd" not in batchable()


@pytest.mark.slow
def test_nominal_runs_through_simulate_sweep_and_tune(tmp_path, capsys):
    """The commands on the nominal baseline, cheaply: simulate without figures, a sweep of 8,
    the tuner with random search (its gradient is checked in tests/test_nominal.py); forward Euler
    on a 0.05 s horizon (the commands are under test, not the integrator: a quarter of the compile)."""
    from tuning.cli import main as tune_main

    euler = ["--set", 'simulation.integrator="euler"']
    assert fatjax_main(["simulate", "configs/circle.toml", "--set", "controller.kind=nominal", "--set", "simulation.duration=0.05", *euler]) == 0
    assert "mse_task" in capsys.readouterr().out
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(f'include = "{(config.Path.cwd() / "configs/sweep.toml").as_posix()}"\n[simulation]\nduration = 0.05\n'
                     'integrator = "euler"\n[sweep]\nsamples = 8\nchunk = 8\ncontrollers = ["nominal"]\n')
    assert fatjax_main(["sweep", str(sweep), "--out", str(tmp_path / "sw"), "--no-plots"]) == 0
    assert "nominal: 8 scenarios" in capsys.readouterr().out
    rc = tune_main(["configs/tune_nominal.toml", "--out", str(tmp_path / "tune"), "--set", "simulation.duration=0.05", *euler,
                    "--set", 'tune.method="random"', "--set", "tune.iterations=2", "--set", "tune.batch=2",
                    "--set", "tune.train_samples=2", "--set", "tune.validation_samples=2", "--set", "tune.validate_every=1",
                    "--set", "tune.checkpoint_every=1", "--set", "tune.random={population=2}"])
    assert rc == 0 and (tmp_path / "tune" / "report.json").is_file()
    from fatjax.studies.reproduce import load_cases

    assert {c.controller for c in load_cases()} == set(registry.names())


def test_gains_of_a_controller_that_does_not_run_exit_2(capsys):
    for argv in (["simulate", "configs/circle.toml", "--set", "controller.kind=nominal", "--set", "proposed.Kp=[900.0, 900.0]"],
                 ["sweep", "configs/sweep.toml", "--set", "nominal.Kc=[50.0, 50.0]"]):
        assert fatjax_main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "does not run here" in err and "registered: proposed, standard, nominal" in err, err
    assert "(running: proposed, standard;" in err  # the sweep's controllers


def test_tune_compare_accepts_a_gain_of_either_controller_and_refuses_others(tmp_path, capsys):
    from tuning.cli import main as tune_main

    base = ["compare", "configs/tune_proposed.toml", "configs/tune_nominal.toml", "--out", str(tmp_path / "c")]
    assert tune_main([*base, "--set", "proposed.Kp=[900.0, 900.0]", "--set", "tune.iterations=0"]) == 2
    assert "tune.iterations" in capsys.readouterr().err  # past the override check, stopped by the next one
    assert tune_main([*base, "--set", "standard.Kd=[20.0, 20.0]"]) == 2
    err = capsys.readouterr().err
    assert "standard.Kd" in err and "does not run here (running: proposed, nominal" in err
    assert not (tmp_path / "c").exists()
