"""`fatjax convergence`: the grid-accuracy table, and its bad input (one line, exit 2, before any work)."""

import pytest

from fatjax.cli.main import main


@pytest.mark.parametrize(
    "argv,key",
    [
        (["configs/circle.toml", "--dt-max", "abc"], "--dt-max"),
        (["configs/circle.toml", "--growth", "-1"], "--growth"),
        (["configs/circle.toml", "--set", "simulation.dt_mx=1e-3"], "simulation.dt_mx"),
        (["configs/no_such.toml"], "no_such.toml"),
    ],
)
def test_bad_input_is_one_line(argv, key, capsys):
    assert main(["convergence", *argv]) == 2
    out, err = capsys.readouterr()
    assert err.count("\n") == 1 and key in err and "Traceback" not in err and out == ""


@pytest.mark.slow
def test_table_lists_every_grid_and_flags_the_unstable_one(capsys):
    argv = ["convergence", "configs/circle.toml", "--set", "simulation.duration=0.02", "--dt-max", "5e-4,5e-3", "--growth", "1.1",
            "--uniform", "1e-4"]
    assert main(argv) == 0
    out = capsys.readouterr().out.splitlines()
    rows = {line.split("  ")[0].strip(): line for line in out[2:]}
    assert set(rows) == {"the config's grid", "graded dt_max 0.0005", "graded dt_max 0.005", "graded growth 1.1", "uniform dt 0.0001"}
    assert "beyond the rk4 stability limit" in rows["graded dt_max 0.005"]  # refused by the config check, not run
    for label in ("the config's grid", "graded dt_max 0.0005", "uniform dt 0.0001"):
        errs = [float(x) for x in rows[label].split()[-2:]]
        assert all(0 <= e < 1e-2 for e in errs), rows[label]
