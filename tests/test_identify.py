"""Plant identification (fatjax.identify, docs/identification.md): bad input through the command
line (exit 2, one line, before any compilation), record and [identify] parsing; recovery from
short synthetic records, the residual Jacobian against central differences, the outputs, the
inertial parameters' unidentifiable combinations and a record from the independent simulator.

The fits compile one program per problem shape (about 8 s on two cores), so every test that
fits is marked slow and the fits share shapes where they can.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest

from fatjax.config.load import ConfigError, load_config
from fatjax.identify.cli import main
from fatjax.identify.data import Record, load_record, write_csv
from fatjax.identify.spec import parse_identify

ROOT = Path(__file__).resolve().parents[1]
CIRCLE = ROOT / "configs" / "circle.toml"

IDENTIFY = """
[identify]
fit = ["robot.link_masses", "motor.resistance", "motor.back_emf"]
channels = ["q", "qd", "current"]
window = 0.1
[identify.noise]
q = 1e-3
qd = 1e-2
current = 1e-2
[identify.initial]
"robot.link_masses" = [0.65, 0.35]
"motor.resistance" = [1.3, 0.7]
"motor.back_emf" = [0.7, 1.3]
"""

_COMPILES: list[str] = []


def _on_event(event: str, duration: float, **kwargs) -> None:
    if "compile" in event:
        _COMPILES.append(event)


jax.monitoring.register_event_duration_secs_listener(_on_event)


def _config(tmp_path: Path, identify: str = IDENTIFY, duration: float = 0.5, name: str = "id.toml") -> Path:
    path = tmp_path / name
    path.write_text(f'include = ["{CIRCLE}"]\n[simulation]\nduration = {duration}\n{identify}')
    return path


def _tiny_record(n: int = 2, samples: int = 40, dt: float = 1e-3) -> dict[str, np.ndarray]:
    t = np.arange(samples) * dt
    one = np.ones((samples, n))
    return {"t": t, "q": 0.5 * one, "qd": 0.0 * one, "current": 0.1 * one, "voltage": one, "force": 0.0 * one}


# ----------------------------------------------------------------------------- bad input (fast)
def _run_bad(tmp_path: Path, capsys, config: Path, data: Path) -> str:
    before = len(_COMPILES)
    start = time.perf_counter()
    rc = main([str(config), "--data", str(data), "--out", str(tmp_path / "out")])
    elapsed = time.perf_counter() - start
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    assert len(_COMPILES) == before, f"compiled before reporting: {err}"
    assert elapsed < 2.0
    assert not (tmp_path / "out").exists()
    return err


def _npz(tmp_path: Path, name: str = "rec.npz", **over) -> Path:
    rec = _tiny_record()
    rec.update(over)
    rec = {k: v for k, v in rec.items() if v is not None}
    path = tmp_path / name
    np.savez(path, **rec)
    return path


DATA_CASES = {
    "missing": (dict(current=None), "missing channel 'current'"),
    "width": (dict(q=np.zeros((40, 3))), "channel 'q' has shape (40, 3); expected (N, 2)"),
    "order": (dict(t=np.r_[np.arange(20), 19.0, np.arange(21, 40)] * 1e-3), "row 20: time t"),
}


@pytest.mark.parametrize("case", sorted(DATA_CASES))
def test_bad_npz_record_exits_2_before_compiling(tmp_path, capsys, case):
    over, message = DATA_CASES[case]
    err = _run_bad(tmp_path, capsys, _config(tmp_path), _npz(tmp_path, **over))
    assert message in err
    assert "rec.npz" in err


def test_nan_sample_names_row_and_channel(tmp_path, capsys):
    rec = _tiny_record()
    rec["qd"][17, 1] = np.nan
    csv = tmp_path / "rec.csv"
    write_csv(csv, rec["t"], {k: v for k, v in rec.items() if k != "t"})
    err = _run_bad(tmp_path, capsys, _config(tmp_path), csv)
    assert "rec.csv: row 19: qd[1] is nan" in err  # sample 17 is line 19 of the file (header on line 1)


@pytest.mark.parametrize("header, message", [
    ("t,q1,q2,q3,qd1,qd2,I1,I2,u1,u2", "unknown column 'q3' (the arm has 2 joints"),
    ("t,q1,q2,qd1,qd2,I1,I2,u1,u2,volts", "unknown column 'volts'"),
    ("t,q1,qd1,qd2,I1,I2,u1,u2", "channel 'q' needs columns q1, q2; missing q2"),
    ("q1,q2,qd1,qd2,I1,I2,u1,u2", "no time column t; set identify.rate"),
])
def test_bad_csv_columns(tmp_path, capsys, header, message):
    cols = header.split(",")
    rows = [",".join("0.001" if c == "t" else "0.0" for c in cols)] * 3
    csv = tmp_path / "rec.csv"
    csv.write_text("\n".join([header, *rows]) + "\n")
    assert message in _run_bad(tmp_path, capsys, _config(tmp_path), csv)


IDENTIFY_CASES = {
    "unknown key": ('fit = ["robot.link_mass"]', "identify.fit: 'robot.link_mass' is not a config key; did you mean 'robot.link_masses'?"),
    "static key": ('fit = ["proposed.basis_terms"]', "'proposed.basis_terms' is static"),
    "gain": ('fit = ["proposed.Kp"]', "'proposed.Kp' is not a plant constant"),
    "switch time": ('fit = ["payload.t_on"]', "'payload.t_on' is a switching time"),
    "zero value": ('fit = ["payload.mass"]', "payload.mass = 0 in the config"),
    "bounds": ('fit = ["motor.resistance"]\n[identify.bounds]\n"motor.resistance" = [1.5, 3.0]',
               "identify.bounds.motor.resistance: [1.5, 3] does not contain the initial value 1 of motor.resistance[0]"),
    "initial outside": ('fit = ["wall.stiffness"]\n[identify.initial]\n"wall.stiffness" = 1e6', "does not contain the initial value 1e+06"),
    "channel": ('fit = ["wall.stiffness"]\nchannels = ["q", "voltage"]', "voltage is the replay's input"),
    "table key": ('fit = ["wall.stiffness"]\nwindows = 0.1', "identify.windows: unknown key; did you mean 'window'?"),
    "noise length": ('fit = ["wall.stiffness"]\n[identify.noise]\nq = [1e-3, 1e-3, 1e-3]', "identify.noise.q: expected 2 values"),
    "short window": ('fit = ["wall.stiffness"]\nwindow = 0.002', "identify.window: window 0"),
    "tiny window": ('fit = ["wall.stiffness"]\nwindow = 1e-12', "identify.window: 1e-12 s cuts"),
    "subnormal window": ('fit = ["wall.stiffness"]\nwindow = 5e-324', "into inf windows"),
    "tiny max_step": ('fit = ["wall.stiffness"]\nwindow = 0.02\nmax_step = 1e-9', "identify.max_step: the record's longest interval 0.001 s needs RK4 sub-steps"),
}


@pytest.mark.parametrize("case", sorted(IDENTIFY_CASES))
def test_bad_identify_table_exits_2_before_compiling(tmp_path, capsys, case):
    table, message = IDENTIFY_CASES[case]
    err = _run_bad(tmp_path, capsys, _config(tmp_path, f"[identify]\n{table}\n"), _npz(tmp_path))
    assert message in err


@pytest.mark.slow
def test_a_record_the_model_cannot_replay_is_one_line(tmp_path, capsys):
    """Finite but absurd samples (q x 1e300): the residuals are not finite at the initial parameters. One
    line and exit 2 (the covariance's eigen-solve raised a LinAlgError traceback before), no outputs."""
    rec = _tiny_record()
    rec["q"] = rec["q"] * 1e300
    data = tmp_path / "absurd.npz"
    np.savez(data, **rec)
    cfg = _config(tmp_path, '[identify]\nfit = ["wall.stiffness"]\nwindow = 0.01\n')
    rc = main([str(cfg), "--data", str(data), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err[-1].startswith("fatjax-identify: error: identify: the residuals against the record are not finite at the initial parameters"), err
    assert not any("Traceback" in line for line in err)
    assert not (tmp_path / "out" / "report.json").exists()


def test_bad_input_from_a_real_command_line(tmp_path):
    """The console path (python -m): one line on stderr, exit 2, no traceback."""
    proc = subprocess.run(
        [sys.executable, "-m", "fatjax.identify", str(_config(tmp_path)), "--data", str(tmp_path / "none.npz"), "--out", str(tmp_path / "o")],
        capture_output=True, text=True, cwd=ROOT, timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"fatjax-identify: error: --data: {str(tmp_path / 'none.npz')!r}: no such file"]


def test_spec_defaults_and_entries(tmp_path):
    spec = parse_identify(load_config(_config(tmp_path)))
    assert spec.names == ("robot.link_masses[0]", "robot.link_masses[1]", "motor.resistance[0]", "motor.resistance[1]",
                          "motor.back_emf[0]", "motor.back_emf[1]")
    np.testing.assert_allclose(spec.initial, [0.65, 0.35, 1.3, 0.7, 0.7, 1.3])
    np.testing.assert_allclose(spec.lower, spec.config_values / 10)  # default bounds: a factor 10 either side
    assert spec.window == 0.1 and spec.free_initial and spec.voltage == "linear"
    with pytest.raises(ConfigError, match=r"\[identify\]: .* has no \[identify\] table"):
        parse_identify(load_config(CIRCLE))


def test_graded_times_accepted_and_rate_checked(tmp_path):
    rec = _tiny_record()
    rec["t"] = np.cumsum(np.r_[0.0, np.geomspace(1e-6, 1e-3, 39)])  # graded, strictly increasing
    path = tmp_path / "g.npz"
    np.savez(path, **rec)
    r = load_record(path, 2, ("q", "qd", "current", "voltage"))
    assert isinstance(r, Record) and r.t.size == 40
    with pytest.raises(ConfigError, match="does not match identify.rate"):
        load_record(path, 2, ("q",), rate=1000.0)


# ----------------------------------------------------------------------------- fits (slow)
@pytest.fixture(scope="module")
def record(tmp_path_factory):
    """The paper's circle for 0.5 s (contact from 0.33 s), recorded on the graded grid."""
    from fatjax.runs.simulate import simulate

    tmp = tmp_path_factory.mktemp("identify")
    cfg_path = _config(tmp)
    traj = simulate(load_config(cfg_path)).trajectory
    path = tmp / "trajectory.npz"
    np.savez(path, **traj)
    return cfg_path, path


def _fit(cfg_path: Path, rec: Record, noise: dict | None = None):
    from fatjax.identify.run import identify, make_problem

    cfg = load_config(cfg_path)
    spec = parse_identify(cfg)
    if noise is not None:
        spec = spec.with_noise(noise)
    return spec, identify(make_problem(cfg, spec, rec))


def _load(path: Path) -> Record:
    return load_record(path, 2, ("q", "qd", "current", "voltage"))


@pytest.mark.slow
def test_noise_free_recovery(record):
    cfg_path, path = record
    spec, ident = _fit(cfg_path, _load(path))
    err = ident.fitted / spec.config_values - 1.0
    assert np.all(np.abs(spec.initial / spec.config_values - 1.0) >= 0.3 - 1e-12)  # started 30% off
    assert np.max(np.abs(err)) < 2e-3, err  # only the replay's model error (voltage interpolation) is left
    assert ident.fit.cost < 1e-4 * ident.fit.history[0]["cost"]
    assert ident.unc.identified.all()


@pytest.mark.slow
def test_noisy_recovery_within_reported_errors(record):
    from fatjax.identify.cli import _noisy, _rms_noise

    cfg_path, path = record
    clean = _load(path)
    sig = _rms_noise({c: clean.channels[c] for c in ("q", "qd", "current")}, 0.01)
    spec, ident = _fit(cfg_path, _noisy(clean, sig, np.random.default_rng(3)), noise=sig)
    err = ident.fitted - spec.config_values
    assert 0.9 < np.sqrt(ident.unc.s2) < 1.1  # the stated noise is the added noise
    assert np.all(np.abs(err) < 4.0 * ident.unc.se), (err, ident.unc.se)
    assert np.all(ident.unc.se / spec.config_values < 0.02)  # a 0.5 s record still pins them to ~1%
    r_err = np.abs(err[2:] / spec.config_values[2:])
    assert np.all(r_err < 0.01), r_err  # motor R and Kb within 1%


@pytest.mark.slow
def test_jacobian_matches_central_differences(record):
    import jax.numpy as jnp

    from fatjax.identify.fit import residuals, residuals_and_jacobian, to_z
    from fatjax.identify.run import make_problem

    cfg_path, path = record
    cfg = load_config(cfg_path)
    spec = parse_identify(cfg)
    prob = make_problem(cfg, spec, _load(path))
    st, data = prob.structure, prob.data
    z = to_z(spec.initial, spec.lower, spec.upper)
    X = prob.windows.x0 * 1.01
    _, jz, jx = (np.asarray(a) for a in residuals_and_jacobian(st, data, jnp.asarray(z), jnp.asarray(X)))

    def res(zz, XX):
        return np.asarray(residuals(st, data, jnp.asarray(zz), jnp.asarray(XX)))

    eps = 1e-6
    for i in range(z.size):
        dz = np.zeros_like(z)
        dz[i] = eps
        fd = (res(z + dz, X) - res(z - dz, X)) / (2 * eps)
        np.testing.assert_allclose(jz[..., i], fd, rtol=0, atol=1e-5 * np.max(np.abs(fd)))
    for m in (0, 3, 5):  # q1, qd2, I2 of every window's initial state
        dX = np.zeros_like(X)
        dX[:, m] = eps
        fd = (res(z, X + dX) - res(z, X - dX)) / (2 * eps)
        np.testing.assert_allclose(jx[..., m], fd, rtol=0, atol=1e-5 * np.max(np.abs(fd)))


@pytest.mark.slow
def test_cli_writes_outputs(record, tmp_path, capsys):
    cfg_path, path = record
    out = tmp_path / "out"
    assert main([str(cfg_path), "--data", str(path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "iter   1  cost" in printed and "total wall time" in printed
    for name in ("fitted.toml", "report.md", "report.json", "residuals.png"):
        assert (out / name).stat().st_size > 0
    fitted = tomllib.loads((out / "fitted.toml").read_text())
    report = json.loads((out / "report.json").read_text())
    got = dict(zip([p["name"] for p in report["parameters"]], [p["fitted"] for p in report["parameters"]], strict=True))
    np.testing.assert_allclose(fitted["robot"]["link_masses"], [got["robot.link_masses[0]"], got["robot.link_masses[1]"]], rtol=1e-10)
    assert set(report) >= {"singular_values", "residual_rms", "unidentified_combinations", "timing", "covariance_log"}
    # the covariance of log p that [tune.dist] kind = "identified" draws from: its diagonal is the
    # reported relative standard errors squared, and it is symmetric positive semi-definite
    cov = np.asarray(report["covariance_log"])
    se = np.asarray([p["relative_standard_error"] for p in report["parameters"]], float)
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), se, rtol=1e-12)
    np.testing.assert_allclose(cov, cov.T, rtol=0, atol=1e-15 * np.max(np.abs(cov)))
    assert np.min(np.linalg.eigvalsh(cov)) >= -1e-12 * np.max(np.abs(cov))
    # ... and a tuning job can draw its plants from it (tests/test_sweep.py checks the draws' statistics)
    from fatjax.studies.sweep import parse_distributions, sample

    dists = parse_distributions({k: {"kind": "identified", "report": str(out / "report.json")}
                                 for k in ("robot.link_masses", "motor.resistance")}, where="tune.dist")
    draws = sample(dists, 4, 0)
    assert draws["robot.link_masses"].shape == (4, 2) and np.all(draws["motor.resistance"] > 0)
    # the fragment can be included in a config
    inc = tmp_path / "with_fit.toml"
    inc.write_text(f'include = ["{CIRCLE}", "{out / "fitted.toml"}"]\n')
    assert load_config(inc)["motor"]["resistance"] == fitted["motor"]["resistance"]


@pytest.mark.slow
def test_inertial_parameters_only_identifiable_in_combinations(record, tmp_path):
    """m, lc and I of both links enter the 2-link dynamics through 4 base parameters
    (m1 lc1^2 + I1 + m2 l1^2, m2 lc2^2 + I2, m2 lc2, m1 lc1 + m2 l1): 6 constants, rank 4."""
    from fatjax.identify.run import analyse_at, make_problem

    _, path = record
    table = IDENTIFY.split("[identify.initial]")[0].replace(
        'fit = ["robot.link_masses", "motor.resistance", "motor.back_emf"]',
        'fit = ["robot.link_masses", "robot.link_com", "robot.link_inertias"]\nfree_initial = false')
    cfg = load_config(_config(tmp_path, table, name="inertial.toml"))
    spec = parse_identify(cfg)
    unc = analyse_at(make_problem(cfg, spec, _load(path)))
    rel = unc.singular / unc.singular[0]
    assert len(unc.unidentified) == 2, rel
    assert rel[3] > 1e-4 and rel[4] < 1e-7, rel
    assert not unc.identified.any()  # every inertial constant takes part in a null combination
    # the combinations are exactly the base-parameter null space: each leaves the 4 base parameters unchanged
    m, lc, inertia, l1 = np.array([0.5, 0.5]), np.array([0.375, 0.375]), np.array([0.0234, 0.0234]), 0.75
    base_grad = np.array([  # d base / d log p, p = (m1, m2, lc1, lc2, I1, I2)
        [m[0] * lc[0] ** 2, m[1] * l1**2, 2 * m[0] * lc[0] ** 2, 0, inertia[0], 0],
        [0, m[1] * lc[1] ** 2, 0, 2 * m[1] * lc[1] ** 2, 0, inertia[1]],
        [0, m[1] * lc[1], 0, m[1] * lc[1], 0, 0],
        [m[0] * lc[0], m[1] * l1, m[0] * lc[0], 0, 0, 0],
    ])
    for k in unc.unidentified:
        v = unc.vectors[:, k]
        assert np.max(np.abs(base_grad @ v)) < 1e-6 * np.max(np.abs(base_grad))


@pytest.mark.slow
def test_independent_record_recovered(record, tmp_path):
    """A record of the numpy reference plant + scipy solve_ivp, with constants different from the
    fit's start, is fitted back to the constants that simulator used. It is sampled at the
    instants of the fatjax record, so the fit reuses that record's compiled program."""
    from fatjax.identify.independent import independent_record
    from fatjax.identify.run import identify, make_problem

    truth = {"robot.link_masses": [0.6, 0.45], "motor.resistance": [1.2, 0.9], "motor.back_emf": [1.1, 0.95]}
    cfg = load_config(record[0], truth)
    spec = parse_identify(cfg)
    arrays = independent_record(cfg, times=_load(record[1]).t)
    rec = Record(arrays["t"], {k: v for k, v in arrays.items() if k != "t"}, "independent")
    ident = identify(make_problem(cfg, spec, rec))
    err = ident.fitted / spec.config_values - 1.0
    assert np.all(np.abs(spec.initial / spec.config_values - 1.0) > 0.05)
    assert np.max(np.abs(err)) < 1e-2, err  # the 1%; docs/identification.md has the 2 s record


@pytest.mark.slow
def test_calibrate_command_reports_coverage(record, tmp_path, capsys):
    """`fatjax-identify calibrate` with a few seeds on the short record (the 50-seed numbers are in
    docs/identification.md): every fit within 4 reported standard errors, coverage printed."""
    cfg_path, _ = record
    out = tmp_path / "cal"
    assert main(["calibrate", str(cfg_path), "--seeds", "3", "--out", str(out)]) == 0
    assert "coverage" in capsys.readouterr().out
    result = json.loads((out / "calibrate.json").read_text())
    truth = np.array(list(result["truth"].values()))
    assert len(result["rows"]) == 3
    inside = [abs(f - t) <= 2.0 * e for row in result["rows"] for f, t, e in zip(row["fitted"], truth, row["se"], strict=True)]
    assert result["coverage_2se"] == pytest.approx(np.mean(inside), abs=1e-12)  # the printed coverage is the count
    for row in result["rows"]:
        assert all(row["identified"])
        assert np.all(np.abs(np.array(row["fitted"]) - truth) <= 4.0 * np.array(row["se"])), row
        assert abs(row["s"] - 1.0) < 0.1


def test_csv_record_reads_like_the_npz(tmp_path):
    """The documented CSV format carries a record exactly (the fit then sees the same arrays)."""
    rec = _tiny_record()
    rec["t"] = np.cumsum(np.r_[0.0, np.geomspace(1e-6, 1e-3, 39)])
    rng = np.random.default_rng(0)
    for k in ("q", "qd", "current", "voltage"):
        rec[k] = rng.standard_normal(rec[k].shape)
    rec["force"] = np.c_[np.abs(rng.standard_normal(40)), np.zeros(40)]
    npz = tmp_path / "rec.npz"
    np.savez(npz, **rec)
    csv = tmp_path / "rec.csv"
    write_csv(csv, rec["t"], {k: v for k, v in rec.items() if k != "t"})
    need = ("q", "qd", "current", "voltage", "force")
    a, b = load_record(npz, 2, need), load_record(csv, 2, need)
    np.testing.assert_array_equal(a.t, b.t)
    for k in need:
        np.testing.assert_array_equal(a.channels[k], b.channels[k])
