"""fatjax.bench: its HLO kernel counter, its ratio arithmetic, and the command's bad input.

The measurements themselves are timings and are not tested (the performance targets are
reported by `fatjax bench`, not asserted)."""

import subprocess
import sys

import pytest

from fatjax.bench import TARGETS, loop_kernels, ratios, steal_fraction

HLO = """HloModule m

%body.1 (p: (s64[], f64[2])) -> (s64[], f64[2]) {
  %p = (s64[], f64[2]{0}) parameter(0)
  %gte = s64[] get-tuple-element(%p), index=0
  %c = s64[] constant(1)
  %add_fusion = s64[] fusion(%gte, %c), kind=kLoop, calls=%fused_add
  %x = f64[2]{0} get-tuple-element(%p), index=1
  %mul_fusion = f64[2]{0} fusion(%x), kind=kLoop, calls=%fused_mul
  %copy.1 = f64[2]{0} copy(%mul_fusion)
  ROOT %t = (s64[], f64[2]{0}) tuple(%add_fusion, %copy.1)
}

%cond.1 (p: (s64[], f64[2])) -> pred[] {
  %p = (s64[], f64[2]{0}) parameter(0)
  ROOT %lt = pred[] constant(true)
}

ENTRY %main (a: f64[2]) -> f64[2] {
  %a = f64[2]{0} parameter(0)
  %z = s64[] constant(0)
  %init = (s64[], f64[2]{0}) tuple(%z, %a)
  %w = (s64[], f64[2]{0}) while(%init), condition=%cond.1, body=%body.1
  ROOT %out = f64[2]{0} get-tuple-element(%w), index=1
}
"""


def test_loop_kernels_counts_the_loop_body_kernels():
    # two fusions and a copy; parameters, tuple plumbing and constants are not kernels
    assert loop_kernels(HLO) == 3
    assert loop_kernels("HloModule m\n") is None


def _fake(scipy_wall: float, single_wall: float, b1024_rate: float, sharded_rate: float | None, rev: float, compile_s: float,
          baseline_duration: float = 2.0) -> dict:
    t = {"wall_s": 1.0, "cpu_s": 1.0}
    res = {
        "baselines": {"duration_s": baseline_duration, "scipy_rk45": {"wall_s": scipy_wall, "cpu_s": scipy_wall},
                      "numpy_rk4": {"wall_s": 2.0, "cpu_s": 2.0}},
        "single": {"proposed": {"n_steps": 20000, "fast": {"wall_s": single_wall, "cpu_s": single_wall}, "reference": {"wall_s": 2 * single_wall}}},
        "batch": {"proposed": [{"batch": 1024, "scenario_steps_per_s": b1024_rate, "scenario_steps_per_cpu_s": b1024_rate}]},
        "gradient": {"proposed": {"reverse": {**t, "over_forward_wall": rev, "over_forward_cpu": rev},
                                  "forward_mode": {**t, "over_forward_wall": 5.0}}},
        "compile": {"proposed": {"compile_s": compile_s}},
        "flops_per_step": {"proposed": {"fast": {"requested": 4000.0}}},
        "sharded": {} if sharded_rate is None else {"scenario_steps_per_s": sharded_rate},
    }
    return res


def test_ratios_arithmetic_and_targets():
    # scipy 5 s per 20,000-step rollout; ours 0.05 s: exactly the 100x target
    r = ratios(_fake(5.0, 0.05, 20000 * 1024 / 5.0 / 2, None, 3.0, 4.9))
    assert abs(r["single_vs_scipy"] - 100.0) < 1e-9 and r["meets"]["single_vs_scipy"]
    assert abs(r["batch1024_vs_scipy"] - 512.0) < 1e-9 and not r["meets"]["batch1024_vs_scipy"]
    assert r["meets"]["reverse_over_forward"] and r["meets"]["compile_s"]
    assert r["single_vs_numpy_rk4"] == 2.0 / 0.05
    # the sharded run counts when it is the faster one
    r2 = ratios(_fake(5.0, 0.06, 20000 * 1024 / 5.0 / 2, 20000 * 1024 / 5.0, 3.1, 5.0))
    assert abs(r2["batch1024_sharded_vs_scipy"] - 1024.0) < 1e-9 and r2["meets"]["batch1024_vs_scipy"]
    assert not r2["meets"]["single_vs_scipy"] and not r2["meets"]["reverse_over_forward"] and not r2["meets"]["compile_s"]
    assert TARGETS["compile_s"] == 5.0
    # --quick: baselines on 0.2 s are scaled to 2 s (x10) before the ratios
    r3 = ratios(_fake(0.5, 0.05, 20000 * 1024 / 5.0 / 2, None, 3.0, 4.9, baseline_duration=0.2))
    assert abs(r3["single_vs_scipy"] - 100.0) < 1e-9 and abs(r3["batch1024_vs_scipy"] - 512.0) < 1e-9


def test_bench_bad_json_targets_are_one_line_errors_before_the_run(tmp_path, capsys):
    from fatjax.cli import main

    (tmp_path / "a_file").write_text("x")
    for target, words in ((tmp_path / "no" / "such" / "b.json", "does not exist"), (tmp_path, "is a directory"),
                          (tmp_path / "a_file" / "b.json", "does not exist")):
        assert main(["bench", "--quick", "--json", str(target)]) == 2  # returns before any measurement
        out, err = capsys.readouterr()
        assert err.count("\n") == 1 and "--json" in err and words in err and out == ""


@pytest.mark.slow
def test_python_dash_m_gives_the_one_line_error_too(tmp_path):
    # `python -m fatjax.cli` runs cli.py as __main__; its errors must still be the one-line kind.
    proc = subprocess.run([sys.executable, "-m", "fatjax.cli", "bench", "--json", str(tmp_path / "no" / "b.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr


def test_steal_fraction():
    start = [100, 0, 50, 800, 0, 0, 0, 50, 0, 0]
    end = [200, 0, 100, 1500, 0, 0, 0, 150, 0, 0]  # +100 user, +50 system, +700 idle, +100 steal
    assert abs(steal_fraction(start, end) - 100 / 950) < 1e-12
    assert steal_fraction(None, end) is None and steal_fraction(start, start) is None
