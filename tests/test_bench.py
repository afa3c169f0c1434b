"""fatjax.studies.bench: its ratio arithmetic and targets, its report and figure on a made-up result,
and the command's bad input. The measurements themselves are timings and are not tested
(the targets are reported by `fatjax bench`, not asserted)."""

import subprocess
import sys

import pytest

from fatjax.studies.bench import TARGETS, figure, ratios, rel_errors, report, steal_fraction


def _point(method, family, wall, task, current, steps=1000):
    return {"method": method, "family": family, "steps": steps, "wall_s": wall, "cpu_s": wall,
            "errors": {"mse_task": task, "mse_current": current}}


def _fake(ours_wall=0.01, ours_err=2e-5, dfx_wall=0.1, dfx_err=1e-4, scipy_wall=5.0, batch_ours=0.002, batch_dfx=0.03,
          grad=0.05, forward=0.02, grad_dfx=0.3, jvp=0.07, tune=None):
    per = {"wall_s": 1.0, "cpu_s": 1.0}
    res = {
        "machine": {"cpu": "x", "cores": 2, "jax": "0", "platform": "cpu"},
        "reference": {"dopri8": {"mse_task": 1.0, "mse_current": 2.0}, "dopri8_rtol": 1e-11, "dopri8_steps": 9,
                      "own_fine": {"mse_task": 1.0, "mse_current": 2.0}, "own_fine_steps": 10, "agreement": {"mse_task": 0.0, "mse_current": 0.0}},
        "points": [_point("fatjax graded (default)", "fatjax graded", ours_wall, 1e-9, ours_err),
                   _point("fatjax uniform dt 1e-4", "fatjax uniform", 10 * ours_wall, 1e-9, 5e-4),
                   _point("diffrax Tsit5 rtol 0.0001", "diffrax Tsit5", dfx_wall, 1e-9, dfx_err),
                   _point("scipy RK45 rtol 1e-06", "scipy RK45", scipy_wall, 1e-7, 1e-6)],
        "batch": {"fatjax": {"batch": 1024, "per_rollout_s": batch_ours, "per_rollout_cpu_s": batch_ours, "wall_s": 1.0, "first_call_s": 1.0},
                  "diffrax": [{"batch": 16, "per_rollout_s": batch_dfx, "per_rollout_cpu_s": batch_dfx}],
                  "diffrax_best": {"batch": 16, "per_rollout_s": batch_dfx, "per_rollout_cpu_s": batch_dfx}},
        "gradient": {"batch": 8, **{k: {**per, "wall_s": v, "cpu_s": v, "per_scenario_s": v / 8, "per_scenario_cpu_s": v / 8, "first_call_s": 1.0}
                                    for k, v in (("fatjax_forward", forward), ("fatjax_grad", grad), ("fatjax_jvp", jvp),
                                                 ("diffrax_grad", grad_dfx)) if v is not None}},
        "tuning": tune,
        "floor": {"flops_per_step": 5000.0, "n": 1024, "flops_per_s": 1e10, "cpu_flops_per_s": 5e9, "us_per_scenario_step": 0.5},
    }
    res["ratios"] = ratios(res)
    return res


def test_ratios_arithmetic_and_targets():
    r = _fake()["ratios"]
    assert abs(r["single_vs_diffrax"] - 10.0) < 1e-9 and r["met"]["single_vs_diffrax"]
    assert abs(r["single_vs_scipy"] - 500.0) < 1e-9 and r["met"]["single_vs_scipy"]
    assert abs(r["batch_vs_diffrax"] - 15.0) < 1e-9 and r["met"]["batch_vs_diffrax"]
    assert abs(r["grad_vs_diffrax"] - 6.0) < 1e-9 and not r["met"]["grad_vs_diffrax"]
    assert abs(r["grad_over_forward"] - 2.5) < 1e-9 and r["met"]["grad_over_forward"]
    assert abs(r["jvp_over_forward"] - 3.5) < 1e-9 and r["met"]["jvp_over_forward"] is False
    assert abs(r["jvp_vs_diffrax"] - 0.3 / 0.07) < 1e-9 and r["met"]["jvp_vs_diffrax"] is False
    assert r["met"]["accuracy"] and r["as_accurate_as_diffrax"]
    assert r["met"]["tune_job_s"] is None and TARGETS["tune_job_s"] == 20.0


def test_speed_targets_need_equal_accuracy():
    # 20x faster than diffrax, but less accurate than it: the speed targets are not met.
    r = _fake(ours_wall=0.005, ours_err=3e-4)["ratios"]
    assert r["single_vs_diffrax"] > 10 and not r["as_accurate_as_diffrax"]
    assert not r["met"]["single_vs_diffrax"] and not r["met"]["batch_vs_diffrax"] and not r["met"]["accuracy"]


def test_tuning_job_targets():
    tune = {"config": "t.toml", "cold": {"wall_s": 19.0}, "warm": {"wall_s": 8.0}, "compile_s": 11.0}
    r = _fake(tune=tune)["ratios"]
    assert r["met"]["tune_job_s"] and not r["met"]["tune_grad_compile_s"] and r["tune_job_warm_s"] == 8.0


def test_report_and_figure(tmp_path):
    res = _fake()
    text = report(res)
    assert "one rollout vs diffrax" in text and "target >= 10x: met" in text and "target >= 10x: NOT met" in text
    # the floor line: 5000 flops / 1e10 flop/s = 0.5 us; the batch's 2 us a scenario-step (2 ms / 1000 steps) is 4x it
    assert "floor: 5000 flops a step" in text and "= 0.500 us a scenario-step; the B=1024 batch takes 4x it" in text
    out = figure(res, tmp_path / "wp.png")
    assert out.stat().st_size > 1000 and not list(tmp_path.glob("*.tmp*"))


def test_rel_errors():
    e = rel_errors({"mse_task": 1.1, "mse_current": 0.5}, {"mse_task": 1.0, "mse_current": 1.0})
    assert abs(e["mse_task"] - 0.1) < 1e-12 and abs(e["mse_current"] - 0.5) < 1e-12
    # every metric it is given (the tuning configs' rows judge peak_voltage too; ratios() reads it)
    e = rel_errors({"mse_task": 1.0, "peak_voltage": 3.0}, {"mse_task": 2.0, "mse_current": 1.0, "peak_voltage": 2.0})
    assert set(e) == {"mse_task", "peak_voltage"} and abs(e["peak_voltage"] - 0.5) < 1e-12


def test_bench_bad_json_targets_are_one_line_errors_before_the_run(tmp_path, capsys):
    from fatjax.cli.main import main

    (tmp_path / "a_file").write_text("x")
    for target, words in ((tmp_path / "no" / "such" / "b.json", "does not exist"), (tmp_path, "is a directory"),
                          (tmp_path / "a_file" / "b.json", "does not exist")):
        assert main(["bench", "--quick", "--json", str(target)]) == 2  # returns before any measurement
        out, err = capsys.readouterr()
        assert err.count("\n") == 1 and "--json" in err and words in err and out == ""


@pytest.mark.slow
def test_python_dash_m_gives_the_one_line_error_too(tmp_path):
    # `python -m fatjax.cli.main` runs cli.py as __main__; its errors must still be the one-line kind.
    proc = subprocess.run([sys.executable, "-m", "fatjax.cli.main", "bench", "--json", str(tmp_path / "no" / "b.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr


def test_steal_fraction():
    start = [100, 0, 50, 800, 0, 0, 0, 50, 0, 0]
    end = [200, 0, 100, 1500, 0, 0, 0, 150, 0, 0]  # +100 user, +50 system, +700 idle, +100 steal
    assert abs(steal_fraction(start, end) - 100 / 950) < 1e-12
    assert steal_fraction(None, end) is None and steal_fraction(start, start) is None


def test_batch_per_scenario_step_and_tuning_grid_targets():
    res = _fake(batch_ours=0.0004)  # 0.4 ms a rollout of 1000 steps: 0.4 us a scenario-step
    r = res["ratios"]
    assert abs(r["batch_us_per_scenario_step"] - 0.4) < 1e-9 and r["met"]["batch_us_per_scenario_step"]
    assert not _fake(batch_ours=0.0006)["ratios"]["met"]["batch_us_per_scenario_step"]
    assert r["met"]["tuning_grid"] is None  # not measured: not claimed
    row = {"config": "t.toml", "controller": "proposed", "gains": "paper gains", "steps": 10, "integrator": "etd4",
           "errors": {"mse_task": 2e-5, "mse_current": 3e-2, "peak_voltage": 0.0}}
    res["tuning_grid"] = [row, {**row, "gains": "Kc = 1000", "errors": {**row["errors"], "mse_task": 2e-4}}]
    res["ratios"] = ratios(res)
    assert res["ratios"]["tuning_grid_worst"] == 2e-4 and not res["ratios"]["met"]["tuning_grid"]
    text = report(res)
    assert "per scenario-step" in text and "tuning configs' grid" in text and "NOT met" in text


def test_shared_batch_rows_their_targets_and_an_old_json_without_them():
    """The batch as fatjax.simulate_batch runs it (only the varied leaf batched): its own ratio
    against diffrax's shared batch and its own per-scenario-step mark; a bench.json from before the
    rows has None for them and a report without their lines."""
    res = _fake()
    assert res["ratios"]["batch_shared_vs_diffrax"] is None and res["ratios"]["met"]["batch_shared_vs_diffrax"] is None
    assert "only the mass batched" not in report(res)
    res["batch"]["fatjax_shared"] = {"batch": 1024, "per_rollout_s": 0.0004, "per_rollout_cpu_s": 0.0008, "wall_s": 0.4, "first_call_s": 1.0}
    res["batch"]["diffrax_shared"] = [{"batch": 64, "per_rollout_s": 0.002, "per_rollout_cpu_s": 0.004}]
    res["batch"]["diffrax_shared_best"] = res["batch"]["diffrax_shared"][0]
    r = ratios(res)
    assert abs(r["batch_shared_vs_diffrax"] - 5.0) < 1e-9 and r["met"]["batch_shared_vs_diffrax"] is False
    assert abs(r["batch_shared_us_per_scenario_step"] - 0.4) < 1e-9 and r["met"]["batch_shared_us_per_scenario_step"] is True
    assert r["batch_shared_diffrax_best"] == 64 and abs(r["batch_vs_diffrax"] - 15.0) < 1e-9  # the other row unchanged
    res["ratios"] = r
    text = report(res)
    assert "only the mass batched" in text and "5.0x" in text


def test_batch_floor_counts_the_step_and_measures_a_peak():
    """The floor's parts are real: XLA's flop count of a step (thousands for the 2-link closed loop)
    and a measured matmul throughput; the floor is their quotient."""
    from fatjax.studies.bench import batch_floor

    fl = batch_floor()
    assert 1e3 < fl["flops_per_step"] < 1e6 and fl["flops_per_s"] > 1e8
    assert fl["us_per_scenario_step"] == pytest.approx(1e6 * fl["flops_per_step"] / fl["flops_per_s"], rel=1e-12)


def test_report_of_a_run_whose_targets_failed_keeps_the_measurements():
    """A bug in the ratio arithmetic (fatjax.studies.bench.run catches it) must not lose a
    ten-minute run: the report prints every measurement and says the targets were not computed."""
    res = _fake()
    res["ratios"], res["ratios_error"] = None, "KeyError: 'peak_voltage'"
    text = report(res)
    assert "work-precision" in text and "fatjax  B=1024" in text
    assert text.rstrip().endswith("targets: NOT computed (KeyError: 'peak_voltage'); the measurements above are in bench.json")


def test_the_other_loop_setting_is_reported_beside_the_main_run():
    res = _fake()
    t = {"wall_s": 0.0, "cpu_s": 0.0, "first_call_s": 1.0}
    g = {k: {**t, "wall_s": v, "cpu_s": v, "per_scenario_s": v / 8, "per_scenario_cpu_s": v / 8} for k, v in
         (("fatjax_forward", 0.01), ("fatjax_grad", 0.025), ("diffrax_grad", 0.05))}
    res["other_codegen"] = {
        "codegen": "XLA:CPU loop emitters, whole-loop kernels",
        "fatjax graded (default)": {**t, "wall_s": 0.012, "cpu_s": 0.012},
        "fatjax graded, straightforward": {**t, "wall_s": 0.010, "cpu_s": 0.010},
        "diffrax Tsit5 rtol 0.0001": {**t, "wall_s": 0.006, "cpu_s": 0.006},
        "batch": {"fatjax": {"batch": 256, "per_rollout_s": 0.004, "per_rollout_cpu_s": 0.004, "first_call_s": 2.0},
                  "diffrax": [{"batch": 16, "per_rollout_s": 0.008, "per_rollout_cpu_s": 0.008}],
                  "diffrax_best": {"batch": 16, "per_rollout_s": 0.008, "per_rollout_cpu_s": 0.008}},
        "gradient": {"batch": 8, **g},
    }
    o = ratios(res)["other"]
    assert abs(o["single_vs_diffrax"] - 0.5) < 1e-12 and abs(o["fast_over_straightforward"] - 10 / 12) < 1e-12
    assert abs(o["batch_vs_diffrax"] - 2.0) < 1e-12 and abs(o["batch_us_per_scenario_step"] - 4.0) < 1e-9  # 4 ms / 1000 steps
    assert abs(o["grad_over_forward"] - 2.5) < 1e-12 and abs(o["grad_vs_diffrax"] - 2.0) < 1e-12
    res["ratios"] = ratios(res)
    text = report(res)
    assert "under the other loop setting (XLA:CPU loop emitters, whole-loop kernels)" in text
    assert "    one rollout vs diffrax             0.5x" in text
    res["other_codegen"] = {"error": "boom"}
    res["ratios"] = ratios(res)
    assert "FAILED: boom" in report(res) and "other" not in res["ratios"]
    res["other_codegen"] = {"codegen": "x", "batch": {}}  # a partial second run: the main targets stay computed
    res["ratios"] = ratios(res)
    assert res["ratios"]["met"]["single_vs_diffrax"] and "KeyError" in res["ratios"]["other_error"]
    assert "under the other loop setting: ratios NOT computed (KeyError" in report(res)


def test_forward_mode_gradient_row_and_its_target():
    res = _fake(jvp=0.05)
    assert abs(res["ratios"]["jvp_over_forward"] - 2.5) < 1e-9 and res["ratios"]["met"]["jvp_over_forward"]
    text = report(res)
    assert "fatjax forward mode (jvp)" in text
    assert "(forward mode: tune.mode = \"auto\" for this one tuned scalar)" in text and "(reverse mode)" in text
    old = _fake(jvp=None)  # a bench.json from before the row existed: no forward-mode line, no error
    assert old["ratios"]["jvp_over_forward"] is None and old["ratios"]["met"]["jvp_over_forward"] is None
    assert "forward mode" not in report(old)


def test_ratios_of_alternated_rows_are_taken_round_by_round():
    """Rows timed in turn (fatjax.util.timing.alternated, "walls" per round): each target ratio is the
    median of its rounds' ratios. Here a slow spell in two of five rounds stretches both programs, so
    the rounds' ratios stay at 12x while the ratio of the medians would read 3x (NOT met)."""
    spell = [1.0, 1.0, 1.0, 4.0, 4.0]

    def row(wall, **extra):
        walls = [wall * f for f in spell]
        return {"wall_s": sorted(walls)[2], "cpu_s": sorted(walls)[2], "walls": walls, "cpus": walls, **extra}

    res = _fake()
    # one rollout: fatjax 12x diffrax in every round, but its median falls in the slow spell and
    # diffrax's in the fast one (as two blocks of calls, one after the other, could take them)
    ours = {"walls": [0.01, 0.04, 0.04, 0.04, 0.01], "wall_s": 0.04}
    dfx = {"walls": [0.12, 0.48, 0.48, 0.48, 0.12], "wall_s": 0.12}
    for x in (ours, dfx):
        x["cpus"], x["cpu_s"] = x["walls"], x["wall_s"]
    res["single"] = {"fatjax graded (default)": {**ours, "first_call_s": 1.0},
                     "fatjax graded, straightforward": {**row(0.03), "first_call_s": 1.0},
                     "diffrax Tsit5 rtol 0.0001": {**dfx, "first_call_s": 1.0}}
    # the batch: fatjax B=1024 against diffrax B=16 in the same rounds, per rollout 20x; the rows'
    # medians (per_rollout_s) are set to read 10x, so that the test tells which the ratio took
    res["batch"]["fatjax"] = {**res["batch"]["fatjax"], **row(1.024), "per_rollout_s": 0.002, "per_rollout_cpu_s": 0.002}
    res["batch"]["diffrax"] = [{"batch": 16, **row(0.32), "per_rollout_s": 0.02, "per_rollout_cpu_s": 0.02}]
    res["batch"]["diffrax_best"] = res["batch"]["diffrax"][0]
    # the gradient: reverse mode 2x its forward and 7x faster than diffrax's, round by round (the
    # medians set to read otherwise: forward 0.01 s)
    for name, wall in (("fatjax_forward", 0.02), ("fatjax_grad", 0.04), ("fatjax_jvp", 0.05), ("diffrax_grad", 0.28)):
        res["gradient"][name].update(row(wall))
    res["gradient"]["fatjax_forward"]["wall_s"] = 0.01
    r = ratios(res)
    assert r["single_vs_diffrax"] == pytest.approx(12.0, rel=1e-12) and r["met"]["single_vs_diffrax"]
    assert dfx["wall_s"] / ours["wall_s"] == pytest.approx(3.0)  # the medians' ratio, not the one taken
    assert r["rounds"]["single_vs_diffrax"] == {"median": pytest.approx(12.0), "low": pytest.approx(12.0),
                                                "high": pytest.approx(12.0), "rounds": 5}
    # the straightforward formulation took 0.03 s outside the spell, 0.12 s in it: rounds' ratios 3, 0.75, 0.75, 3, 12
    assert r["fast_over_straightforward"] == pytest.approx(3.0)
    assert r["batch_vs_diffrax"] == pytest.approx(20.0) and r["met"]["batch_vs_diffrax"]
    assert r["grad_over_forward"] == pytest.approx(2.0) and r["grad_vs_diffrax"] == pytest.approx(7.0)
    assert r["jvp_over_forward"] == pytest.approx(2.5) and r["jvp_vs_diffrax"] == pytest.approx(5.6)
    res["ratios"] = r
    text = report(res)
    assert "each speed ratio against diffrax or fatjax's own forward pass is the median of its rounds' ratios" in text
    assert "12.0x  (5 rounds 12.0-12.0x, cpu 12.0x)" in text
    # rows timed on their own (a bench.json from before 2026-12-24): no claim of rounds in the report
    old = report(_fake())
    assert "median of its rounds' ratios" not in old and " rounds " not in old
    assert "the single-rollout ratios' programs, called in turn (5 rounds; medians)" in text
