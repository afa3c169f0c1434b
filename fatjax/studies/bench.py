"""`fatjax bench`: speed at equal accuracy, against the solvers a user would pick instead.

Every solver integrates the same closed-loop vector field (fatjax.sim.rollout.closed_loop,
through fatjax.studies.peers) on one case: the paper's circle with the 4 kg payload on
[0.8, 1.5) s, proposed controller, paper gains, 2 s, float64, one process.

1. A converged reference: diffrax Dopri8 at rtol 1e-11 (the payload switch times as
   jump times) and fatjax's own scheme on a very fine graded grid; their agreement is
   printed, and errors are relative to the Dopri8 values.
2. Accuracy of fatjax at the defaults (and of every shipped config at its defaults, against
   its own fine-grid reference), relative error of mse_task and mse_current.
3. A work-precision table and figure: fatjax on graded and uniform grids, diffrax Tsit5 with
   a PID controller at rtol 1e-4, 1e-6, 1e-8, scipy solve_ivp RK45, DOP853 and LSODA.
4. Batches (vmap over payload masses 0-4 kg): fatjax at B = 1024 against diffrax's vmap at
   its best batch size; the gradient of the mean mse_task over 8 payload masses w.r.t. Kp
   (fatjax and diffrax's default adjoint) and fatjax's forward pass of the same batch.
5. The shipped tuning job (`fatjax-tune configs/tune_proposed.toml`) end to end in a fresh
   process, twice: the second run finds its compiled programs in JAX's persistent cache.

Times are medians over repeats of wall-clock time, with the process CPU time beside them
(on a shared machine the wall clock also counts waiting for a core: the load average and
the steal time of the run are printed). Ratios are taken within this one run, and each target
ratio of two programs (fatjax against diffrax, a gradient against its forward pass, the two
formulations) round by round: the programs are called in turn (fatjax.util.timing.alternated)
and the ratio is the median of the rounds' ratios, so that the machine's speed, which can
change by 2x within a minute here, cancels; the range over the rounds is printed beside it.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fatjax.config.load import CONVERGED_GRID
from fatjax.controllers import registry
from fatjax.util.timing import alternated, round_ratio, timed
from fatjax.util.xla import codegen_summary

TARGETS = {
    "single_vs_diffrax": 10.0,  # one rollout, vs diffrax Tsit5 rtol 1e-4, at equal or better accuracy
    "single_vs_scipy": 500.0,  # vs scipy RK45 rtol 1e-6
    "batch_vs_diffrax": 10.0,  # per rollout in a B = 1024 batch, vs diffrax's vmap at its best B
    "grad_vs_diffrax": 10.0,  # gradient per scenario, vs diffrax's default adjoint
    "grad_over_forward": 3.0,  # gradient at most 3x fatjax's own forward pass of the same batch
    "tune_job_s": 20.0,  # the shipped tuning job, wall incl. compilation
    "tune_grad_compile_s": 10.0,  # its gradient's compilation
    "accuracy": 1e-4,  # relative error of mse_task and mse_current at the defaults
    "batch_us_per_scenario_step": 0.5,  # B = 1024: wall time per scenario and step, microseconds
}
# The tuning configs (graded grid, etd4), checked at their defaults and at a large current gain;
# their objective reads mse_task and the peak voltage, so those are the metrics judged.
TUNE_CONFIGS = ("tune_proposed.toml", "tune_standard.toml", "tune_nominal.toml")
TUNE_KC = 1000.0
CASE = "circle_payload.toml"
METRICS = ("mse_task", "mse_current")
# Every shipped 2-link scenario under every registered controller; the 3-link circle under its
# own controller.kind (None: the config's).
def shipped() -> list[tuple[str, str | None]]:
    """(config file, controller) pairs whose default grid the bench checks."""
    pairs: list[tuple[str, str | None]] = [
        (f"{case}.toml", kind) for case in ("circle", "circle_payload", "square", "square_payload") for kind in registry.names()
    ]
    return [*pairs, ("circle_3link.toml", None)]


# ----------------------------------------------------------------------------- helpers
def machine() -> dict[str, Any]:
    """CPU model, cores usable, load average, versions, devices."""
    import jax

    model = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, val = line.partition(":")
                if key.strip() == "model name":
                    model = val.strip()
                    break
    except OSError:
        pass
    devices = jax.devices()
    return {"cpu": model, "cores": usable_cores(), "load_average": _loadavg(), "python": platform.python_version(),
            "jax": jax.__version__, "devices": [str(d) for d in devices], "platform": devices[0].platform,
            "codegen": codegen_summary()}


def _loadavg() -> list[float] | None:
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def cpu_ticks() -> list[int] | None:
    """The machine-wide `cpu` line of /proc/stat (user nice system idle iowait irq softirq steal ...), or None."""
    try:
        with open("/proc/stat") as f:
            first = f.readline().split()
        return [int(v) for v in first[1:]] if first and first[0] == "cpu" else None
    except (OSError, ValueError):
        return None


def steal_fraction(start: list[int] | None, end: list[int] | None) -> float | None:
    """Share of all CPU time between two cpu_ticks() that the hypervisor gave to other guests
    (a virtual machine's steal time: it stretches wall-clock times but not process CPU time)."""
    if start is None or end is None or len(start) < 8 or len(end) < 8:
        return None
    delta = [b - a for a, b in zip(start[:8], end[:8], strict=True)]
    total = sum(delta)
    return delta[7] / total if total > 0 else None


def usable_cores() -> int:
    """CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _configs_dir() -> Path:
    from fatjax.config.load import repository_config_dir

    return repository_config_dir()


def _load(name: str, over: dict[str, Any] | None = None):
    from fatjax.config.load import load_config

    return load_config(_configs_dir() / name, over or {})


def _problem(over: dict[str, Any] | None = None, name: str = CASE):
    from fatjax.config.load import build

    return build(_load(name, over), save_every=0)


def rel_errors(values: dict[str, float], ref: dict[str, float]) -> dict[str, float]:
    """|value / ref - 1| per metric of `values` (ref may hold more)."""
    return {k: abs(float(values[k]) / float(ref[k]) - 1.0) for k in values}


def _metrics_of(m: Any) -> dict[str, float]:
    return {k: float(getattr(m, k)) for k in METRICS}


# ----------------------------------------------------------------------------- measurements
def reference(quick: bool) -> dict[str, Any]:
    """The converged values: diffrax Dopri8 rtol 1e-11 and the own fine grid."""
    import jax

    from fatjax.sim.rollout import rollout
    from fatjax.studies.peers import diffrax_solve

    params, static = _problem(CONVERGED_GRID)
    own = _metrics_of(rollout(params, static).metrics)
    out: dict[str, Any] = {"own_fine": own, "own_fine_steps": static.n_steps}
    params, static = _problem()
    rtol, atol = (1e-9, 1e-11) if quick else (1e-11, 1e-13)
    m, steps = jax.jit(lambda p: diffrax_solve(p, static, rtol, atol, "dopri8"))(params)
    out["dopri8"] = {k: float(v) for k, v in m.items()}
    out["dopri8_rtol"], out["dopri8_steps"] = rtol, int(steps)
    out["agreement"] = rel_errors(own, out["dopri8"])
    return out


def shipped_accuracy() -> list[dict[str, Any]]:
    """Each shipped config at its defaults against its own fine-grid run."""
    from fatjax.config.load import build
    from fatjax.sim.rollout import rollout

    rows = []
    for name, kind in shipped():
        over = {"controller.kind": kind} if kind is not None else {}
        params, static = build(_load(name, over), save_every=0)
        kind = static.controller
        default = _metrics_of(rollout(params, static).metrics)
        fine = _metrics_of(rollout(*build(_load(name, {**over, **CONVERGED_GRID}), save_every=0)).metrics)
        rows.append({"config": name, "controller": kind, "steps": static.n_steps, "grid": static.grid.describe(),
                     "errors": rel_errors(default, fine)})
    return rows


def tuning_accuracy() -> list[dict[str, Any]]:
    """Each tuning config at its defaults and at Kc = TUNE_KC against its own fine-grid run
    (mse_task, mse_current, peak_voltage)."""
    from fatjax.config.load import build
    from fatjax.sim.rollout import rollout

    def of(m: Any) -> dict[str, float]:
        return {k: float(getattr(m, k)) for k in ("mse_task", "mse_current", "peak_voltage")}

    rows = []
    for name in TUNE_CONFIGS:
        kind = _load(name)["controller"]["kind"]
        for over, label in (({}, "paper gains"), ({f"{kind}.Kc": [TUNE_KC] * 2}, f"Kc = {TUNE_KC:g}")):
            params, static = build(_load(name, over), save_every=0)
            default = of(rollout(params, static).metrics)
            fine = of(rollout(*build(_load(name, {**over, **CONVERGED_GRID}), save_every=0)).metrics)
            rows.append({"config": name, "controller": kind, "gains": label, "steps": static.n_steps,
                         "integrator": static.integrator, "errors": rel_errors(default, fine)})
    return rows


def fatjax_points(ref: dict[str, float], repeats: int) -> list[dict[str, Any]]:
    """One rollout (save_every 0) of fatjax on its default grid and on other grids."""
    from fatjax.sim.rollout import rollout, rollout_reference

    settings = [
        ("fatjax graded (default)", {}),
        ("fatjax graded dt_max 2.5e-4", {"simulation.dt_max": 2.5e-4}),
        ("fatjax graded dt_max 5e-4", {"simulation.dt_max": 5e-4}),
        ("fatjax graded growth 1.1", {"simulation.growth": 1.1}),
        ("fatjax uniform dt 1e-4", {"simulation.dt": 1e-4}),
        ("fatjax uniform dt 2e-4", {"simulation.dt": 2e-4}),
        ("fatjax uniform dt 5e-4", {"simulation.dt": 5e-4}),
        # The exponential schemes on the default grid (docs/performance.md: why rk4 stays the default).
        ("fatjax etd4 graded", {"simulation.integrator": "etd4"}),
        ("fatjax lawson4 graded", {"simulation.integrator": "lawson4"}),
    ]
    rows = []
    for label, over in settings:
        params, static = _problem(over)
        t = timed(lambda p=params, s=static: rollout(p, s).metrics, repeats)
        family = next((f"fatjax {k}" for k in ("etd4", "lawson4") if k in label), "fatjax graded" if "graded" in label else "fatjax uniform")
        rows.append({"method": label, "family": family, "steps": static.n_steps,
                     "wall_s": t["wall_s"], "cpu_s": t["cpu_s"], "errors": rel_errors(_metrics_of(t["value"]), ref)})
    # The second formulation must pay for itself: the straightforward one on the default grid.
    params, static = _problem()
    t = timed(lambda: rollout_reference(params, static).metrics, max(1, repeats // 2))
    rows.append({"method": "fatjax graded, straightforward", "family": "fatjax straightforward formulation", "steps": static.n_steps,
                 "wall_s": t["wall_s"], "cpu_s": t["cpu_s"], "errors": rel_errors(_metrics_of(t["value"]), ref)})
    return rows


def diffrax_points(ref: dict[str, float], repeats: int, rtols: tuple[float, ...]) -> list[dict[str, Any]]:
    """diffrax Tsit5 + PIDController (atol = 1e-3 rtol), jit-compiled, one rollout."""
    import jax

    from fatjax.studies.peers import diffrax_solve

    params, static = _problem()
    rows = []
    for rtol in rtols:
        fn = jax.jit(lambda p, r=rtol: diffrax_solve(p, static, r, 1e-3 * r, "tsit5"))
        t = timed(lambda f=fn: f(params), repeats)
        m, steps = t["value"]
        rows.append({"method": f"diffrax Tsit5 rtol {rtol:g}", "family": "diffrax Tsit5", "rtol": rtol, "steps": int(steps),
                     "wall_s": t["wall_s"], "cpu_s": t["cpu_s"], "errors": rel_errors({k: float(v) for k, v in m.items()}, ref)})
    return rows


def scipy_points(ref: dict[str, float], repeats: int, methods: tuple[tuple[str, float], ...]) -> list[dict[str, Any]]:
    """scipy solve_ivp on the same (jit-compiled) field, split at the payload switches."""
    from fatjax.studies.peers import scipy_solve

    params, static = _problem()
    rows = []
    for method, rtol in methods:
        t = timed(lambda m=method, r=rtol: scipy_solve(params, static, m, r, 1e-3 * r), repeats, warmup=0)  # seconds a call: no warm-up run
        m, nfev = t["value"]
        rows.append({"method": f"scipy {method} rtol {rtol:g}", "family": f"scipy {method}", "rtol": rtol, "nfev": nfev,
                     "wall_s": t["wall_s"], "cpu_s": t["cpu_s"], "errors": rel_errors(m, ref)})
    return rows


def _payload_batch(params, batch: int):
    """`params` repeated `batch` times along a leading axis, with payload masses 0..4 kg."""
    import jax
    import jax.numpy as jnp

    from fatjax.runs.batch import replace

    masses = jnp.linspace(0.0, 4.0, batch)
    return jax.vmap(lambda m: replace(params, {"payload.mass": m}))(masses)


def batches(repeats: int, fatjax_batch: int, diffrax_batches: tuple[int, ...], shared: bool = False) -> dict[str, Any]:
    """Per-rollout time in vmapped batches over payload masses 0..4 kg, every parameter leaf batched
    (the whole Params repeated per scenario); with `shared`, also as fatjax.simulate_batch runs a
    batch, only the varied leaf (payload.mass) batched and the rest shared by the scenarios (under
    "fatjax_shared", "diffrax_shared", "diffrax_shared_best"), for both solvers."""
    import jax
    import jax.numpy as jnp

    from fatjax.runs.batch import replace
    from fatjax.sim.rollout import rollout
    from fatjax.studies.peers import diffrax_solve

    params, static = _problem()

    def rows(fatjax_fn, diffrax_fn, batch_of) -> tuple[dict[str, Any], list[dict[str, Any]]]:
        # fatjax's batch and diffrax's batches, each compiled by a first call, then called in turn
        # (alternated): the batch ratio is taken round by round.
        calls = {("fatjax", fatjax_batch): (fatjax_fn, batch_of(fatjax_batch)),
                 **{("diffrax", b): (diffrax_fn, batch_of(b)) for b in diffrax_batches}}
        t = alternated({key: (lambda f=fn, x=x: f(x)) for key, (fn, x) in calls.items()}, repeats)  # first call: compilation

        def row(key):
            b, x = key[1], t[key]
            return {"batch": b, "wall_s": x["wall_s"], "cpu_s": x["cpu_s"], "per_rollout_s": x["wall_s"] / b,
                    "per_rollout_cpu_s": x["cpu_s"] / b, "walls": x["walls"], "cpus": x["cpus"]}

        return ({**row(("fatjax", fatjax_batch)), "first_call_s": t["fatjax", fatjax_batch]["first_call_s"]},
                [row(("diffrax", b)) for b in diffrax_batches])

    out: dict[str, Any] = {}
    out["fatjax"], out["diffrax"] = rows(jax.jit(jax.vmap(lambda p: rollout(p, static).metrics.mse_task)),
                                         jax.jit(jax.vmap(lambda p: diffrax_solve(p, static, 1e-4, 1e-7, "tsit5")[0]["mse_task"])),
                                         lambda b: _payload_batch(params, b))
    out["diffrax_best"] = min(out["diffrax"], key=lambda r: r["per_rollout_s"])
    if shared:
        def masses(b):
            return jnp.linspace(0.0, 4.0, b)

        out["fatjax_shared"], out["diffrax_shared"] = rows(
            jax.jit(jax.vmap(lambda m: rollout(replace(params, {"payload.mass": m}), static).metrics.mse_task)),
            jax.jit(jax.vmap(lambda m: diffrax_solve(replace(params, {"payload.mass": m}), static, 1e-4, 1e-7, "tsit5")[0]["mse_task"])),
            masses)
        out["diffrax_shared_best"] = min(out["diffrax_shared"], key=lambda r: r["per_rollout_s"])
    return out


def gradients(repeats: int, batch: int) -> dict[str, Any]:
    """d(mean mse_task over `batch` payload masses)/d(Kp) (one scalar, both joints' Kp): fatjax reverse mode,
    fatjax forward mode (jax.jvp through rollout_direct: what tune.mode = "auto" takes for one tuned
    scalar), fatjax's forward pass of the same batch, diffrax's default adjoint (Tsit5 rtol 1e-4)."""
    import jax
    import jax.numpy as jnp

    from fatjax.runs.batch import replace
    from fatjax.sim.rollout import rollout, rollout_direct
    from fatjax.studies.peers import diffrax_solve

    params, static = _problem()
    pb = _payload_batch(params, batch)

    def with_kp(p, kp):
        return replace(p, {"proposed.Kp": kp})

    def mean_mse_task(run):
        return lambda kp: jnp.mean(jax.vmap(lambda p: run(with_kp(p, kp), static).metrics.mse_task)(pb))

    obj_fatjax, obj_direct = mean_mse_task(rollout), mean_mse_task(rollout_direct)

    def grad_forward_mode(kp):
        return jax.jvp(obj_direct, (kp,), (jnp.ones_like(kp),))[1]

    def obj_diffrax(kp):
        return jnp.mean(jax.vmap(lambda p: diffrax_solve(with_kp(p, kp), static, 1e-4, 1e-7, "tsit5")[0]["mse_task"])(pb))

    kp0 = params.controller.gains.Kp[0]
    fns = {"fatjax_forward": jax.jit(obj_fatjax), "fatjax_grad": jax.jit(jax.grad(obj_fatjax)),
           "fatjax_jvp": jax.jit(grad_forward_mode), "diffrax_grad": jax.jit(jax.grad(obj_diffrax))}
    t = alternated({name: (lambda f=fn: f(kp0)) for name, fn in fns.items()}, repeats)  # the ratios round by round
    out: dict[str, Any] = {"batch": batch}
    for name in fns:
        out[name] = {"wall_s": t[name]["wall_s"], "cpu_s": t[name]["cpu_s"], "first_call_s": t[name]["first_call_s"],
                     "value": float(t[name]["value"]),
                     "per_scenario_s": t[name]["wall_s"] / batch, "per_scenario_cpu_s": t[name]["cpu_s"] / batch,
                     "walls": t[name]["walls"], "cpus": t[name]["cpus"]}
    return out


def tuning_job(config: str = "tune_proposed.toml") -> dict[str, Any]:
    """`fatjax-tune CONFIG --out TMP` in fresh processes, twice, sharing a persistent
    compilation cache in a fresh folder (the first run fills it, the second reads it)."""
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "FATJAX_CACHE_DIR": os.path.join(tmp, "cache")}
        for i in range(2):
            cmd = [sys.executable, "-m", "tuning.cli", str(_configs_dir() / config), "--out", os.path.join(tmp, f"run{i}")]
            t0 = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800, cwd=str(_configs_dir().parent))
            wall = time.perf_counter() - t0
            row: dict[str, Any] = {"wall_s": wall, "returncode": proc.returncode}
            if proc.returncode != 0:
                row["error"] = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
            runs.append(row)
    # What the persistent cache saves is the compilation (the runs are otherwise identical).
    return {"config": config, "cold": runs[0], "warm": runs[1], "compile_s": runs[0]["wall_s"] - runs[1]["wall_s"]}


SINGLE = ("fatjax graded (default)", "fatjax graded, straightforward", "diffrax Tsit5 rtol 0.0001")


def single_rows(rounds: int) -> dict[str, Any]:
    """One rollout of the bench's case by the three programs of the single-rollout ratios (`SINGLE`:
    fatjax's two formulations, diffrax Tsit5 rtol 1e-4), each compiled by its first call
    ("first_call_s"), then called in turn for `rounds` rounds (fatjax.util.timing.alternated: the
    ratios are taken round by round, so a change of the machine's speed cancels)."""
    import jax

    from fatjax.sim.rollout import rollout, rollout_reference
    from fatjax.studies.peers import diffrax_solve

    params, static = _problem()
    fns = {SINGLE[0]: jax.jit(lambda p: rollout(p, static).metrics),
           SINGLE[1]: jax.jit(lambda p: rollout_reference(p, static).metrics),
           SINGLE[2]: jax.jit(lambda p: diffrax_solve(p, static, 1e-4, 1e-7, "tsit5"))}
    timings = alternated({label: (lambda f=fn: f(params)) for label, fn in fns.items()}, rounds)  # first call: compilation
    return {label: {k: t[k] for k in ("wall_s", "cpu_s", "walls", "cpus", "first_call_s")} for label, t in timings.items()}


def codegen_rows(repeats: int, batch: int, diffrax_batches: tuple[int, ...] = (16,)) -> dict[str, Any]:
    """The rows that XLA:CPU's loop code generation moves (fatjax.util.xla), in this process's setting:
    one rollout of fatjax (both formulations) and of diffrax Tsit5 rtol 1e-4, a fatjax batch of
    `batch` and diffrax's of `diffrax_batches`, and the 8-scenario gradients (`gradients`). Times only: the
    arithmetic is the main run's, to rounding."""
    import jax

    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    rows: dict[str, Any] = {"codegen": codegen_summary(), **single_rows(3 * repeats)}
    rows["batch"] = batches(repeats, batch, diffrax_batches)
    rows["gradient"] = gradients(repeats, 8)
    return rows


def other_codegen(repeats: int, batch: int, diffrax_batches: tuple[int, ...] = (16,)) -> dict[str, Any]:
    """`codegen_rows` in a fresh process under the other whole-loop-kernel setting than this
    process's (fatjax.util.xla.other_loop_flags), on the CPU, with no compilation cache: XLA reads
    its flags once per process, so the bench measures the second setting there, on the same vector
    field and machine. {"error": ...} when it cannot run (never raises: the main run's measurements
    are kept)."""
    from fatjax.util.xla import other_loop_flags

    other = other_loop_flags(os.environ.get("XLA_FLAGS", ""))
    if other is None:
        return {"error": "skipped: XLA_FLAGS hold the user's own xla_backend_extra_options"}
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update({"XLA_FLAGS": other, "FATJAX_CACHE_DIR": "off", "FATJAX_XLA_DEFAULTS": "off", "JAX_PLATFORMS": "cpu"})
    code = ("import json, sys; from fatjax.studies.bench import codegen_rows; "
            f"print('BENCH-JSON ' + json.dumps(codegen_rows({int(repeats)}, {int(batch)}, {tuple(int(b) for b in diffrax_batches)!r})))")
    try:
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=1800)
    except (OSError, subprocess.TimeoutExpired) as err:
        return {"error": f"{type(err).__name__}: {err}"}
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("BENCH-JSON ")), None)
    if proc.returncode != 0 or line is None:
        return {"error": (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]}
    return json.loads(line[len("BENCH-JSON "):])


def bench_gpu(repeats: int) -> dict[str, Any] | None:
    """On a GPU: scenario-steps/s for B up to 65,536 (as far as memory goes); None without one."""
    import jax

    from fatjax.sim.rollout import rollout

    if not any(d.platform == "gpu" for d in jax.devices()):
        return None
    params, static = _problem()
    rows = []
    for b in (1024, 4096, 16384, 65536):
        try:
            fn = jax.jit(jax.vmap(lambda p: rollout(p, static).metrics.mse_task))
            pb = _payload_batch(params, b)
            t = timed(lambda f=fn, x=pb: f(x), repeats)
            rows.append({"batch": b, "wall_s": t["wall_s"], "scenario_steps_per_s": b * static.n_steps / t["wall_s"]})
        except Exception as err:  # noqa: BLE001 - out of memory ends the sweep
            rows.append({"batch": b, "error": str(err).splitlines()[0][:200]})
            break
    return {"rows": rows}


# ----------------------------------------------------------------------------- the run
def matmul_peak(n: int = 1024, repeats: int = 5) -> dict[str, float]:
    """This machine's measured float64 arithmetic peak: an n x n matmul (2 n^3 flops) through XLA
    on every core, the fastest of `repeats` (flop/s)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n)))
    f = jax.jit(lambda x: x @ x)
    t = timed(lambda: f(a), repeats)
    return {"n": n, "flops_per_s": 2.0 * n**3 / t["best_wall_s"], "cpu_flops_per_s": 2.0 * n**3 / max(t["best_cpu_s"], 1e-12)}


def batch_floor() -> dict[str, Any]:
    """The arithmetic floor of a scenario-step: XLA's flop count of one straightforward RK4 step of the
    bench case's closed loop (plant + controller + metrics integrands, fatjax.studies.scaling.step_flops)
    over this machine's measured float64 peak (matmul_peak). A floor, not a forecast: it assumes every
    flop at matmul throughput, which scalar-heavy code of this size does not reach."""
    from fatjax.studies.scaling import step_flops

    params, static = _problem()
    _, flops = step_flops(params, static)
    peak = matmul_peak()
    return {"flops_per_step": flops, **peak, "us_per_scenario_step": 1e6 * flops / peak["flops_per_s"]}


def run(quick: bool = False, tune: bool = True, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """All measurements; `quick`: fewer repeats, fewer peers, smaller batches (said in the output)."""
    import jax

    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    say = log or (lambda s: None)
    r = 2 if quick else 5
    res: dict[str, Any] = {"quick": quick, "machine": machine()}
    ticks0 = cpu_ticks()
    say("converged reference (diffrax Dopri8, own fine grid) ...")
    res["reference"] = reference(quick)
    ref = res["reference"]["dopri8"]
    if not quick:
        say("accuracy of every shipped config at its defaults ...")
        res["shipped"] = shipped_accuracy()
        say("accuracy of the tuning configs' grid ...")
        res["tuning_grid"] = tuning_accuracy()
    say("fatjax on several grids ...")
    points = fatjax_points(ref, r)
    say("diffrax Tsit5 ...")
    points += diffrax_points(ref, r, (1e-4, 1e-6) if quick else (1e-4, 1e-6, 1e-8))
    say("scipy solve_ivp (seconds each) ...")
    points += scipy_points(ref, 1, (("RK45", 1e-6),) if quick else (("RK45", 1e-6), ("DOP853", 1e-8), ("LSODA", 1e-6)))
    res["points"] = points
    say("the single-rollout ratios' three programs, called in turn ...")
    res["single"] = single_rows(3 * r)
    say("batches ...")
    res["batch"] = batches(2 * r, 256 if quick else 1024, (16,) if quick else (16, 64), shared=True)
    res["floor"] = batch_floor()
    say("gradients ...")
    res["gradient"] = gradients(3 * r, 8)
    say("the other XLA:CPU loop setting, in a fresh process ...")
    res["other_codegen"] = other_codegen(r, 256 if quick else 1024, (16,) if quick else (16, 64))
    res["gpu"] = bench_gpu(2)
    if tune and not quick:
        say("the shipped tuning job, twice in fresh processes ...")
        res["tuning"] = tuning_job()
    res["machine"]["load_average_end"] = _loadavg()
    res["machine"]["steal_fraction"] = steal_fraction(ticks0, cpu_ticks())
    try:
        import resource

        res["machine"]["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB
    except (ImportError, OSError):
        res["machine"]["peak_rss_mb"] = None
    try:
        res["ratios"] = ratios(res)
    except Exception as err:  # an arithmetic bug must not lose minutes of measurements: they are still reported and saved
        res["ratios"], res["ratios_error"] = None, f"{type(err).__name__}: {err}"
    return res


def _point(res: dict[str, Any], method: str) -> dict[str, Any]:
    return next(p for p in res["points"] if p["method"] == method)


def _us_per_step(row: dict[str, Any], steps: int) -> float:
    """A batch row's wall time per scenario and step (us)."""
    return 1e6 * row["per_rollout_s"] / steps


def batch_us_per_scenario_step(res: dict[str, Any]) -> float:
    """The batch's wall time per scenario and step (us), on the default graded grid's steps."""
    return _us_per_step(res["batch"]["fatjax"], _point(res, "fatjax graded (default)")["steps"])


def _ratio(num: dict[str, Any], den: dict[str, Any], key: str, scale: float) -> float:
    """scale * num / den of two timed rows (key "walls": wall time, "cpus": CPU time): the median of
    the ratios round by round where the two were called in turn (fatjax.util.timing.alternated),
    else (a bench.json from before 2026-12-24) the ratio of their medians."""
    rr = round_ratio(num, den, key, scale)
    if rr is not None:
        return rr["median"]
    if "per_rollout_s" in num and "per_rollout_s" in den:  # batch rows: their per-rollout times carry the scale
        k = "per_rollout_s" if key == "walls" else "per_rollout_cpu_s"
        return num[k] / den[k]
    k = "wall_s" if key == "walls" else "cpu_s"
    return scale * num[k] / den[k]


def _speed_ratios(ours: dict[str, Any], dfx: dict[str, Any], straight: dict[str, Any] | None, batch: dict[str, Any],
                  gradient: dict[str, Any], steps: int, equal: bool) -> dict[str, Any]:
    """The speed ratios of one code generation's rows (the main run's, or `other_codegen`'s) and,
    under "met", whether each speed target is met (the ones against diffrax only at equal accuracy)."""
    b, g = batch, gradient
    bs = b.get("fatjax_shared")  # the batch as fatjax.simulate_batch runs it (a bench.json from before has none)
    # name: (numerator row, denominator row, scale); a ratio is None where a row is absent (an older bench.json)
    pairs: dict[str, tuple[Any, Any, float]] = {
        "single_vs_diffrax": (dfx, ours, 1.0),
        "fast_over_straightforward": (straight, ours, 1.0),
        "batch_vs_diffrax": (b["diffrax_best"], b["fatjax"], b["fatjax"]["batch"] / b["diffrax_best"]["batch"]),
        "batch_shared_vs_diffrax": (None if bs is None else b["diffrax_shared_best"], bs,
                                    1.0 if bs is None else bs["batch"] / b["diffrax_shared_best"]["batch"]),
        "grad_vs_diffrax": (g["diffrax_grad"], g["fatjax_grad"], 1.0),
        "grad_over_forward": (g["fatjax_grad"], g["fatjax_forward"], 1.0),
        "jvp_over_forward": (g.get("fatjax_jvp"), g["fatjax_forward"], 1.0),
        "jvp_vs_diffrax": (g["diffrax_grad"], g.get("fatjax_jvp"), 1.0),
    }
    r: dict[str, Any] = {"rounds": {}}
    for name, (num, den, scale) in pairs.items():
        for suffix, key in (("", "walls"), ("_cpu", "cpus")):
            r[name + suffix] = None if num is None or den is None else _ratio(num, den, key, scale)
        if num is not None and den is not None:
            r["rounds"][name] = round_ratio(num, den, "walls", scale)
    r.update({
        "batch_diffrax_best": b["diffrax_best"]["batch"],
        "batch_us_per_scenario_step": _us_per_step(b["fatjax"], steps),
        "batch_scenario_steps_per_s": steps / b["fatjax"]["per_rollout_s"],
    })
    r["batch_shared_diffrax_best"] = None if bs is None else b["diffrax_shared_best"]["batch"]
    r["batch_shared_us_per_scenario_step"] = None if bs is None else _us_per_step(bs, steps)
    r["met"] = {
        "single_vs_diffrax": equal and r["single_vs_diffrax"] >= TARGETS["single_vs_diffrax"],
        "batch_vs_diffrax": equal and r["batch_vs_diffrax"] >= TARGETS["batch_vs_diffrax"],
        "batch_us_per_scenario_step": r["batch_us_per_scenario_step"] <= TARGETS["batch_us_per_scenario_step"],
        "grad_vs_diffrax": r["grad_vs_diffrax"] >= TARGETS["grad_vs_diffrax"],
        "grad_over_forward": r["grad_over_forward"] <= TARGETS["grad_over_forward"],
        "jvp_over_forward": None if r["jvp_over_forward"] is None else r["jvp_over_forward"] <= TARGETS["grad_over_forward"],
        "jvp_vs_diffrax": None if r["jvp_vs_diffrax"] is None else r["jvp_vs_diffrax"] >= TARGETS["grad_vs_diffrax"],
        "batch_shared_vs_diffrax": None if bs is None else equal and r["batch_shared_vs_diffrax"] >= TARGETS["batch_vs_diffrax"],
        "batch_shared_us_per_scenario_step": None if bs is None else r["batch_shared_us_per_scenario_step"] <= TARGETS["batch_us_per_scenario_step"],
    }
    return r


def ratios(res: dict[str, Any]) -> dict[str, Any]:
    """The target ratios of this run, each with whether it is met."""
    ours = _point(res, "fatjax graded (default)")
    dfx = _point(res, "diffrax Tsit5 rtol 0.0001")
    sp = _point(res, "scipy RK45 rtol 1e-06")
    worst_ours = max(ours["errors"].values())
    equal = worst_ours <= max(dfx["errors"].values())  # accuracy = the worse of the two metrics' relative errors
    straight = next((p for p in res["points"] if p["method"] == "fatjax graded, straightforward"), None)
    single = res.get("single")  # the three programs called in turn (a bench.json from before 2026-12-24 has none)
    if single:
        speed = _speed_ratios(single[SINGLE[0]], single[SINGLE[2]], single[SINGLE[1]], res["batch"], res["gradient"], ours["steps"], equal)
    else:
        speed = _speed_ratios(ours, dfx, straight, res["batch"], res["gradient"], ours["steps"], equal)
    out: dict[str, Any] = {
        "accuracy_default": worst_ours,
        "as_accurate_as_diffrax": equal,
        "single_vs_scipy": sp["wall_s"] / ours["wall_s"],
        "single_vs_scipy_cpu": sp["cpu_s"] / ours["cpu_s"],
        **speed,
    }
    tg = res.get("tuning_grid") or []
    out["tuning_grid_worst"] = max((max(r["errors"]["mse_task"], r["errors"]["peak_voltage"]) for r in tg), default=None)
    out["tuning_grid_worst_current"] = max((r["errors"]["mse_current"] for r in tg), default=None)
    tune = res.get("tuning")
    out["tune_job_s"] = None if not tune or tune["cold"].get("error") else tune["cold"]["wall_s"]
    out["tune_job_warm_s"] = None if not tune or tune["warm"].get("error") else tune["warm"]["wall_s"]
    out["tune_grad_compile_s"] = None if not tune or tune["cold"].get("error") or tune["warm"].get("error") else tune["compile_s"]
    oc = res.get("other_codegen")
    if oc and "error" not in oc:
        try:  # a partial second run must not cost the main targets
            out["other"] = {"codegen": oc["codegen"], **_speed_ratios(
                oc["fatjax graded (default)"], oc["diffrax Tsit5 rtol 0.0001"], oc["fatjax graded, straightforward"],
                oc["batch"], oc["gradient"], ours["steps"], equal)}
        except (KeyError, TypeError, ZeroDivisionError) as err:
            out["other_error"] = f"{type(err).__name__}: {err}"
    out["met"] = {
        **speed["met"],
        "accuracy": worst_ours <= TARGETS["accuracy"],
        "single_vs_scipy": equal and out["single_vs_scipy"] >= TARGETS["single_vs_scipy"],
        "tuning_grid": None if out["tuning_grid_worst"] is None else out["tuning_grid_worst"] <= TARGETS["accuracy"],
        "tuning_grid_current": None if out["tuning_grid_worst_current"] is None else out["tuning_grid_worst_current"] <= TARGETS["accuracy"],
        "tune_job_s": None if out["tune_job_s"] is None else out["tune_job_s"] <= TARGETS["tune_job_s"],
        "tune_grad_compile_s": None if out["tune_grad_compile_s"] is None else out["tune_grad_compile_s"] <= TARGETS["tune_grad_compile_s"],
    }
    return out


# ----------------------------------------------------------------------------- report
def _t(wall: float, cpu: float) -> str:
    return f"{_ms(wall)} (cpu {_ms(cpu)})"


def _ms(s: float) -> str:
    return f"{s * 1e3:8.1f} ms" if s < 10 else f"{s:8.2f} s "


def _gradient_lines(g: dict[str, Any], unit: str = "") -> list[str]:
    """The gradient rows (`gradients`' result) of the report, per scenario."""
    return [f"  {label:<28} {_t(g[key]['per_scenario_s'], g[key]['per_scenario_cpu_s'])}{unit}   first call incl. compile {g[key]['first_call_s']:.1f} s"
            for key, label in (("fatjax_forward", "fatjax forward (value only)"), ("fatjax_grad", "fatjax reverse mode"),
                               ("fatjax_jvp", "fatjax forward mode (jvp)"), ("diffrax_grad", "diffrax default adjoint")) if key in g]


def _rng(rt: dict[str, Any], name: str, digits: int = 1) -> str:
    """"N rounds LOW-HIGHx, ": the range of a target ratio (of wall times) over the N rounds of its
    alternated timing (empty for a bench.json from before 2026-12-24, whose ratios are of medians)."""
    rr = (rt.get("rounds") or {}).get(name)
    return "" if not rr else f"{rr['rounds']} rounds {rr['low']:.{digits}f}-{rr['high']:.{digits}f}x, "


def _mark(ok: bool | None) -> str:
    return "not run" if ok is None else "met" if ok else "NOT met"


def report(res: dict[str, Any]) -> str:
    m = res["machine"]
    lines = ["fatjax bench: one rollout of the paper's circle with the 4 kg payload (proposed controller, 2 s, float64),",
             "every solver on the same closed-loop vector field; medians of wall-clock time, process CPU time beside it",
             f"machine: {m['cpu']}, {m['cores']} cores usable, jax {m['jax']} on {m['platform']}"
             + (f"; {m['codegen']}" if m.get("codegen") else "")]
    if m.get("load_average"):
        la0, la1 = m["load_average"], m.get("load_average_end") or m["load_average"]
        lines.append(f"load average (1/5/15 min) at start {' '.join(f'{x:.1f}' for x in la0)}, at end {' '.join(f'{x:.1f}' for x in la1)}")
    if m.get("steal_fraction") is not None:
        lines.append(f"steal time during the run: {100 * m['steal_fraction']:.1f}% (it stretches wall times, not CPU times)")
    if res.get("quick"):
        lines.append("QUICK MODE: fewer repeats, peers and batch sizes; Dopri8 at rtol 1e-9; no tuning job; the targets need a full run")
    rf = res["reference"]
    d8 = rf["dopri8"]
    lines += ["", "converged reference",
              f"  diffrax Dopri8 rtol {rf['dopri8_rtol']:g} ({rf['dopri8_steps']} steps): mse_task {d8['mse_task']:.12g}, mse_current {d8['mse_current']:.12g}",
              f"  fatjax fine graded grid ({rf['own_fine_steps']} steps):   mse_task {rf['own_fine']['mse_task']:.12g}, mse_current {rf['own_fine']['mse_current']:.12g}",
              f"  agreement: mse_task {rf['agreement']['mse_task']:.1e}, mse_current {rf['agreement']['mse_current']:.1e} (relative); errors below are against Dopri8"]
    if res.get("shipped"):
        lines += ["", "accuracy of each shipped config at its defaults (relative error against its own fine-grid run; target 1e-4)"]
        for row in res["shipped"]:
            e = row["errors"]
            ok = max(e.values()) <= TARGETS["accuracy"]
            lines.append(f"  {row['config']:<20} {row['controller']:<9} {row['steps']:>6} steps  mse_task {e['mse_task']:.1e}  "
                         f"mse_current {e['mse_current']:.1e}  {_mark(ok)}")
    if res.get("tuning_grid"):
        lines += ["", "the tuning configs' grid (graded, etd4, no dt set), against their own fine-grid run; "
                  "the objective's metrics (mse_task, peak voltage) judged, target 1e-4"]
        for row in res["tuning_grid"]:
            e = row["errors"]
            ok = max(e["mse_task"], e["peak_voltage"]) <= TARGETS["accuracy"]
            lines.append(f"  {row['config']:<19} {row['gains']:<12} {row['integrator']:<5} {row['steps']:>6} steps  mse_task {e['mse_task']:.1e}  "
                         f"peak_voltage {e['peak_voltage']:.1e}  {_mark(ok)}   (mse_current {e['mse_current']:.1e})")
    lines += ["", "work-precision: one rollout (relative errors of mse_task and mse_current)"]
    for p in res["points"]:
        n = f"{p['steps']:>6} steps" if "steps" in p else f"{p['nfev']:>6} f-evals"
        lines.append(f"  {p['method']:<30} {n}  {_t(p['wall_s'], p['cpu_s'])}   task {p['errors']['mse_task']:.1e}  current {p['errors']['mse_current']:.1e}")
    if res.get("single"):
        sg = res["single"]
        lines += ["", f"the single-rollout ratios' programs, called in turn ({len(sg[SINGLE[0]]['walls'])} rounds; medians)"]
        lines += [f"  {label:<30} {_t(sg[label]['wall_s'], sg[label]['cpu_s'])}" for label in SINGLE]
    b = res["batch"]
    lines += ["", "batches (vmap over payload masses 0-4 kg), per rollout; every parameter batched (the whole Params per scenario)",
              f"  fatjax  B={b['fatjax']['batch']:<5} {_t(b['fatjax']['per_rollout_s'], b['fatjax']['per_rollout_cpu_s'])}"
              f"   (whole batch {b['fatjax']['wall_s']:.2f} s, first call incl. compile {b['fatjax']['first_call_s']:.1f} s)"]
    for row in b["diffrax"]:
        lines.append(f"  diffrax B={row['batch']:<4} {_t(row['per_rollout_s'], row['per_rollout_cpu_s'])}   (Tsit5 rtol 1e-4)")
    if b.get("fatjax_shared"):
        fs = b["fatjax_shared"]
        lines += ["  only the mass batched, the rest shared by the scenarios (as fatjax.simulate_batch and the sweeps run a batch):",
                  f"  fatjax  B={fs['batch']:<5} {_t(fs['per_rollout_s'], fs['per_rollout_cpu_s'])}"
                  f"   (whole batch {fs['wall_s']:.2f} s, first call incl. compile {fs['first_call_s']:.1f} s)"]
        for row in b["diffrax_shared"]:
            lines.append(f"  diffrax B={row['batch']:<4} {_t(row['per_rollout_s'], row['per_rollout_cpu_s'])}   (Tsit5 rtol 1e-4)")
    fl = res.get("floor")
    if fl:
        lines.append(f"  floor: {fl['flops_per_step']:.0f} flops a step (XLA's count, one straightforward RK4 step) / "
                     f"{fl['flops_per_s']:.3g} flop/s (float64 {fl['n']}x{fl['n']} matmul, all cores) = "
                     f"{fl['us_per_scenario_step']:.3f} us a scenario-step; the B={b['fatjax']['batch']} batch takes "
                     f"{batch_us_per_scenario_step(res) / fl['us_per_scenario_step']:.0f}x it")
    g = res["gradient"]
    lines += ["", f"gradient of the mean mse_task over {g['batch']} payload masses w.r.t. Kp, per scenario", *_gradient_lines(g)]
    if res.get("gpu"):
        lines += ["", "GPU batch sweep"] + [f"  B={row['batch']:<6} " + (f"{row['scenario_steps_per_s']:.3g} scenario-steps/s" if "error" not in row else row["error"])
                                            for row in res["gpu"]["rows"]]
    oc = res.get("other_codegen")
    if oc:
        lines += ["", "the same solvers under the other XLA:CPU loop setting (a fresh process, no compilation cache; fatjax.util.xla)"]
        if "error" in oc:
            lines.append(f"  FAILED: {oc['error']}")
        elif any(k not in oc for k in ("codegen", "fatjax graded (default)", "fatjax graded, straightforward",
                                        "diffrax Tsit5 rtol 0.0001", "batch", "gradient")):
            lines.append("  INCOMPLETE: the second run's results lack rows (bench.json has what came back)")
        else:
            lines.append(f"  {oc['codegen']}")
            for label in ("fatjax graded (default)", "fatjax graded, straightforward", "diffrax Tsit5 rtol 0.0001"):
                x = oc[label]
                lines.append(f"  {label:<30} {_t(x['wall_s'], x['cpu_s'])}   first call incl. compile {x['first_call_s']:.1f} s")
            ob = oc["batch"]
            lines.append(f"  fatjax  B={ob['fatjax']['batch']:<5} {_t(ob['fatjax']['per_rollout_s'], ob['fatjax']['per_rollout_cpu_s'])} a rollout"
                         f"   (first call incl. compile {ob['fatjax']['first_call_s']:.1f} s)")
            for row in ob["diffrax"]:
                lines.append(f"  diffrax B={row['batch']:<4} {_t(row['per_rollout_s'], row['per_rollout_cpu_s'])} a rollout   (Tsit5 rtol 1e-4)")
            lines += _gradient_lines(oc["gradient"], " a scenario")
    tune = res.get("tuning")
    if tune:
        lines += ["", f"the shipped tuning job (fatjax-tune configs/{tune['config']}), fresh processes sharing a new compilation cache"]
        for key in ("cold", "warm"):
            x = tune[key]
            lines.append(f"  {key:<5} {x['wall_s']:7.1f} s wall" + (f"  FAILED: {x['error']}" if x.get("error") else ""))
        lines.append(f"  compilation (cold - warm)  {tune['compile_s']:.1f} s")
    rt = res["ratios"]
    if rt is None:
        lines += ["", f"targets: NOT computed ({res.get('ratios_error', 'no ratios')}); the measurements above are in bench.json"]
        return "\n".join(lines)
    met = rt["met"]
    lines += ["", "targets (at equal or better accuracy than diffrax Tsit5 rtol 1e-4, the worse metric's error against the worse: "
              + ("yes" if rt["as_accurate_as_diffrax"] else "NO, so the speed targets count as not met") + ")",
              *(["  each speed ratio against diffrax or fatjax's own forward pass is the median of its rounds' ratios: the two programs",
                 "  called in turn, so that a change of the machine's speed falls on both (the range over the rounds beside it)"]
                if any((rt.get("rounds") or {}).values()) else []),
              f"  accuracy at the defaults       {rt['accuracy_default']:9.1e}    target <= 1e-4: {_mark(met['accuracy'])}",
              f"  one rollout vs diffrax         {rt['single_vs_diffrax']:9.1f}x  ({_rng(rt, 'single_vs_diffrax')}cpu {rt['single_vs_diffrax_cpu']:.1f}x)  target >= 10x: {_mark(met['single_vs_diffrax'])}",
              f"  one rollout vs scipy RK45      {rt['single_vs_scipy']:9.1f}x  (cpu {rt['single_vs_scipy_cpu']:.1f}x)  target >= 500x: {_mark(met['single_vs_scipy'])}",
              f"  batch per rollout vs diffrax   {rt['batch_vs_diffrax']:9.1f}x  ({_rng(rt, 'batch_vs_diffrax')}cpu {rt['batch_vs_diffrax_cpu']:.1f}x)  target >= 10x: {_mark(met['batch_vs_diffrax'])}",
              f"  batch, per scenario-step       {rt['batch_us_per_scenario_step']:9.2f} us ({rt['batch_scenario_steps_per_s']:.3g} scenario-steps/s, "
              f"B = {b['fatjax']['batch']})  target <= 0.5 us: {_mark(met['batch_us_per_scenario_step'])}",
              *([f"  batch per rollout vs diffrax   {rt['batch_shared_vs_diffrax']:9.1f}x  ({_rng(rt, 'batch_shared_vs_diffrax')}cpu {rt['batch_shared_vs_diffrax_cpu']:.1f}x)  target >= 10x: "
                 f"{_mark(met['batch_shared_vs_diffrax'])}   (only the mass batched; diffrax's best B = {rt['batch_shared_diffrax_best']})",
                 f"  batch, per scenario-step       {rt['batch_shared_us_per_scenario_step']:9.2f} us  target <= 0.5 us: "
                 f"{_mark(met['batch_shared_us_per_scenario_step'])}   (only the mass batched)"]
                if rt.get("batch_shared_vs_diffrax") is not None else []),
              f"  gradient vs diffrax            {rt['grad_vs_diffrax']:9.1f}x  ({_rng(rt, 'grad_vs_diffrax')}cpu {rt['grad_vs_diffrax_cpu']:.1f}x)  target >= 10x: {_mark(met['grad_vs_diffrax'])}"
              "   (reverse mode)",
              f"  gradient / own forward         {rt['grad_over_forward']:9.2f}x  ({_rng(rt, 'grad_over_forward', 2)}cpu {rt['grad_over_forward_cpu']:.2f}x)  target <= 3x: {_mark(met['grad_over_forward'])}"
              "   (reverse mode)"]
    if rt.get("jvp_vs_diffrax") is not None:
        lines.append(f"  gradient vs diffrax            {rt['jvp_vs_diffrax']:9.1f}x  ({_rng(rt, 'jvp_vs_diffrax')}cpu {rt['jvp_vs_diffrax_cpu']:.1f}x)  target >= 10x: "
                     f"{_mark(met['jvp_vs_diffrax'])}   (forward mode)")
    if rt.get("jvp_over_forward") is not None:
        lines.append(f"  gradient / own forward         {rt['jvp_over_forward']:9.2f}x  ({_rng(rt, 'jvp_over_forward', 2)}cpu {rt['jvp_over_forward_cpu']:.2f}x)  target <= 3x: "
                     f"{_mark(met['jvp_over_forward'])}   (forward mode: tune.mode = \"auto\" for this one tuned scalar)")
    if rt.get("fast_over_straightforward") is not None:
        lines.append(f"  fast / straightforward formulation {rt['fast_over_straightforward']:5.2f}x  ({_rng(rt, 'fast_over_straightforward', 2)}cpu {rt['fast_over_straightforward_cpu']:.2f}x)  "
                     "kept while >= 2x (it must pay for itself)")
    o = rt.get("other")
    if rt.get("other_error"):
        lines.append(f"  under the other loop setting: ratios NOT computed ({rt['other_error']})")
    if o:
        om = o["met"]
        lines += [f"  under the other loop setting ({o['codegen']}), the same vector fields and accuracy:",
                  f"    one rollout vs diffrax       {o['single_vs_diffrax']:9.1f}x  (cpu {o['single_vs_diffrax_cpu']:.1f}x)  target >= 10x: "
                  f"{_mark(om['single_vs_diffrax'])}",
                  f"    batch per rollout vs diffrax {o['batch_vs_diffrax']:9.1f}x  (its best batch there, B = {o['batch_diffrax_best']})  "
                  f"target >= 10x: {_mark(om['batch_vs_diffrax'])}",
                  f"    batch, per scenario-step     {o['batch_us_per_scenario_step']:9.2f} us  target <= 0.5 us: "
                  f"{_mark(om['batch_us_per_scenario_step'])}",
                  f"    gradient vs diffrax          {o['grad_vs_diffrax']:9.1f}x  target >= 10x: {_mark(om['grad_vs_diffrax'])}   (reverse mode)",
                  *([f"    gradient vs diffrax          {o['jvp_vs_diffrax']:9.1f}x  target >= 10x: {_mark(om['jvp_vs_diffrax'])}   (forward mode)"]
                    if o.get("jvp_vs_diffrax") is not None else []),
                  f"    gradient / own forward       {o['grad_over_forward']:9.2f}x  target <= 3x: {_mark(om['grad_over_forward'])}   (reverse mode)",
                  *([f"    gradient / own forward       {o['jvp_over_forward']:9.2f}x  target <= 3x: {_mark(om['jvp_over_forward'])}   (forward mode)"]
                    if o.get("jvp_over_forward") is not None else []),
                  f"    fast / straightforward       {o['fast_over_straightforward']:9.2f}x  (the fast formulation must pay for itself: >= 2x)"]
    if met.get("tuning_grid") is not None:
        lines.append(f"  tuning configs' grid, objective {rt['tuning_grid_worst']:8.1e}    target <= 1e-4: {_mark(met['tuning_grid'])}"
                     f"   (mse_current {rt['tuning_grid_worst_current']:.1e}: {_mark(met['tuning_grid_current'])})")
    if rt["tune_job_s"] is not None:
        lines.append(f"  tuning job, cold              {rt['tune_job_s']:9.1f} s   (warm {rt['tune_job_warm_s']:.1f} s)  target <= 20 s: {_mark(met['tune_job_s'])}")
    if rt["tune_grad_compile_s"] is not None:
        lines.append(f"  tuning compilation (cold-warm) {rt['tune_grad_compile_s']:8.1f} s   target <= 10 s: {_mark(met['tune_grad_compile_s'])}")
    return "\n".join(lines)


def figure(res: dict[str, Any], path: str | Path) -> Path:
    """The work-precision diagram: relative error of mse_current and of mse_task against wall time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fatjax.util.io import atomic_savefig

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    families: dict[str, list[dict[str, Any]]] = {}
    for p in res["points"]:
        families.setdefault(p["family"], []).append(p)
    for ax, key in zip(axes, ("mse_current", "mse_task"), strict=True):
        for fam, pts in families.items():
            pts = sorted(pts, key=lambda p: p["wall_s"])
            xs, ys = [p["wall_s"] for p in pts], [max(p["errors"][key], 1e-16) for p in pts]
            style = "o-" if fam.startswith("fatjax") else "s--"
            ax.plot(xs, ys, style, label=fam)
        d = _point(res, "fatjax graded (default)")
        ax.plot([d["wall_s"]], [max(d["errors"][key], 1e-16)], "k*", markersize=14, label="fatjax default")
        ax.axhline(TARGETS["accuracy"], color="grey", lw=0.8, ls=":")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("wall time of one rollout (s)")
        ax.set_ylabel(f"relative error of {key}")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("work-precision, paper's circle with 4 kg payload, 2 s (fatjax bench)", fontsize=10)
    fig.tight_layout()
    out = atomic_savefig(fig, path, dpi=110)
    plt.close(fig)
    return Path(out)

