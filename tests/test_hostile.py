"""Hostile input, table-driven: every case is refused BEFORE any work.

Each case asserts: exit status 2 (or a ConfigError for the Python API), exactly one line on
stderr, no traceback, the offending key or option named, and nothing left behind in the
case's scratch directory (no output file, no half-written temporary). Command-line cases run
in-process (fatjax.cli.main.main(argv)); the `no_work` fixture makes every entry into a rollout,
a batch, the reproduce cases, the scaling timings or the benchmark fail loudly, so a check
that only fires after the run (work lost to a late check) fails its case.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fatjax.config.load import ConfigError, load_config

REPO = Path(__file__).resolve().parents[1]
CIRCLE = str(REPO / "configs" / "circle.toml")
SWEEP = str(REPO / "configs" / "sweep.toml")
NAN_CORNERS = "trajectory.corners=[[0.3, 0.8], [nan, 0.8], [0.5, 1.0], [0.3, 1.0]]"
INF_CORNERS = "trajectory.corners=[[0.3, 0.8], [0.5, 0.8], [0.5, inf], [0.3, 1.0]]"


class WorkStarted(AssertionError):
    pass


@pytest.fixture
def no_work(monkeypatch):
    """Any simulation, batch, reproduce run, scaling timing or benchmark is an error."""
    import importlib

    def boom(*a, **k):
        raise WorkStarted("work started before the input was refused")

    for module, name in (("runs.simulate", "rollout"), ("runs.batch", "batched_metrics"), ("studies.sweep.run", "sample"),
                         ("studies.reproduce", "rollout"), ("studies.scaling", "run_scaling"), ("studies.bench", "run")):
        monkeypatch.setattr(importlib.import_module(f"fatjax.{module}"), name, boom)
    monkeypatch.setattr(importlib.import_module("tuning.train"), "setup", boom)
    monkeypatch.setattr(importlib.import_module("fatjax.sim.tolerance"), "fit_grid", boom)  # simulation.tolerance's pilot rollouts
    monkeypatch.setattr(importlib.import_module("fatjax.sim.events"), "contact_fit", boom)  # simulation.events' pilot rollout


def _tree(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): (p.stat().st_size if p.is_file() else -1) for p in sorted(root.rglob("*"))}


# ----------------------------------------------------------------------------- scratch set-ups
def _file(d: Path) -> str:
    (d / "a_file").write_text("keep me\n")
    return str(d / "a_file")


def _under_file(d: Path) -> str:
    return _file(d) + "/sub"


def _dir_with(*names: str):
    def make(d: Path) -> str:
        out = d / "out"
        for n in names:
            (out / n).mkdir(parents=True)
        return str(out)

    return make


def _sweep_cfg(body: str):
    def make(d: Path) -> str:
        p = d / "bad_sweep.toml"
        p.write_text(f'include = "{CIRCLE}"\n{body}\n')
        return str(p)

    return make


THREE_ENTRY = _sweep_cfg('[sweep]\nsamples = 4\n[sweep.dist."robot.link_masses"]\nkind = "uniform"\nlow = [0.4, 0.4, 0.4]\nhigh = [0.6, 0.6, 0.6]')
BAD_KIND = _sweep_cfg('[sweep]\nsamples = 4\n[sweep.dist."payload.mass"]\nkind = "unifrom"\nlow = 0.0\nhigh = 1.0')
NO_DIST = _sweep_cfg("[sweep]\nsamples = 4")
BAD_SWEEP_KEY = _sweep_cfg('[sweep]\nsampels = 4\n[sweep.dist."payload.mass"]\nkind = "uniform"\nlow = 0.0\nhigh = 1.0')

def _not_utf8(d: Path) -> str:
    (d / "latin1.toml").write_bytes(b"[payload]\nmass = 1.0  # caf\xe9\n")
    return str(d / "latin1.toml")


def _include_dir(d: Path) -> str:
    (d / "sub").mkdir()
    (d / "inc.toml").write_text('include = "sub"\n')
    return str(d / "inc.toml")


def _deep_includes(d: Path) -> str:
    for i in range(40):
        (d / f"c{i}.toml").write_text(f'include = "c{i - 1}.toml"\n' if i else "")
    return str(d / "c39.toml")


LOGNORMAL_OVERFLOW = _sweep_cfg('[sweep]\nsamples = 4\n[sweep.dist."wall.stiffness"]\nkind = "lognormal"\nmean = 1000.0\nstd = 1.0')


LIST_KIND = _sweep_cfg('[sweep]\nsamples = 4\n[sweep.dist."payload.mass"]\nkind = ["uniform"]\nlow = 0.0\nhigh = 1.0')
LONG = "x" * 300

SWEEP_ARGS = ("sweep", SWEEP, "--samples", "8", "--set", "simulation.duration=0.1")
# (id, argv builder: scratch dir -> argv, the key the one line must name)
CLI_CASES = [
    # simulate
    ("simulate-nan-corner", lambda d: ["simulate", CIRCLE, "--set", "trajectory.kind=square", "--set", NAN_CORNERS], "trajectory.corners"),
    ("simulate-inf-corner", lambda d: ["simulate", CIRCLE, "--set", "trajectory.kind=square", "--set", INF_CORNERS], "trajectory.corners"),
    ("simulate-out-empty", lambda d: ["simulate", CIRCLE, "--out", ""], "--out"),
    ("simulate-out-is-file", lambda d: ["simulate", CIRCLE, "--out", _file(d)], "--out"),
    ("simulate-out-under-file", lambda d: ["simulate", CIRCLE, "--out", _under_file(d)], "--out"),
    ("simulate-out-proc", lambda d: ["simulate", CIRCLE, "--out", "/proc/fatjax_hostile/out"], "--out"),
    ("simulate-out-sys", lambda d: ["simulate", CIRCLE, "--out", "/sys/fatjax_hostile"], "--out"),
    ("simulate-metrics-is-dir", lambda d: ["simulate", CIRCLE, "--out", _dir_with("metrics.json")(d)], "--out"),
    ("simulate-figure-is-dir", lambda d: ["simulate", CIRCLE, "--out", _dir_with("circle_proposed_path.png")(d)], "--out"),
    ("simulate-standard-figure-is-dir", lambda d: ["simulate", CIRCLE, "--set", "controller.kind=standard", "--out", _dir_with("circle_standard_f.png")(d)], "--out"),
    ("simulate-too-long-for-memory", lambda d: ["simulate", CIRCLE, "--set", "simulation.duration=1e6", "--out", str(d / "o")], "simulation.duration"),
    ("simulate-tolerance-out-of-range", lambda d: ["simulate", CIRCLE, "--set", "simulation.tolerance=0.5"], "simulation.tolerance"),
    ("simulate-tolerance-on-a-uniform-grid", lambda d: ["simulate", CIRCLE, "--set", "simulation.tolerance=1e-5", "--set", "simulation.dt=1e-4"], "simulation.tolerance"),
    ("simulate-tolerance-beyond-budget", lambda d: ["simulate", CIRCLE, "--set", "simulation.tolerance=1e-5", "--set", "simulation.duration=2000",
                                                    "--set", "simulation.dt_min=1e-5",
                                                    "--out", str(d / "o")], "with simulation.tolerance"),
    ("simulate-events-on-a-uniform-grid", lambda d: ["simulate", CIRCLE, "--set", "simulation.events='contact'", "--set", "simulation.dt=1e-4"], "refines a graded grid"),
    ("simulate-precision-bogus", lambda d: ["simulate", CIRCLE, "--set", "simulation.precision=float16"], "simulation.precision"),
    ("simulate-missing-config", lambda d: ["simulate", str(d / "nope.toml")], "nope.toml"),
    ("simulate-bad-set", lambda d: ["simulate", CIRCLE, "--set", "payload.mass"], "payload.mass"),
    ("simulate-t-off-before-t-on", lambda d: ["simulate", CIRCLE, "--set", "payload.t_on=1.0", "--set", "payload.t_off=0.5"], "payload.t_off"),
    # sweep
    ("sweep-out-empty", lambda d: [*SWEEP_ARGS, "--out", ""], "--out"),
    ("sweep-out-is-file", lambda d: [*SWEEP_ARGS, "--out", _file(d)], "--out"),
    ("sweep-out-proc", lambda d: [*SWEEP_ARGS, "--out", "/proc/fatjax_hostile"], "--out"),
    ("sweep-summary-is-dir", lambda d: [*SWEEP_ARGS, "--out", _dir_with("summary.json")(d)], "--out"),
    ("sweep-figure-is-dir", lambda d: [*SWEEP_ARGS, "--out", _dir_with("mse_task_vs_wall_stiffness.png")(d)], "--out"),
    ("sweep-three-entry-dist-on-two-links", lambda d: ["sweep", THREE_ENTRY(d), "--out", str(d / "o")], "sweep.dist.robot.link_masses"),
    ("sweep-unknown-distribution", lambda d: ["sweep", BAD_KIND(d), "--out", str(d / "o")], "sweep.dist.payload.mass.kind"),
    ("sweep-no-distributions", lambda d: ["sweep", NO_DIST(d), "--out", str(d / "o")], "sweep.dist"),
    ("sweep-misspelt-key", lambda d: ["sweep", BAD_SWEEP_KEY(d), "--out", str(d / "o")], "sweep.sampels"),
    ("sweep-no-sweep-table", lambda d: ["sweep", CIRCLE, "--out", str(d / "o")], "sweep"),
    ("sweep-samples-zero", lambda d: ["sweep", SWEEP, "--samples", "0", "--out", str(d / "o")], "--samples"),
    ("sweep-chunk-zero", lambda d: ["sweep", SWEEP, "--chunk", "0", "--out", str(d / "o")], "--chunk"),
    ("sweep-seed-negative", lambda d: ["sweep", SWEEP, "--seed", "-1", "--out", str(d / "o")], "--seed"),
    ("sweep-seed-too-large", lambda d: ["sweep", SWEEP, "--seed", str(2**32), "--out", str(d / "o")], "--seed"),
    ("sweep-samples-beyond-memory", lambda d: ["sweep", SWEEP, "--samples", str(10**12), "--out", str(d / "o")], "sweep.samples"),
    ("sweep-coordinator-alone", lambda d: ["sweep", SWEEP, "--coordinator", "127.0.0.1:1", "--out", str(d / "o")], "--coordinator"),
    ("sweep-process-id-alone", lambda d: ["sweep", SWEEP, "--process-id", "0", "--out", str(d / "o")], "--coordinator"),
    ("sweep-throughput-zero", lambda d: [*SWEEP_ARGS, "--throughput", "0"], "--throughput"),
    # edges: config paths and includes, recording, names, distribution kinds, distributed flags
    ("simulate-config-is-a-directory", lambda d: ["simulate", str(REPO / "configs")], "is a directory"),
    ("simulate-config-not-utf8", lambda d: ["simulate", _not_utf8(d)], "not UTF-8"),
    ("simulate-include-is-a-directory", lambda d: ["simulate", _include_dir(d)], "include: "),
    ("simulate-deep-include-chain", lambda d: ["simulate", _deep_includes(d)], "include: "),
    ("simulate-save-every-beyond-the-steps", lambda d: ["simulate", CIRCLE, "--set", "simulation.save_every=1000000", "--out", str(d / "o")], "simulation.save_every"),
    ("simulate-out-name-too-long", lambda d: ["simulate", CIRCLE, "--out", str(d / LONG)], "--out"),
    ("sweep-out-name-too-long", lambda d: [*SWEEP_ARGS, "--out", str(d / LONG / "o")], "--out"),
    ("bench-json-name-too-long", lambda d: ["bench", "--quick", "--json", str(d / (LONG + ".json"))], "--json"),
    ("sweep-distribution-kind-is-a-list", lambda d: ["sweep", LIST_KIND(d), "--out", str(d / "o")], "sweep.dist.payload.mass.kind"),
    ("sweep-num-processes-zero", lambda d: ["sweep", SWEEP, "--coordinator", "127.0.0.1:1", "--num-processes", "0", "--process-id", "0", "--out", str(d / "o")], "--num-processes"),
    ("sweep-process-id-beyond-count", lambda d: ["sweep", SWEEP, "--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2", "--out", str(d / "o")], "--process-id"),
    # the work budget (fatjax.runs.memory.check_run), before any work
    ("simulate-basis-terms-huge", lambda d: ["simulate", CIRCLE, "--set", "proposed.basis_terms=100001", "--out", str(d / "o")], "proposed.basis_terms: a basis of 1e+05, beyond the limit"),
    ("simulate-steps-beyond-budget", lambda d: ["simulate", CIRCLE, "--set", "simulation.dt=1e-7", "--set", "simulation.duration=20.0"], "simulation.duration (with simulation.dt): a rollout of 2e+08"),
    ("sweep-basis-terms-huge", lambda d: ["sweep", SWEEP, "--set", "proposed.basis_terms=100001", "--out", str(d / "o")], "proposed.basis_terms"),
    ("sweep-scenario-steps-beyond-budget", lambda d: ["sweep", SWEEP, "--samples", str(10**7), "--out", str(d / "o")], "sweep.samples (--samples)"),
    ("reproduce-basis-terms-huge", lambda d: ["reproduce", "--set", "proposed.basis_terms=100001", "--out", str(d / "o")], "proposed.basis_terms"),
    ("scaling-steps-beyond-budget", lambda d: ["scaling", "--steps", str(10**9), "--out", str(d / "o")], "--steps: a timing of 1e+09"),
    ("convergence-reference-beyond-budget", lambda d: ["convergence", CIRCLE, "--set", "simulation.duration=500.0"], "simulation.duration"),
    # reproduce
    ("reproduce-out-empty", lambda d: ["reproduce", "--out", ""], "--out"),
    ("reproduce-out-is-file", lambda d: ["reproduce", "--out", _file(d)], "--out"),
    ("reproduce-out-proc", lambda d: ["reproduce", "--out", "/proc/fatjax_hostile"], "--out"),
    ("reproduce-report-is-dir", lambda d: ["reproduce", "--out", _dir_with("report.json")(d)], "--out"),
    ("reproduce-figure-is-dir", lambda d: ["reproduce", "--out", _dir_with("square_payload_compare_path.png")(d)], "--out"),
    ("reproduce-repeats-zero", lambda d: ["reproduce", "--repeats", "0", "--out", str(d / "o")], "--repeats"),
    ("reproduce-configs-missing", lambda d: ["reproduce", "--configs", str(d / "none"), "--out", str(d / "o")], "--configs"),
    ("reproduce-controller-kind", lambda d: ["reproduce", "--set", "controller.kind=standard", "--out", str(d / "o")], "controller.kind"),
    ("reproduce-too-long-for-memory", lambda d: ["reproduce", "--set", "simulation.duration=1e6", "--out", str(d / "o")], "simulation.duration"),
    ("reproduce-nan-corner", lambda d: ["reproduce", "--set", NAN_CORNERS, "--out", str(d / "o")], "trajectory.corners"),
    # scaling
    ("scaling-out-empty", lambda d: ["scaling", "--out", ""], "--out"),
    ("scaling-out-is-file", lambda d: ["scaling", "--out", _file(d)], "--out"),
    ("scaling-out-proc", lambda d: ["scaling", "--out", "/proc/fatjax_hostile"], "--out"),
    ("scaling-png-is-dir", lambda d: ["scaling", "--out", _dir_with("scaling.png")(d)], "--out"),
    ("scaling-steps-zero", lambda d: ["scaling", "--steps", "0", "--out", str(d / "o")], "--steps"),
    ("scaling-repeats-zero", lambda d: ["scaling", "--repeats", "0", "--out", str(d / "o")], "--repeats"),
    # bench
    ("bench-json-empty", lambda d: ["bench", "--quick", "--json", ""], "--json"),
    ("bench-json-proc", lambda d: ["bench", "--quick", "--json", "/proc/fatjax_hostile.json"], "--json"),
    ("bench-json-is-dir", lambda d: ["bench", "--quick", "--json", str(d)], "--json"),
    ("bench-json-dir-missing", lambda d: ["bench", "--quick", "--json", str(d / "no" / "b.json")], "--json"),
    ("bench-json-device", lambda d: ["bench", "--quick", "--json", "/dev/null"], "--json"),
    # found by a review of the commands (twenty-first session)
    ("simulate-config-is-a-device", lambda d: ["simulate", "/dev/zero"], "/dev/zero: more than 16 MiB"),
    ("simulate-set-without-a-key", lambda d: ["simulate", CIRCLE, "--set", "=5"], "--set =5: no key before '='"),
    ("simulate-duration-below-dt-min", lambda d: ["simulate", CIRCLE, "--set", "simulation.duration=5e-7"], "simulation.duration: 5e-07 s is shorter than simulation.dt_min"),
    ("simulate-period-tiny", lambda d: ["simulate", CIRCLE, "--set", "trajectory.period=1e-300"], "trajectory.period: 1e-300 is outside the plausible range"),
    ("sweep-distributed-without-a-cluster", lambda d: ["sweep", SWEEP, "--distributed", "--out", str(d / "o")], "--distributed: could not join the processes"),
    ("sweep-coordinator-not-host-port", lambda d: ["sweep", SWEEP, "--coordinator", "not a host", "--num-processes", "1", "--process-id", "0",
                                                   "--out", str(d / "o")], "--coordinator: expected HOST:PORT"),
    ("sweep-throughput-beyond-budget", lambda d: [*SWEEP_ARGS, "--throughput", "1000000000"], "--throughput (with --repeats)"),
    ("sweep-throughput-repeats-beyond-budget", lambda d: [*SWEEP_ARGS, "--throughput", "8", "--repeats", "1000000000"], "--throughput (with --repeats)"),
    ("sweep-lognormal-overflow", lambda d: ["sweep", LOGNORMAL_OVERFLOW(d), "--out", str(d / "o")], "sweep.dist.wall.stiffness.mean: a lognormal's mean and std are of log(value)"),
    ("scaling-repeats-beyond-budget", lambda d: ["scaling", "--repeats", "1000000000", "--out", str(d / "o")], "--repeats (with --steps)"),
    ("reproduce-repeats-beyond-budget", lambda d: ["reproduce", "--repeats", "1000000000", "--no-figures", "--out", str(d / "o")], "--repeats: "),
    ("reproduce-configs-empty", lambda d: ["reproduce", "--configs", "", "--out", str(d / "o")], "argument --configs: empty path"),
    ("convergence-dt-max-inf", lambda d: ["convergence", CIRCLE, "--dt-max", "inf"], "--dt-max: values must be positive finite numbers"),
    ("convergence-dt-max-below-dt-min", lambda d: ["convergence", CIRCLE, "--dt-max", "1e-12"], "--dt-max 1e-12: simulation.dt_min"),
    ("convergence-growth-below-one", lambda d: ["convergence", CIRCLE, "--growth", "0.5"], "--growth 0.5: simulation.growth"),
    ("convergence-uniform-beyond-duration", lambda d: ["convergence", CIRCLE, "--uniform", "3.0"], "--uniform 3: simulation.dt"),
    ("convergence-uniform-beyond-budget", lambda d: ["convergence", CIRCLE, "--uniform", "1e-12"], "--uniform 1e-12: simulation.duration"),
]


def _exit_status(main, argv: list[str]) -> int:
    """main's return value, or the status of the SystemExit argparse raises for an argument's own type check."""
    try:
        return main(argv)
    except SystemExit as e:
        return e.code


@pytest.mark.parametrize("argv_of,key", [c[1:] for c in CLI_CASES], ids=[c[0] for c in CLI_CASES])
def test_cli_refuses_hostile_input(argv_of, key, tmp_path, capsys, no_work):
    from fatjax.cli.main import main

    argv = argv_of(tmp_path)
    before = _tree(tmp_path)
    capsys.readouterr()
    rc = _exit_status(main, argv)
    out, err = capsys.readouterr()
    assert rc == 2, (rc, err)
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert err.startswith("fatjax") and ": error: " in err, err
    assert "Traceback" not in err + out
    assert key in err, err
    assert _tree(tmp_path) == before, "output left behind"


SUBPROCESS_CASES = ["simulate-out-proc", "sweep-out-is-file", "sweep-three-entry-dist-on-two-links", "bench-json-proc"]


@pytest.mark.parametrize("case", SUBPROCESS_CASES)
def test_real_command_line_refuses_hostile_input(case, tmp_path):
    """A few of the cases above through a real `python -m fatjax` process: exit 2, one line, no traceback."""
    _, argv_of, key = next(c for c in CLI_CASES if c[0] == case)
    argv = argv_of(tmp_path)
    before = _tree(tmp_path)
    proc = subprocess.run([sys.executable, "-m", "fatjax", *argv], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and key in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stdout == "" and _tree(tmp_path) == before


# ----------------------------------------------------------------------------- Python API
def _cfg(**over):
    return load_config(CIRCLE, {"simulation.duration": 0.05, **over})


def _api_simulate_long(d):
    from fatjax.runs.simulate import simulate

    simulate(load_config(CIRCLE, {"simulation.duration": 1e6}))


def _api_batch(scen, chunk=None):
    def run(d):
        from fatjax.runs.batch import simulate_batch

        simulate_batch(_cfg(), scen, chunk=chunk)

    return run


def _api_save_to_file(d):
    from fatjax.runs.simulate import SimResult

    SimResult({"mse_task": 1.0}, {"t": np.zeros(2)}, _cfg()).save(_file(d))


def _api_reproduce_out_file(d):
    from fatjax.studies.reproduce import reproduce

    reproduce(_file(d), stream=None)


def _api_sweep_spec_three_entries(d):
    from fatjax.studies.sweep import sweep_spec

    sweep_spec(load_config(THREE_ENTRY(d)))


def _api_write_outputs_to_file(d):
    from fatjax.studies.sweep import SweepResult, sweep_spec, write_outputs

    cfg = load_config(SWEEP, {"sweep.samples": 2})
    spec = sweep_spec(cfg)
    m = {"diverged": np.zeros(2, bool)}
    write_outputs(SweepResult(spec, {}, {"proposed": m}, cfg, 8, 1), _file(d))


def _fj():
    import fatjax

    return fatjax


def _api_other_precision():
    """Params built in float64, then a float32 build (which switches JAX's x64 mode off): rollout refuses.
    x64 is switched back on whatever happens: the rest of the suite runs in float64."""
    import jax

    fatjax = _fj()
    params, static = fatjax.build(_cfg(), save_every=0)
    try:
        fatjax.build(_cfg(**{"simulation.precision": "float32"}), save_every=0)
        fatjax.rollout(params, static)
    finally:
        jax.config.update("jax_enable_x64", True)


API_CASES = [
    ("load-nan-corner", lambda d: load_config(CIRCLE, {"trajectory.kind": "square", "trajectory.corners": [[0.3, 0.8], [float("nan"), 0.8], [0.5, 1.0], [0.3, 1.0]]}), "trajectory.corners"),
    ("load-inf-corner", lambda d: load_config(CIRCLE, {"trajectory.corners": [[0.3, 0.8], [0.5, float("inf")], [0.5, 1.0], [0.3, 1.0]]}), "trajectory.corners"),
    ("simulate-too-long", _api_simulate_long, "simulation.duration"),
    ("batch-ragged", _api_batch({"payload.mass": [1.0, [2.0, 3.0]]}), "payload.mass"),
    ("batch-strings", _api_batch({"payload.mass": ["1.0", "two"]}), "payload.mass"),
    ("batch-ragged-vectors", _api_batch({"robot.link_masses": [[0.5, 0.5], [0.5, 0.5, 0.5]]}), "robot.link_masses"),
    ("batch-three-entries-two-links", _api_batch({"robot.link_masses": [[0.5, 0.5, 0.5]]}), "robot.link_masses"),
    ("batch-lengths-differ", _api_batch({"payload.mass": [1.0, 2.0], "wall.stiffness": [1e3]}), "wall.stiffness"),
    ("batch-unknown-key", _api_batch({"payload.mas": [1.0]}), "payload.mas"),
    ("batch-non-string-key", _api_batch({3: [1.0]}), "scenarios"),
    ("batch-not-a-mapping", _api_batch([("payload.mass", [1.0])]), "scenarios"),
    ("batch-negative-mass", _api_batch({"payload.mass": [1.0, -2.0]}), "payload.mass"),
    ("batch-nan-value", _api_batch({"wall.stiffness": [1e3, float("nan")]}), "wall.stiffness"),
    ("batch-chunk-zero", _api_batch({"payload.mass": [1.0]}, chunk=0), "chunk"),
    ("batch-chunk-float", _api_batch({"payload.mass": [1.0]}, chunk=2.5), "chunk"),
    ("save-to-a-file", _api_save_to_file, "out"),
    ("reproduce-out-file", _api_reproduce_out_file, "out"),
    ("sweep-spec-three-entries", _api_sweep_spec_three_entries, "sweep.dist.robot.link_masses"),
    ("sweep-write-outputs-to-file", _api_write_outputs_to_file, "out"),
    # the Python API's edges
    ("load-config-empty-path", lambda d: load_config(""), "config path"),
    ("load-config-a-directory", lambda d: load_config(str(REPO / "configs")), "is a directory"),
    ("replace-beyond-float-range", lambda d: __import__("fatjax").replace(__import__("fatjax").build(_cfg())[0], {"payload.mass": 10**400}), "payload.mass"),
    ("replace-not-params", lambda d: __import__("fatjax").replace(object(), {"payload.mass": 1.0}), "replace: params"),
    # physical plausibility (fatjax.config.plausible): the input that causes it is named
    ("start-inside-the-wall", lambda d: load_config(CIRCLE, {"trajectory.start": [1.0, 0.5]}), "trajectory.start: [1.0, 0.5] is inside the wall"),
    ("com-beyond-its-link", lambda d: load_config(CIRCLE, {"robot.link_com": [0.9, 0.375]}), "robot.link_com: entry 1"),
    ("payload-window-empty", lambda d: load_config(CIRCLE, {"payload.mass": 1.0, "payload.t_on": 1.0, "payload.t_off": 1.0}), "payload.t_off: 1.0 is the same as payload.t_on"),
    ("payload-after-the-run", lambda d: load_config(CIRCLE, {"payload.mass": 1.0, "payload.t_on": 5.0, "payload.t_off": 6.0}), "payload.t_on: 5.0 is at or after the end of the run"),
    ("absurd-inductance", lambda d: load_config(CIRCLE, {"motor.inductance": [1e-12, 1e-12]}), "motor.inductance: [1e-12, 1e-12] is outside the plausible range"),
    ("absurd-resistance", lambda d: load_config(CIRCLE, {"motor.resistance": [1e9, 1e9]}), "motor.resistance: "),
    ("absurd-wall-stiffness", lambda d: load_config(CIRCLE, {"wall.stiffness": 1e12}), "wall.stiffness: "),
    ("absurd-link-mass", lambda d: load_config(CIRCLE, {"robot.link_masses": [1e6, 0.5]}), "robot.link_masses: "),
    ("derived-step-names-its-inputs", lambda d: load_config(CIRCLE, {"motor.inductance": [1e-6, 1e-6]}), "motor.inductance / motor.resistance"),
    ("uniform-dt-names-the-mode-inputs", lambda d: load_config(CIRCLE, {"simulation.dt": 1e-3, "motor.inductance": [1e-5, 1e-5]}), "set by motor.inductance"),
    # found by a review of the Python API (twenty-first session)
    ("build-save-every-fractional", lambda d: _fj().build(_cfg(), save_every=2.5), "save_every: expected a non-negative integer"),
    ("build-save-every-negative", lambda d: _fj().build(_cfg(), save_every=-1), "save_every: expected a non-negative integer"),
    ("build-save-every-bool", lambda d: _fj().build(_cfg(), save_every=True), "save_every: expected a non-negative integer"),
    ("build-a-plain-dict", lambda d: _fj().build({"simulation": {}}), "build: expected the Config"),
    ("batch-a-plain-dict", lambda d: _fj().simulate_batch({"simulation": {}}, {"payload.mass": [1.0]}), "simulate_batch: expected the Config"),
    ("batch-booleans", _api_batch({"payload.mass": np.array([True, False])}), "payload.mass"),
    ("batch-a-static-key", _api_batch({"simulation.duration": [1.0]}), "simulation.duration: cannot vary per scenario (it is static"),
    ("replace-strings-in-a-list", lambda d: _fj().replace(_fj().build(_cfg())[0], {"proposed.Kp": ["900", "1e3"]}), "proposed.Kp: expected a number"),
    ("replace-booleans", lambda d: _fj().replace(_fj().build(_cfg())[0], {"proposed.Kp": [True, False]}), "proposed.Kp: expected a number"),
    ("replace-complex-jax-array", lambda d: _fj().replace(_fj().build(_cfg())[0], {"proposed.Kp": __import__("jax").numpy.array([1 + 2j, 1.0])}),
     "proposed.Kp: expected a number"),
    ("overrides-a-single-string", lambda d: load_config(CIRCLE, "simulation.duration=0.1"), "overrides: expected a list"),
    ("overrides-not-strings", lambda d: load_config(CIRCLE, [5]), "overrides: expected 'TABLE.KEY=VALUE' strings"),
    ("rollout-static-of-another-controller", lambda d: _fj().rollout(_fj().build(_cfg(**{"controller.kind": "standard"}))[0], _fj().build(_cfg())[1]),
     "rollout: params hold StandardGains but static is for the 'proposed' controller"),
    ("rollout-static-of-another-arm", lambda d: _fj().rollout(_fj().build(load_config(str(REPO / "configs" / "circle_3link.toml"), {"simulation.duration": 0.05}),
                                                                           fitted=False)[0], _fj().build(_cfg())[1]), "rollout: params are for a 3-link arm"),
    ("rollout-static-none", lambda d: _fj().rollout(_fj().build(_cfg())[0], None), "rollout: static must be the Static"),
    ("rollout-in-another-precision", lambda d: _api_other_precision(), "simulation.precision: these Params were built in float64, but JAX now runs float32"),
    ("replace-a-prng-key", lambda d: _fj().replace(_fj().build(_cfg())[0], {"payload.mass": __import__("jax").random.key(0)}), "payload.mass: expected a number"),
    ("overrides-a-traced-value", lambda d: __import__("jax").jit(lambda m: load_config(CIRCLE, {"payload.mass": m}))(1.0), "payload.mass: expected a number"),
    ("rollout-reference-static-of-another-controller",
     lambda d: __import__("fatjax.sim.rollout").sim.rollout.rollout_reference(_fj().build(_cfg(**{"controller.kind": "standard"}))[0], _fj().build(_cfg())[1]),
     "rollout: params hold StandardGains"),
]


@pytest.mark.parametrize("call,key", [c[1:] for c in API_CASES], ids=[c[0] for c in API_CASES])
def test_api_hostile_input_is_a_one_line_config_error(call, key, tmp_path, no_work):
    with pytest.raises(ConfigError) as info:
        call(tmp_path)
    msg = str(info.value)
    assert "\n" not in msg and key in msg, msg
    left = {p.name for p in tmp_path.rglob("*")} - {"a_file", "bad_sweep.toml"}  # the cases' own set-up files
    assert not left, left


@pytest.mark.slow
def test_interrupt_during_compilation_exits_130_with_one_line(tmp_path):
    """Ctrl-C (SIGINT) while a real `python -m fatjax sweep` compiles: one line, exit 130, never the
    segfault of jaxlib's teardown. The sweep's warning lines (starts beyond the
    arm's reach) are printed just before the batch compiles, so the signal lands in the compile."""
    import queue
    import signal
    import threading
    import time

    cfg = tmp_path / "stiff.toml"
    cfg.write_text(f'include = "{CIRCLE}"\n[simulation]\nduration = 100.0\n[sweep]\nsamples = 8\ncontrollers = ["proposed"]\n'
                   '[sweep.dist."trajectory.start"]\nkind = "uniform"\nlow = [0.8, 0.75]\nhigh = [3.0, 0.75]\n')
    proc = subprocess.Popen(
        [sys.executable, "-m", "fatjax", "sweep", str(cfg), "--no-plots", "--out", str(tmp_path / "o")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stderr], daemon=True).start()
    seen = []
    deadline = time.monotonic() + 120
    while not any("warning" in line for line in seen):
        assert time.monotonic() < deadline and proc.poll() is None, seen
        try:
            seen.append(lines.get(timeout=1.0))
        except queue.Empty:
            pass
    time.sleep(0.5)  # into the compile
    proc.send_signal(signal.SIGINT)
    rc = proc.wait(timeout=60)
    time.sleep(0.2)
    while not lines.empty():
        seen.append(lines.get())
    assert rc == 130, (rc, seen)
    assert seen[-1] == "fatjax: interrupted\n", seen
    assert not any("Traceback" in line or "Exception ignored" in line for line in seen), seen
    assert not (tmp_path / "o").exists()


def test_tune_interrupt_uses_the_same_exit(monkeypatch, capsys):
    """fatjax-tune's main goes through fatjax.util.interrupt too: Ctrl-C anywhere is one line and status 130
    (in-process here; from a real command line it leaves through os._exit)."""
    import tuning.cli

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(tuning.cli, "run_with_subcommands", interrupted)  # outside run_main's own handler
    assert tuning.cli.main(["configs/tune_proposed.toml"]) == 130
    assert capsys.readouterr().err == "fatjax-tune: interrupted\n"


# ----------------------------------------------------------------------------- checkpoints run no code
class _Planted:
    """Unpickling this calls os.system, which writes the marker file (what an attacker would plant)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _old_pickled_checkpoint(d: Path) -> Path:
    """The previous format (magic 1, SHA-256, pickle), valid hash, its body planting os.system."""
    import hashlib
    import pickle

    body = pickle.dumps({"fingerprint": "x", "state": _Planted(d / "PWNED")})
    (d / "out").mkdir()
    path = d / "out" / "checkpoint.ckpt"
    path.write_bytes(b"fatjax-tune checkpoint 1\n" + hashlib.sha256(body).hexdigest().encode() + b"\n" + body)
    return path


def _forged_npz_checkpoint(d: Path) -> Path:
    """The new format's header and a valid hash over an .npz whose array is a pickled object (planting os.system)."""
    import hashlib
    import io

    from tuning.train import _MAGIC

    buf = io.BytesIO()
    np.savez(buf, __tree__=np.frombuffer(b'{"t":"array","v":"a0"}', np.uint8), a0=np.array([_Planted(d / "PWNED")], dtype=object))
    body = buf.getvalue()
    (d / "out").mkdir()
    path = d / "out" / "checkpoint.ckpt"
    path.write_bytes(_MAGIC + hashlib.sha256(body).hexdigest().encode() + b"\n" + body)
    return path


def test_the_planted_payload_would_run_if_unpickled(tmp_path):
    """The control for the test below: unpickling the planted object does write the marker."""
    import pickle

    pickle.loads(pickle.dumps(_Planted(tmp_path / "PWNED")))
    assert (tmp_path / "PWNED").exists()


@pytest.mark.parametrize("forge,why", [(_old_pickled_checkpoint, "old pickled checkpoint"), (_forged_npz_checkpoint, "unreadable body")],
                         ids=["old-pickle-format", "object-array-in-npz"])
def test_forged_checkpoint_runs_nothing_and_is_refused(forge, why, tmp_path, capsys, no_work):
    """`fatjax-tune --resume` over a checkpoint whose payload would call os.system: nothing runs
    (no marker file), one line naming the file, exit 2."""
    from tuning.cli import main

    path = forge(tmp_path)
    capsys.readouterr()
    assert main([str(REPO / "configs" / "tune_proposed.toml"), "--out", str(path.parent), "--resume"]) == 2
    err = capsys.readouterr().err
    assert not (tmp_path / "PWNED").exists(), "the checkpoint ran code"
    assert err.count("\n") == 1 and "Traceback" not in err and str(path) in err and why in err, err


def test_tune_without_resume_over_a_checkpoint_refuses(tmp_path, capsys, no_work):
    """A fresh `fatjax-tune` into a folder holding a checkpoint would replace it: exit 2 naming --resume and --force."""
    from tuning.cli import main
    from tuning.train import save_checkpoint

    path = save_checkpoint(tmp_path, {"fingerprint": "f", "method": "adam", "step": 1, "best_val": 0.5, "best_theta": {},
                                      "history": [], "counters": {}, "state": []})
    before = path.read_bytes()
    assert main([str(REPO / "configs" / "tune_proposed.toml"), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--resume" in err and "--force" in err, err
    assert path.read_bytes() == before


# ----------------------------------------------------------------------------- nothing lost at the end
def _fake_rollouts(monkeypatch, fail_label: str):
    """reproduce's rollout replaced by a cheap fake (metrics from the case's name) that raises for one
    case; the costs and the weight count replaced too, the latter raising numpy's SVD error."""
    import types

    import fatjax.studies.reproduce as rep
    from fatjax.sim.metrics import METRIC_NAMES

    calls = []

    def fake(params, static):
        calls.append(static)
        if len(calls) == fail_at[0]:
            raise FloatingPointError("the rollout blew up")
        return types.SimpleNamespace(metrics=types.SimpleNamespace(**{k: (False if k == "diverged" else 1e-3 * len(calls)) for k in METRIC_NAMES}), trajectory=None)

    def svd(case):
        raise np.linalg.LinAlgError("SVD did not converge")

    cases = rep.load_cases()
    fail_at = [1 + [c.label for c in cases].index(fail_label)]
    monkeypatch.setattr(rep, "rollout", fake)
    monkeypatch.setattr(rep, "measure_costs", lambda *a, **k: {})
    monkeypatch.setattr(rep, "independent_weights", svd)
    return cases


def test_reproduce_keeps_every_case_when_one_fails(tmp_path, monkeypatch, capsys):
    """One case raising and the report's SVD failing: every other case's result is on disk (cases/),
    the report is written and lists both failures, the INCOMPLETE marker is gone, exit 1."""
    from fatjax.cli.main import main

    cases = _fake_rollouts(monkeypatch, "square/standard")
    out = tmp_path / "o"
    assert main(["reproduce", "--no-figures", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "square/standard" in err and "Traceback" not in err
    written = sorted(p.name for p in (out / "cases").iterdir())
    assert written == sorted(f"{c.scenario}_{c.controller}.json" for c in cases)
    failed = json.loads((out / "cases" / "square_standard.json").read_text())
    assert "the rollout blew up" in failed["error"] and failed["ours"]["mse_task"] is None
    assert json.loads((out / "cases" / "circle_proposed.json").read_text())["error"] is None
    report = json.loads((out / "report.json").read_text())
    stages = {(f["stage"], f["case"]) for f in report["failures"]}
    assert ("run", "square/standard") in stages and any(s == "independent weights" for s, _ in stages)
    assert "FAILURES" in (out / "report.md").read_text()
    assert not (out / "INCOMPLETE").exists() and not (out / ".fatjax.lock").exists()


def test_a_run_into_a_locked_folder_is_refused_with_one_line(tmp_path, capsys, no_work):
    """A second run into a folder another live process holds: one line naming the lock, exit 2, nothing changed."""
    from fatjax.cli.main import main

    out = tmp_path / "o"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (out / ".fatjax.lock").write_text(json.dumps({"pid": holder.pid, "host": __import__("socket").gethostname(), "command": "x"}))
        before = _tree(tmp_path)
        assert main(["simulate", CIRCLE, "--out", str(out)]) == 2
    finally:
        holder.kill()
        holder.wait()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "in use by another run" in err and "--out" in err and str(holder.pid) in err, err
    assert _tree(tmp_path) == before


def test_run_dir_removes_its_own_stale_files_and_marks_an_early_end(tmp_path):
    """A second run into a folder removes the files the first run wrote and it did not (never the user's);
    a run that raises leaves INCOMPLETE naming what it finished; a stale lock (dead pid) is taken over."""
    from fatjax.util.io import atomic_write_text
    from fatjax.util.rundir import INCOMPLETE, LOCK, MANIFEST, run_dir

    out = tmp_path / "o"
    with run_dir(out, "--out", "first"):
        atomic_write_text(out / "a.png", "a")
        atomic_write_text(out / "b.png", "b")
    (out / "mine.txt").write_text("the user's")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (out / LOCK).write_text(json.dumps({"pid": dead.pid, "host": __import__("socket").gethostname()}))
    with run_dir(out, "--out", "second"):
        assert (out / INCOMPLETE).exists()
        atomic_write_text(out / "a.png", "A")
    assert sorted(p.name for p in out.iterdir()) == sorted([MANIFEST, "a.png", "mine.txt"])
    assert json.loads((out / MANIFEST).read_text())["files"] == ["a.png"]
    with pytest.raises(RuntimeError), run_dir(out, "--out", "third"):
        atomic_write_text(out / "c.png", "c")
        raise RuntimeError("boom")
    marker = (out / INCOMPLETE).read_text()
    assert "ended early (RuntimeError: boom)" in marker and "c.png" in marker
    assert (out / "a.png").exists() and not (out / LOCK).exists()  # an early end removes nothing


# ----------------------------------------------------------------------------- plausibility per scenario in batches
BATCH_IMPLAUSIBLE = [
    ("com-beyond-its-link", {"robot.link_com": [[0.375, 0.375], [0.9, 0.375]]}, "robot.link_com beyond its link"),
    ("start-inside-the-wall", {"trajectory.start": [[0.8, 0.75], [1.0, 0.5]]}, "trajectory.start inside the wall"),
    ("payload-window-empty", {"payload.mass": [1.0, 1.0], "payload.t_on": [0.01, 0.02], "payload.t_off": [0.03, 0.02]}, "payload.t_off the same as payload.t_on"),
    ("absurd-inductance", {"motor.inductance": [0.025, 1e-12]}, "motor.inductance outside the plausible range"),
    ("absurd-link-mass", {"robot.link_masses": [0.5, 1e6]}, "robot.link_masses outside the plausible range"),
]


@pytest.mark.parametrize("scen,reason", [c[1:] for c in BATCH_IMPLAUSIBLE], ids=[c[0] for c in BATCH_IMPLAUSIBLE])
def test_implausible_scenario_in_a_batch_is_flagged_not_run(scen, reason):
    """The rules load_config refuses with are applied per scenario in a batch: the second scenario
    is flagged infeasible with its reason counted, the first is not (fatjax.config.plausible, one function)."""
    from fatjax.runs.batch import infeasible_scenarios

    bad, reasons = infeasible_scenarios(_cfg(), {k: np.asarray(v, float) for k, v in scen.items()}, 2)
    assert bad.tolist() == [False, True]
    assert any(r.startswith(reason) for r in reasons) and sum(reasons.values()) == 1, reasons


@pytest.mark.slow
def test_sweep_flags_and_counts_an_implausible_scenario_without_simulating_it(monkeypatch):
    """simulate_batch leaves an implausible scenario out of the simulation (NaN metrics, infeasible True)."""
    import fatjax.runs.batch as batch

    seen = []
    real = batch.batched_metrics

    def spy(*a, **k):
        seen.append(True)
        return real(*a, **k)

    # Forward Euler: the flagging is under test, not the integrator (a one-stage step compiles in a quarter of the time).
    out = batch.simulate_batch(_cfg(**{"simulation.duration": 0.01, "simulation.integrator": "euler"}), {"robot.link_com": [[0.375, 0.375], [0.9, 0.375]]})
    assert out["infeasible"].tolist() == [False, True]
    assert np.isnan(out["mse_task"][1]) and np.isfinite(out["mse_task"][0])


# ----------------------------------------------------------------------------- fits that did nothing useful say so
def _ident(s: float, fitted: list[float]):
    import types

    from fatjax.identify.fit import Uncertainty
    from fatjax.identify.run import Identification

    spec = types.SimpleNamespace(names=("motor.resistance[0]", "motor.inductance[0]"), lower=np.array([0.1, 1e-3]), upper=np.array([10.0, 1.0]))
    unc = Uncertainty(s * s, 100, np.ones(2), np.eye(2), [], np.ones(2, bool), np.zeros(2), np.zeros(2), np.zeros((2, 2)))
    return Identification(types.SimpleNamespace(spec=spec), np.array(fitted), None, unc, None, {"q[0]": s, "current[0]": 0.5 * s}, {"q[0]": s, "current[0]": 0.5 * s}, 0.0)


@pytest.mark.parametrize("s,fitted,identified,says", [
    (1.02, [1.0, 0.025], [True, True], []),
    (15.0, [1.0, 0.025], [False, False], ["MISFIT: the residuals are s = 15 times the stated noise"]),
    (1.0, [10.0, 0.025], [False, True], ["ON A BOUND: motor.resistance[0] = 10 sits on its upper bound"]),
    (1.0, [1.0, 1.0000001e-3], [True, False], ["ON A BOUND: motor.inductance[0] = 0.001 sits on its lower bound"]),
], ids=["good-fit", "residuals-15x-the-noise", "on-the-upper-bound", "on-the-lower-bound"])
def test_identification_that_explains_nothing_is_not_called_identified(s, fitted, identified, says):
    """A fit whose residuals are far above the stated noise, or whose value sits on a bound, is
    flagged: its parameters are not identified, and the report says why (fatjax.identify.quality)."""
    from fatjax.identify.quality import judge
    from fatjax.identify.report import report_markdown

    ident, q = judge(_ident(s, fitted))
    assert ident.unc.identified.tolist() == identified
    assert len(q["notes"]) == len(says) and all(a in n for a, n in zip(says, q["notes"], strict=True)), q["notes"]
    summary = {"windows": {"count": 1, "length_s": 0.1}, "n_residuals": 10, "iterations": 1, "converged": True,
               "cost": {"initial": 1.0, "final": 0.5}, "s2": s * s, "quality": q, "sv_threshold": 1e-6,
               "parameters": [{"name": n, "config": 1.0, "initial": 1.0, "fitted": f, "identified": bool(i), "standard_error": 0.1,
                               "relative_standard_error": 0.1} for n, f, i in zip(ident.problem.spec.names, fitted, identified, strict=True)],
               "singular_values": [1.0, 1.0], "singular_values_relative": [1.0, 1.0], "unidentified_combinations": [],
               "determined_combinations": [], "residual_rms": {}, "residual_rms_over_noise": {}, "timing": {"total_fit_s": 0.0, "first_jacobian_incl_compile_s": 0.0}}
    md = report_markdown(summary, "rec.npz", "c.toml")
    assert ("Every fitted parameter is identified" in md) == all(identified)
    assert all(a in md for a in says)


TUNE = str(REPO / "configs" / "tune_proposed.toml")
STANDARD = str(REPO / "configs" / "tune_standard.toml")
TUNE_CASES = [
    ("tune-no-distribution", lambda d: [TUNE, "--set", "tune.dist={}", "--out", str(d / "o")], "tune.dist: no scenario distribution"),
    ("race-no-distribution", lambda d: ["race", TUNE, "--set", "tune.dist={}", "--out", str(d / "o")], "tune.dist: no scenario distribution"),
    ("tune-resume-and-force", lambda d: [TUNE, "--resume", "--force", "--out", str(d / "o")], "--force"),
    ("tune-train-samples-beyond-memory", lambda d: [TUNE, "--set", "tune.train_samples=1000000000", "--out", str(d / "o")], "tune.train_samples"),
    ("tune-iterations-beyond-budget", lambda d: [TUNE, "--set", "tune.iterations=100000000", "--out", str(d / "o")], "tune.iterations"),
    ("race-subtable-unknown-key", lambda d: ["race", TUNE, "--set", "tune.lbfgsb.nope=4", "--out", str(d / "o")], "tune.lbfgsb.nope"),
    ("race-subtable-bad-value", lambda d: ["race", TUNE, "--set", "tune.lbfgsb.starts=0", "--out", str(d / "o")], "tune.lbfgsb.starts"),
    ("tune-four-part-key", lambda d: [TUNE, "--set", "tune.lbfgsb.starts.x=1", "--out", str(d / "o")], "tune.lbfgsb.starts.x"),
    # an empty path is not the current directory (argparse's Path("") would be)
    ("tune-out-empty", lambda d: [TUNE, "--out", ""], "argument --out: empty path"),
    ("race-out-empty", lambda d: ["race", TUNE, "--out", ""], "argument --out: empty path"),
    ("compare-out-empty", lambda d: ["compare", TUNE, STANDARD, "--out", ""], "argument --out: empty path"),
    ("evaluate-out-empty", lambda d: ["evaluate", TUNE, "--out", ""], "argument --out: empty path"),
    ("grad-cost-out-empty", lambda d: ["grad-cost", TUNE, "--out", ""], "argument --out: empty path"),
    ("plot-dir-empty", lambda d: ["plot", ""], "argument dir: empty path"),
    # the budgets of evaluate and grad-cost, in their own process and before setup
    ("evaluate-iterations-beyond-budget", lambda d: ["evaluate", TUNE, "--set", "tune.iterations=100000000", "--out", str(d / "o")], "tune.iterations"),
    ("grad-cost-train-samples-beyond-budget", lambda d: ["grad-cost", TUNE, "--set", "tune.train_samples=1000000000"], "tune.train_samples"),
    ("grad-cost-starts-beyond-budget", lambda d: ["grad-cost", TUNE, "--starts", "1000000000"], "--starts (with tune.train_samples)"),
    # 1e5 starts: within the work budget, a reverse-mode batch of terabytes on any machine
    ("grad-cost-starts-beyond-memory", lambda d: ["grad-cost", TUNE, "--starts", "100000"], "--starts (with tune.train_samples): a reverse-mode gradient"),
]


@pytest.mark.parametrize("argv_of,key", [c[1:] for c in TUNE_CASES], ids=[c[0] for c in TUNE_CASES])
def test_tune_refuses_a_run_that_would_do_nothing_useful(argv_of, key, tmp_path, capsys, no_work):
    from tuning.cli import main

    argv = argv_of(tmp_path)
    before = _tree(tmp_path)
    assert _exit_status(main, argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and key in err, err
    assert _tree(tmp_path) == before


def test_tune_whose_every_step_was_skipped_exits_non_zero_with_the_reason(tmp_path, monkeypatch, capsys):
    """A run whose every step was skipped (non-finite gradients) writes its outputs and exits 1 saying so."""
    import types

    import tuning.report
    import tuning.train

    fake = types.SimpleNamespace(history=[{}] * 5, skipped=4)
    monkeypatch.setattr(tuning.train, "train", lambda *a, **k: fake)

    def write(result, out):
        (out / "report.md").write_text("report\n")
        return {"wall_time_s": 0.0, "on_bounds": []}

    monkeypatch.setattr(tuning.report, "write_outputs", write)
    from tuning.cli import main

    assert main([TUNE, "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "every one of the 4 steps was skipped" in err, err
    fake.skipped = 1
    assert main([TUNE, "--out", str(tmp_path / "p")]) == 0


def test_identify_independent_record_beyond_the_budget_is_refused(tmp_path, capsys):
    """`fatjax-identify independent --rate` at an extreme rate: refused naming --rate before the record is generated."""
    from fatjax.identify.cli import main

    cfg = tmp_path / "id.toml"
    cfg.write_text(f'include = "{CIRCLE}"\n[identify]\nfit = ["wall.stiffness"]\n')
    before = _tree(tmp_path)
    assert main(["independent", str(cfg), "--rate", "1e9", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--rate: 2 s at 1e+09 Hz is a record of 2e+09" in err, err
    assert _tree(tmp_path) == before


def test_convergence_with_a_zero_reference_reports_absolute_errors(monkeypatch, capsys):
    """`fatjax convergence` whose converged run has mse_current = 0 (a division by the reference before):
    absolute errors, said so, exit 0, no traceback. The rollout is a fake: only the report is tested."""
    import types

    import fatjax.sim.rollout

    def fake(params, static):
        return types.SimpleNamespace(metrics=types.SimpleNamespace(mse_task=1e-3 * (1 + 1e-4 * static.n_steps % 3), mse_current=0.0, peak_voltage=100.0, diverged=False))

    monkeypatch.setattr(fatjax.sim.rollout, "rollout", fake)
    from fatjax.cli.main import main

    assert main(["convergence", CIRCLE, "--set", "simulation.duration=0.02", "--dt-max", "5e-3", "--growth", "1.1", "--uniform", "1e-3"]) == 0
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err and "(absolute: the reference is 0)" in out, out


def test_an_interrupted_run_leaves_the_folder_as_found_or_marked(tmp_path):
    """Ctrl-C before anything was written: the folder is as it was (a new one removed); after a file was
    written, the hard exit's abandon_all (fatjax.util.interrupt) leaves INCOMPLETE saying so and no lock."""
    from fatjax.util import rundir
    from fatjax.util.io import atomic_write_text

    out = tmp_path / "o"
    with pytest.raises(KeyboardInterrupt), rundir.run_dir(out, "--out", "x"):
        raise KeyboardInterrupt
    assert not out.exists()
    rd = rundir.RunDir(out, "--out", "y").__enter__()
    atomic_write_text(out / "a.csv", "1\n")
    rundir.abandon_all()
    assert "ended early (interrupted)" in (out / rundir.INCOMPLETE).read_text() and "a.csv" in (out / rundir.INCOMPLETE).read_text()
    assert not (out / rundir.LOCK).exists() and rd not in rundir._ACTIVE
    # A second run interrupted before it wrote anything leaves the first run's marker as it was: that run is
    # still unfinished (it used to delete it), whether the interrupt unwinds or the hard exit settles it.
    before = (out / rundir.INCOMPLETE).read_text()
    with pytest.raises(KeyboardInterrupt), rundir.run_dir(out, "--out", "z"):
        raise KeyboardInterrupt
    assert (out / rundir.INCOMPLETE).read_text() == before and not (out / rundir.LOCK).exists()
    rundir.RunDir(out, "--out", "w").__enter__()
    rundir.abandon_all()
    assert (out / rundir.INCOMPLETE).read_text() == before and not (out / rundir.LOCK).exists()


def test_an_interrupt_while_a_run_claims_its_folder_leaves_no_lock(tmp_path, monkeypatch):
    """Ctrl-C between taking the lock and writing the marker: the lock is released and an earlier
    run's INCOMPLETE is put back (the run is registered for the hard exit from the lock on)."""
    from fatjax.util import rundir

    out = tmp_path / "o"
    out.mkdir()
    (out / rundir.INCOMPLETE).write_text("started earlier: x\nended early (interrupted); finished files: a.csv\n")
    before = (out / rundir.INCOMPLETE).read_text()
    real, calls = rundir.atomic_write_text, []

    def interrupted_once(path, text):
        calls.append(path)
        if len(calls) == 1:
            raise KeyboardInterrupt
        return real(path, text)

    monkeypatch.setattr(rundir, "atomic_write_text", interrupted_once)
    with pytest.raises(KeyboardInterrupt):
        rundir.RunDir(out, "--out", "y").__enter__()
    assert not (out / rundir.LOCK).exists() and not rundir._ACTIVE
    assert (out / rundir.INCOMPLETE).read_text() == before
