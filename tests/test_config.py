import subprocess
import sys

import pytest

from fatjax.config.load import ConfigError, build, load_config, parse_override

BAD = [
    ({"robot.link_lenghts": [0.75, 0.75]}, "robot.link_lenghts: unknown key; did you mean 'link_lengths'"),
    ({"robots.link_lengths": [0.75, 0.75]}, "[robots]: unknown table; did you mean 'robot'"),
    ({"proposed.Kp": "fast"}, "proposed.Kp: expected an array of 2 numbers"),
    ({"proposed.Kp": [1200.0]}, "proposed.Kp: expected 2 entries"),
    ({"proposed.lyapunov_q": [1.0, 1.0]}, "proposed.lyapunov_q: expected 4 entries"),
    ({"robot.link_masses": [0.5, 0.0]}, "robot.link_masses: must be positive"),
    ({"robot.link_lengths": [0.75, -0.75]}, "robot.link_lengths: must be positive"),
    ({"robot.link_inertias": [0.0234, -1.0]}, "robot.link_inertias: must be positive"),
    ({"motor.inductance": [0.0, 0.025]}, "motor.inductance: must be positive"),
    ({"motor.resistance": [1.0, -1.0]}, "motor.resistance: must be positive"),
    ({"proposed.Kd": [70.0, 0.0]}, "proposed.Kd: must be positive"),
    ({"proposed.gamma_f": 0.0}, "proposed.gamma_f: must be positive"),
    ({"standard.qf": -1.0}, "standard.qf: must be positive"),
    ({"simulation.duration": 0.0}, "simulation.duration: must be positive"),
    ({"simulation.dt": -1e-4}, "simulation.dt: must be positive"),
    ({"simulation.dt": 2e-3}, "simulation.dt: 0.002 s is beyond the rk4 stability limit"),
    ({"payload.t_on": 1.5, "payload.t_off": 0.8}, "payload.t_off: 0.8 is before payload.t_on 1.5"),
    ({"payload.mass": -4.0}, "payload.mass: must be non-negative"),
    ({"trajectory.center": [1.5, 1.0]}, "trajectory.center / trajectory.radius: the path leaves the reachable workspace"),
    ({"trajectory.radius": 100.0}, "trajectory.center / trajectory.radius: the path leaves the reachable workspace"),
    ({"trajectory.center": [0.8, 1.0235]}, "trajectory.center / trajectory.radius: the path comes within the singularity margin"),
    ({"trajectory.period": 1e-300}, "trajectory.period: 1e-300 is outside the plausible range"),
    ({"impedance.inertia": [1e-300, 1e-300]}, "impedance.inertia: [1e-300, 1e-300] is outside the plausible range"),
    ({"simulation.duration": 5e-7}, "simulation.duration: 5e-07 s is shorter than simulation.dt_min 1e-06 s"),
    ({"simulation.dt_min": 0.5}, "simulation.dt_min: 0.5 s exceeds the stable step"),
    ({"trajectory.start": [2.0, 0.0]}, "trajectory.start: the path leaves the reachable workspace"),
    ({"trajectory.kind": "triangle"}, "trajectory.kind: 'triangle' is not one of circle, square, hold"),
    ({"controller.kind": "standart"}, "controller.kind: 'standart' is not a registered controller (registered: proposed, standard, nominal); did you mean 'standard'"),
    ({"proposed.basis_terms": 10}, "proposed.basis_terms: must be a positive odd integer"),
    ({"proposed.basis_terms": 11.0}, "proposed.basis_terms: expected an integer"),
]


@pytest.mark.parametrize("over, message", BAD, ids=[next(iter(o)) for o, _ in BAD])
def test_bad_config_names_the_key(over, message):
    with pytest.raises(ConfigError) as err:
        load_config("configs/circle.toml", over)
    text = str(err.value)
    assert message in text
    assert "\n" not in text


def test_shipped_config_equals_defaults():
    assert load_config("configs/circle.toml").to_dict() == load_config(None).to_dict()


def test_overrides_are_toml_literals():
    assert parse_override("proposed.Kp=[900.0,900.0]") == ("proposed.Kp", [900.0, 900.0])
    assert parse_override("proposed.reference=exact") == ("proposed.reference", "exact")
    cfg = load_config("configs/circle.toml", ["proposed.Kp=[900.0, 900.0]", "proposed.reference='exact'"])
    params, static = build(cfg)
    assert params.controller.gains.Kp.tolist() == [900.0, 900.0]
    assert dict(static.options)["reference"] == "exact"


def test_a_subtable_key_of_an_owned_table_is_overridden_alone():
    # --set tune.lbfgsb.starts=4 replaces that key; the subtable's other keys keep the file's values
    # (an included table, by contrast, is replaced whole).
    assert parse_override("tune.lbfgsb.starts=4") == ("tune.lbfgsb.starts", 4)
    base = load_config("configs/tune_standard.toml")["tune"]["lbfgsb"]
    cfg = load_config("configs/tune_standard.toml", ["tune.lbfgsb.starts=4", "tune.cmaes.sigma0=0.3"])
    assert cfg["tune"]["lbfgsb"] == {**base, "starts": 4} and base["starts"] != 4
    assert cfg["tune"]["cmaes"]["sigma0"] == 0.3
    for bad in ("proposed.Kp.x=1", "tune.a.b.c=1", "tune..x=1", "simulation.dt.x=1"):
        with pytest.raises(ConfigError, match="expected TABLE.KEY"):
            load_config("configs/tune_standard.toml", [bad])


def test_include_merges_fragments(tmp_path):
    (tmp_path / "gains.toml").write_text("[proposed]\nKp = [1000.0, 1100.0]\n")
    (tmp_path / "main.toml").write_text('include = "gains.toml"\n[proposed]\nKd = [60.0, 60.0]\n')
    cfg = load_config(tmp_path / "main.toml")
    assert cfg["proposed"]["Kp"] == [1000.0, 1100.0]
    assert cfg["proposed"]["Kd"] == [60.0, 60.0]


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "nope.toml")
    (tmp_path / "bad.toml").write_text("[proposed\nKp = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(tmp_path / "bad.toml")


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["simulate", "configs/circle.toml", "--set", "proposed.Kp=[-1.0,1.0]"], "proposed.Kp: must be positive"),
        pytest.param(["simulate", "configs/circle.toml", "--set", "wall.stifness=10"], "wall.stifness: unknown key; did you mean 'stiffness'", marks=pytest.mark.slow),
        pytest.param(["simulate", "configs/missing.toml"], "no such config file", marks=pytest.mark.slow),
        pytest.param(["simulate", "configs/circle.toml", "--set", "Kp"], "expected TABLE.KEY=VALUE", marks=pytest.mark.slow),
        pytest.param(["simulate"], "the following arguments are required: config", marks=pytest.mark.slow),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(argv, needle):
    proc = subprocess.run([sys.executable, "-m", "fatjax.cli.main", *argv], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert needle in lines[0]
    assert "Traceback" not in proc.stderr


def test_override_of_a_controller_that_does_not_run_is_refused():
    """--set of another controller's gains would do nothing: a ConfigError naming the key and
    the registered controllers; a config file may still spell out every controller's table."""
    with pytest.raises(ConfigError, match=r"^proposed\.Kp: a gain of the proposed controller, which does not run here \(running: nominal; registered: proposed, standard, nominal\)"):
        load_config("configs/circle.toml", {"controller.kind": "nominal", "proposed.Kp": [900.0, 900.0]})
    assert load_config("configs/circle.toml", {"controller.kind": "nominal"})["proposed"]["Kp"] == [1200.0, 1200.0]
    load_config("configs/circle.toml", {"standard.Kd": [20.0, 20.0]}, running=("proposed", "standard"))


def test_overrides_take_numpy_and_jax_values():
    """A mapping of overrides may hold numpy and JAX values, nested in lists too: they are the numbers
    they hold (a float32 scalar its float32 value), as a TOML literal would be."""
    import jax.numpy as jnp
    import numpy as np

    cfg = load_config("configs/circle.toml", {"proposed.Kp": np.array([900.0, 901.0]), "payload.mass": np.float64(2.5),
                                              "robot.link_masses": [np.float32(0.5), jnp.asarray(0.25)], "wall.stiffness": jnp.asarray(4e3)})
    assert cfg["proposed"]["Kp"] == [900.0, 901.0] and cfg["payload"]["mass"] == 2.5
    assert cfg["robot"]["link_masses"] == [0.5, 0.25] and cfg["wall"]["stiffness"] == 4e3

