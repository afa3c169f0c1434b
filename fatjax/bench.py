"""`fatjax bench`: the rollout's speed, measured against scipy and numpy baselines in the same run.

Everything runs in one process (float32 in a subprocess, since jax_enable_x64 is
global), after warm-up; times are medians over repeats of wall-clock time, with the
process CPU time beside them (on a shared machine the wall clock also counts time the
process waited for a core; the load average is reported for that reason).

Measured: compile time; one 20,000-step rollout of the proposed controller on the
paper's circle (float64, float32); batch throughput in scenario-steps per second for
B = 1, 64, 1024 (vmap over the payload mass; the largest B also on a GPU when one is
present); the gradient of the batch objective (mean mse_task over the batch, w.r.t.
the gains) in reverse mode (checkpointed) and forward mode (jax.jacfwd) as multiples of
the forward pass, with XLA's temp-buffer sizes; the same for the standard controller;
the baselines on the same ODE: scipy.integrate.solve_ivp (RK45, rtol 1e-6, numpy
right-hand side) and a plain numpy RK4 loop at the same dt
(fatjax.baselines.numpy_reference); flops per step from XLA's cost analysis and the
achieved flop rate against a rough machine peak.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any

TARGETS = {
    "single_vs_scipy": 100.0,  # one 20,000-step rollout at least 100x faster than scipy
    "batch1024_vs_scipy": 1000.0,  # B = 1024: 1024 rollouts in the time scipy does one
    "reverse_over_forward": 3.0,  # reverse-mode gradient at most 3x the forward pass
    "compile_s": 5.0,  # compile under 5 s
}
PROPOSED_GAINS = ("Kp", "Kd", "Kc", "gamma_xi", "gamma_f")
STANDARD_GAINS = ("Lam", "Kd", "Kc", "qM", "qC", "qg", "qf")


# ----------------------------------------------------------------------------- helpers
def machine() -> dict[str, Any]:
    """CPU model, logical cores usable, load average, rough float64 peak (GFLOP/s), versions."""
    import jax

    model, mhz, flags = platform.processor() or "unknown", None, ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, val = line.partition(":")
                key, val = key.strip(), val.strip()
                if key == "model name" and model in ("unknown", "", "x86_64"):
                    model = val
                elif key == "cpu MHz" and mhz is None:
                    mhz = float(val)
                elif key == "flags" and not flags:
                    flags = val
    except OSError:
        pass
    cores = usable_cores()
    # float64 flops per cycle per core: 2 FMA units x vector width x 2.
    width = 8 if "avx512f" in flags.split() else 4 if "avx2" in flags.split() else 2
    peak = cores * (mhz or 2000.0) * 1e-3 * width * 2 * 2
    devices = jax.devices()
    return {
        "cpu": model,
        "cores": cores,
        "cpu_mhz": mhz,
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "peak_gflops_f64_rough": peak,
        "peak_assumption": f"{cores} cores x {mhz or 2000.0:.0f} MHz x {width * 4} flops/cycle (2 FMA units, {width}-wide float64)",
        "python": platform.python_version(),
        "jax": jax.__version__,
        "devices": [str(d) for d in devices],
        "platform": devices[0].platform,
    }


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


def _json_subprocess(code: str, env: dict[str, str]) -> dict[str, Any]:
    """Run `python -c code` (a worker printing one JSON line last) and return that JSON, or {"error": last stderr line}."""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=1800)
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit {proc.returncode}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def timed(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> dict[str, Any]:
    """Median wall and process-CPU seconds of fn() over `repeats` runs after `warmup` runs."""
    import jax

    for _ in range(warmup):
        jax.block_until_ready(fn())
    walls, cpus = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        jax.block_until_ready(fn())
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return {"wall_s": statistics.median(walls), "cpu_s": statistics.median(cpus), "walls": walls, "repeats": repeats}


def _config(kind: str, duration: float):
    from fatjax.config import load_config

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.path.join(here, "configs", "circle.toml")
    over: dict[str, Any] = {"controller.kind": kind, "simulation.duration": duration}
    return load_config(path if os.path.exists(path) else None, over)


def _problem(kind: str, duration: float):
    from fatjax.config import build

    return build(_config(kind, duration), save_every=0)


def _with_payload(params, mass, duration: float):
    """Params with a payload of `mass` kg on [0.4 T, 0.75 T) (so it acts on any horizon)."""
    import jax.numpy as jnp

    pl = params.plant.payload._replace(mass=mass, t_on=jnp.asarray(0.4 * duration), t_off=jnp.asarray(0.75 * duration))
    return params._replace(plant=params.plant._replace(payload=pl))


def _memory(compiled) -> dict[str, int | None]:
    try:
        ma = compiled.memory_analysis()
        return {"temp_bytes": int(ma.temp_size_in_bytes), "argument_bytes": int(ma.argument_size_in_bytes), "output_bytes": int(ma.output_size_in_bytes)}
    except Exception:  # noqa: BLE001 - not every backend reports it
        return {"temp_bytes": None, "argument_bytes": None, "output_bytes": None}


def _flops(compiled) -> float | None:
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        return float(ca.get("flops", 0.0))
    except Exception:  # noqa: BLE001
        return None


# ----------------------------------------------------------------------------- measurements
def bench_compile(kind: str) -> dict[str, Any]:
    """Seconds to trace, lower and compile a fresh jit of the 20,000-step rollout."""
    import jax

    from fatjax.rollout import _rollout

    params, static = _problem(kind, 2.0)
    fresh = jax.jit(_rollout, static_argnames="static")
    t0 = time.perf_counter()
    fresh.lower(params, static).compile()
    return {"compile_s": time.perf_counter() - t0, "n_steps": static.n_steps}


def bench_single(kind: str, repeats: int) -> dict[str, Any]:
    """One 20,000-step rollout (2 s of the circle at dt = 1e-4 s), fast and straightforward paths."""
    from fatjax.rollout import rollout, rollout_reference

    params, static = _problem(kind, 2.0)
    fast = rollout.lower(params, static).compile()
    ref = rollout_reference.lower(params, static).compile()
    out = {"n_steps": static.n_steps, "fast": timed(lambda: fast(params), repeats), "reference": timed(lambda: ref(params), max(1, repeats // 2))}
    out["mse_task"] = float(fast(params).metrics.mse_task)
    return out


def loop_kernels(hlo_text: str) -> int | None:
    """Kernels (fusions, copies, library calls: everything but parameters, tuples, constants and
    bitcasts) in the body of the largest while loop of a compiled module's HLO text."""
    import re

    comps: dict[str, list[str]] = {}
    cur = None
    for line in hlo_text.splitlines():
        m = re.match(r"^(?:ENTRY )?%(\S+) ", line)
        if m and line.rstrip().endswith("{"):
            cur = m.group(1)
            comps[cur] = []
        elif line.startswith("}"):
            cur = None
        elif cur is not None:
            comps[cur].append(line)
    bodies = {b for lines in comps.values() for line in lines for b in re.findall(r"while\(.*body=%([\w.\-]+)", line)}
    skip = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast"}
    counts = []
    for b in bodies:
        n = 0
        for line in comps.get(b, []):
            m = re.search(r"= [^=]*? ([a-z][\w\-]*)\(", line)
            if m and m.group(1) not in skip:
                n += 1
        counts.append(n)
    return max(counts) if counts else None


def flops_per_step(kind: str) -> dict[str, Any]:
    """XLA's flop counts of one step, both formulations: a rollout of 1 step minus one of 0 steps
    (a scan's cost analysis counts its body once, whatever the trip count).

    "requested": the lowered program (what the code asks for, before XLA's fusion);
    "compiled": after fusion, which recomputes cheap values inside each kernel that uses them.
    The requested count is the floor the timings are compared with.
    """
    import dataclasses

    from fatjax.rollout import rollout, rollout_reference

    params, static = _problem(kind, 2.0)
    out: dict[str, Any] = {}
    for name, fn in (("fast", rollout), ("reference", rollout_reference)):
        req, comp, trans = [], [], []
        for n in (0, 1):
            lowered = fn.lower(params, dataclasses.replace(static, n_steps=n))
            ca = lowered.cost_analysis()
            ca = ca[0] if isinstance(ca, (list, tuple)) else ca
            req.append(float(ca.get("flops", 0.0)))
            trans.append(float(ca.get("transcendentals", 0.0)))
            comp.append(_flops(lowered.compile()))
        out[name] = {
            "requested": req[1] - req[0],
            "transcendentals": trans[1] - trans[0],
            "compiled": None if None in comp else comp[1] - comp[0],
            "kernels_per_step": loop_kernels(fn.lower(params, static).compile().as_text()),
        }
    return out


def _float32_worker(repeats: int) -> None:
    """Subprocess body: the proposed 20,000-step rollout in float32 (x64 off); prints JSON."""
    import jax

    jax.config.update("jax_enable_x64", False)
    from fatjax.rollout import rollout

    params, static = _problem("proposed", 2.0)
    c = rollout.lower(params, static).compile()
    res = timed(lambda: c(params), repeats)
    res["dtype"] = str(params.plant.arm.link_lengths.dtype)
    res["mse_task"] = float(c(params).metrics.mse_task)
    print(json.dumps(res))


def bench_float32(repeats: int) -> dict[str, Any]:
    code = f"from fatjax.bench import _float32_worker; _float32_worker({repeats})"
    return _json_subprocess(code, {**os.environ, "JAX_ENABLE_X64": "0"})


def bench_batch(kind: str, batch: int, duration: float, repeats: int) -> dict[str, Any]:
    """vmap of the rollout over `batch` payload masses in [0, 4] kg; scenario-steps per second."""
    import jax
    import jax.numpy as jnp

    from fatjax.rollout import rollout

    params, static = _problem(kind, duration)
    masses = jnp.linspace(0.0, 4.0, batch)
    fn = jax.jit(jax.vmap(lambda m: rollout(_with_payload(params, m, duration), static).metrics.mse_task))
    t0 = time.perf_counter()
    c = fn.lower(masses).compile()
    compile_s = time.perf_counter() - t0
    res = timed(lambda: c(masses), repeats)
    steps = batch * static.n_steps
    res.update(batch=batch, duration_s=duration, n_steps=static.n_steps, compile_s=compile_s,
               scenario_steps_per_s=steps / res["wall_s"], scenario_steps_per_cpu_s=steps / res["cpu_s"], memory=_memory(c))
    return res


def _sharded_worker(batch: int, duration: float, repeats: int) -> None:
    """Subprocess body: fatjax.batched_metrics (the path of `fatjax sweep`) on `batch` payload
    scenarios, sharded over the host devices that XLA_FLAGS made (one per core); prints JSON."""
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from fatjax.batch import batched_metrics

    params, static = _problem("proposed", duration)
    scen = {"payload.mass": np.linspace(0.0, 4.0, batch), "payload.t_on": np.full(batch, 0.4 * duration),
            "payload.t_off": np.full(batch, 0.75 * duration)}
    res = timed(lambda: batched_metrics(params, static, scen, chunk=batch).mse_task, repeats)
    steps = batch * static.n_steps
    res.update(batch=batch, duration_s=duration, n_steps=static.n_steps, devices=len(jax.devices()),
               scenario_steps_per_s=steps / res["wall_s"], scenario_steps_per_cpu_s=steps / res["cpu_s"])
    print(json.dumps(res))


def bench_sharded(batch: int, duration: float, repeats: int) -> dict[str, Any]:
    """B scenarios over one CPU device per usable core (a fresh process: the device count is
    fixed when JAX starts)."""
    code = f"from fatjax.bench import _sharded_worker; _sharded_worker({batch}, {duration}, {repeats})"
    flags = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={usable_cores()}").strip()
    res = _json_subprocess(code, {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"})
    return {"batch": batch, **res} if "error" in res else res


def bench_gradient(kind: str, batch: int, duration: float, repeats: int) -> dict[str, Any]:
    """The batch objective J = mean over `batch` payload masses of mse_task, and dJ/d(gains)
    by reverse mode (jax.grad through the checkpointed scan) and forward mode (jax.jacfwd)."""
    import jax
    import jax.numpy as jnp

    from fatjax.rollout import rollout, rollout_reference

    params, static = _problem(kind, duration)
    names = PROPOSED_GAINS if kind == "proposed" else STANDARD_GAINS
    gains0 = {k: getattr(params.controller.gains, k) for k in names}
    masses = jnp.linspace(0.0, 4.0, batch)

    def objective(fn: Callable) -> Callable:
        def obj(g: dict) -> jax.Array:
            p = params._replace(controller=params.controller._replace(gains=params.controller.gains._replace(**g)))
            return jnp.mean(jax.vmap(lambda m: fn(_with_payload(p, m, duration), static).metrics.mse_task)(masses))

        return obj

    variants = {
        "forward": jax.jit(objective(rollout)),
        "forward_reference": jax.jit(objective(rollout_reference)),
        "reverse": jax.jit(jax.grad(objective(rollout))),
        "forward_mode": jax.jit(jax.jacfwd(objective(rollout))),
    }
    out: dict[str, Any] = {"batch": batch, "duration_s": duration, "n_steps": static.n_steps, "n_gains_scalars": sum(int(v.size) for v in gains0.values())}
    for name, fn in variants.items():
        t0 = time.perf_counter()
        c = fn.lower(gains0).compile()
        compile_s = time.perf_counter() - t0
        res = timed(lambda c=c: c(gains0), repeats)
        res.update(compile_s=compile_s, memory=_memory(c))
        out[name] = res
    fwd = out["forward"]
    for name in ("reverse", "forward_mode", "forward_reference"):
        out[name]["over_forward_wall"] = out[name]["wall_s"] / fwd["wall_s"]
        out[name]["over_forward_cpu"] = out[name]["cpu_s"] / fwd["cpu_s"]
    return out


def bench_baselines(duration: float, repeats: int) -> dict[str, Any]:
    """scipy solve_ivp (RK45, rtol 1e-6, atol 1e-9) and numpy RK4 at dt on the proposed circle."""
    from fatjax.baselines.numpy_reference import simulate_rk4, simulate_solve_ivp

    cfg = _config("proposed", duration).to_dict()
    out: dict[str, Any] = {"duration_s": duration}
    for name, fn in (("scipy_rk45", lambda: simulate_solve_ivp(cfg, rtol=1e-6)), ("numpy_rk4", lambda: simulate_rk4(cfg))):
        walls, cpus, res = [], [], None
        for _ in range(repeats):
            c0, t0 = time.process_time(), time.perf_counter()
            res = fn()
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        out[name] = {"wall_s": statistics.median(walls), "cpu_s": statistics.median(cpus), "walls": walls, "repeats": repeats,
                     "mse_task": res["mse_task"], **({"nfev": res["nfev"]} if "nfev" in res else {})}
    return out


def bench_gpu(kind: str, duration: float, repeats: int) -> dict[str, Any] | None:
    """On a GPU: scenario-steps/s for growing B up to 65,536 (the largest that fits); None without one."""
    import jax

    if not any(d.platform == "gpu" for d in jax.devices()):
        return None
    rows = []
    for batch in (1024, 4096, 16384, 65536):
        try:
            rows.append(bench_batch(kind, batch, duration, repeats))
        except Exception as err:  # noqa: BLE001 - out of memory ends the sweep
            rows.append({"batch": batch, "error": str(err).splitlines()[0][:200]})
            break
    return {"rows": rows}


# ----------------------------------------------------------------------------- the run
def run(quick: bool = False, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """All measurements; `quick` uses fewer repeats and shorter horizons (said in the output)."""
    import jax

    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    say = log or (lambda s: None)
    r = 2 if quick else 5
    res: dict[str, Any] = {"quick": quick, "machine": machine()}
    ticks0 = cpu_ticks()
    say("compile ...")
    res["compile"] = {k: bench_compile(k) for k in ("proposed", "standard")}
    say("single rollouts ...")
    res["single"] = {k: bench_single(k, r) for k in ("proposed", "standard")}
    say("float32 (subprocess) ...")
    res["float32"] = bench_float32(r)
    say("flops per step ...")
    res["flops_per_step"] = {k: flops_per_step(k) for k in ("proposed", "standard")}
    say("batches ...")
    plan = [(1, 2.0), (64, 0.2 if quick else 2.0), (1024, 0.02 if quick else 0.2)]
    res["batch"] = {"proposed": [bench_batch("proposed", b, d, max(1, r - 1)) for b, d in plan],
                    "standard": [bench_batch("standard", 64, 0.2 if quick else 2.0, max(1, r - 1))]}
    say("batch sharded over one CPU device per core (subprocess) ...")
    res["sharded"] = bench_sharded(1024, 0.02 if quick else 0.2, max(1, r - 1))
    say("gradients ...")
    gb, gd = (2, 0.05) if quick else (8, 0.5)
    res["gradient"] = {k: bench_gradient(k, gb, gd, max(1, r - 1)) for k in ("proposed", "standard")}
    say("gpu ...")
    res["gpu"] = bench_gpu("proposed", 0.2, 2)
    say("baselines (scipy, numpy) ...")
    res["baselines"] = bench_baselines(0.2 if quick else 2.0, 1 if quick else 3)
    res["machine"]["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    res["machine"]["steal_fraction"] = steal_fraction(ticks0, cpu_ticks())
    try:
        import resource

        res["machine"]["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB
    except (ImportError, OSError):
        res["machine"]["peak_rss_mb"] = None
    res["ratios"] = ratios(res)
    return res


def ratios(res: dict[str, Any]) -> dict[str, Any]:
    """The issue's target ratios (wall-clock medians; CPU-time versions beside them)."""
    base = res["baselines"]
    scale = 2.0 / base["duration_s"]  # baselines on a shorter horizon (quick): per 2 s of simulated time
    scipy_wall, scipy_cpu = base["scipy_rk45"]["wall_s"] * scale, base["scipy_rk45"]["cpu_s"] * scale
    rk4_wall, rk4_cpu = base["numpy_rk4"]["wall_s"] * scale, base["numpy_rk4"]["cpu_s"] * scale
    single = res["single"]["proposed"]["fast"]
    b1024 = next(b for b in res["batch"]["proposed"] if b["batch"] == 1024)
    steps_2s = res["single"]["proposed"]["n_steps"]  # steps of one 2 s rollout (20,000 at dt = 1e-4 s)
    rollouts_per_s = b1024["scenario_steps_per_s"] / steps_2s
    rollouts_per_cpu_s = b1024["scenario_steps_per_cpu_s"] / steps_2s
    g = res["gradient"]["proposed"]
    flops = res["flops_per_step"]["proposed"]["fast"]["requested"]
    out = {
        "single_vs_scipy": scipy_wall / single["wall_s"],
        "single_vs_scipy_cpu": scipy_cpu / single["cpu_s"],
        "single_vs_numpy_rk4": rk4_wall / single["wall_s"],
        "single_vs_numpy_rk4_cpu": rk4_cpu / single["cpu_s"],
        "single_fast_vs_reference": res["single"]["proposed"]["reference"]["wall_s"] / single["wall_s"],
        "batch1024_vs_scipy": rollouts_per_s * scipy_wall,
        "batch1024_vs_scipy_cpu": rollouts_per_cpu_s * scipy_cpu,
        "batch1024_sharded_vs_scipy": (res["sharded"]["scenario_steps_per_s"] / steps_2s * scipy_wall
                                       if "scenario_steps_per_s" in res.get("sharded", {}) else None),
        "reverse_over_forward": g["reverse"]["over_forward_wall"],
        "reverse_over_forward_cpu": g["reverse"]["over_forward_cpu"],
        "forward_mode_over_forward": g["forward_mode"]["over_forward_wall"],
        "compile_s": res["compile"]["proposed"]["compile_s"],
        "achieved_gflops_single": None if flops is None else flops * steps_2s / single["wall_s"] / 1e9,
    }
    out["meets"] = {
        "single_vs_scipy": out["single_vs_scipy"] >= TARGETS["single_vs_scipy"],
        "batch1024_vs_scipy": max(out["batch1024_vs_scipy"], out["batch1024_sharded_vs_scipy"] or 0.0) >= TARGETS["batch1024_vs_scipy"],
        "reverse_over_forward": out["reverse_over_forward"] <= TARGETS["reverse_over_forward"],
        "compile_s": out["compile_s"] < TARGETS["compile_s"],
    }
    return out


# ----------------------------------------------------------------------------- report
def _fmt_t(d: dict[str, Any]) -> str:
    return f"{d['wall_s']:8.3f} s  (cpu {d['cpu_s']:.3f} s, n={d['repeats']})"


def _mb(x: int | None) -> str:
    return "n/a" if x is None else f"{x / 1e6:.1f} MB"


def report(res: dict[str, Any]) -> str:
    """The human-readable table."""
    m, rt = res["machine"], res["ratios"]
    la0, la1 = m.get("load_average"), m.get("load_average_end")
    lines = [
        f"fatjax bench{' --quick' if res['quick'] else ''}: medians of wall-clock time (process CPU time beside it)",
        f"machine: {m['cpu']}, {m['cores']} cores usable, jax {m['jax']} on {m['platform']} ({', '.join(m['devices'])})",
        f"load average (1/5/15 min) at start {la0 and ' '.join(f'{x:.1f}' for x in la0)}, at end {la1 and ' '.join(f'{x:.1f}' for x in la1)}"
        " -- wall times on a shared machine include waiting for a core",
        "steal time during the run (CPU time the hypervisor gave to other guests): "
        + ("n/a" if m.get("steal_fraction") is None else f"{100 * m['steal_fraction']:.1f}% -- it stretches wall times, not CPU times"),
        "peak resident memory of this process over the whole run: " + ("n/a" if m.get("peak_rss_mb") is None else f"{m['peak_rss_mb']:.0f} MB"),
        "",
        "compile (trace + lower + compile, fresh jit, 20,000-step rollout)",
    ]
    for k, c in res["compile"].items():
        lines.append(f"  {k:<9} {c['compile_s']:7.2f} s")
    lines.append("one 20,000-step rollout, circle, dt 1e-4 s (2 s simulated)")
    for k, s in res["single"].items():
        lines.append(f"  {k:<9} float64 fast       {_fmt_t(s['fast'])}")
        lines.append(f"  {k:<9} float64 reference  {_fmt_t(s['reference'])}   (the straightforward formulation)")
    f32 = res["float32"]
    lines.append(f"  proposed  float32 fast       {_fmt_t(f32)}" if "wall_s" in f32 else f"  proposed  float32: failed: {f32.get('error')}")
    lines.append("flops per step (XLA cost analysis; requested = lowered program, compiled = after fusion's recomputation)")
    for k, f in res["flops_per_step"].items():
        for name in ("fast", "reference"):
            d = f[name]
            comp = "n/a" if d["compiled"] is None else f"{d['compiled']:.0f}"
            lines.append(f"  {k:<9} {name:<9} requested {d['requested']:6.0f} + {d['transcendentals']:.0f} transcendentals, compiled {comp};"
                         f" {d['kernels_per_step']} kernels in the loop body")
    ag = rt["achieved_gflops_single"]
    if ag is not None:
        floor_ms = res["flops_per_step"]["proposed"]["fast"]["requested"] * res["single"]["proposed"]["n_steps"] / (m["peak_gflops_f64_rough"] * 1e9) * 1e3
        lines.append(f"  achieved (proposed, fast, one rollout, requested flops): {ag:.3f} GFLOP/s of a rough peak {m['peak_gflops_f64_rough']:.0f} GFLOP/s"
                     f" ({m['peak_assumption']}); at peak the rollout would take {floor_ms:.2f} ms")
    lines.append("batch throughput (vmap over payload mass 0..4 kg), scenario-steps/s")
    for k, rows in res["batch"].items():
        for b in rows:
            lines.append(f"  {k:<9} B={b['batch']:<5} {b['n_steps']:>6} steps  {b['scenario_steps_per_s']:10.3g} /s wall"
                         f"  {b['scenario_steps_per_cpu_s']:10.3g} /s cpu   ({_fmt_t(b)}, compile {b['compile_s']:.1f} s)")
    sh = res.get("sharded")
    if sh is not None:
        if "error" in sh:
            lines.append(f"  proposed  B={sh['batch']} sharded: failed: {sh['error']}")
        else:
            lines.append(f"  proposed  B={sh['batch']:<5} {sh['n_steps']:>6} steps  {sh['scenario_steps_per_s']:10.3g} /s wall"
                         f"  {sh['scenario_steps_per_cpu_s']:10.3g} /s cpu   ({_fmt_t(sh)}; fatjax.batched_metrics over {sh['devices']} CPU devices)")
    if res["gpu"] is None:
        lines.append("  GPU: none present on this machine (no GPU line)")
    else:
        for b in res["gpu"]["rows"]:
            lines.append(f"  GPU B={b['batch']}: " + (f"{b['scenario_steps_per_s']:.3g} scenario-steps/s" if "error" not in b else f"failed: {b['error']}"))
    lines.append("gradient of the batch objective (mean mse_task over B payload masses) w.r.t. the gains")
    for k, g in res["gradient"].items():
        lines.append(f"  {k:<9} B={g['batch']}, {g['n_steps']} steps, {g['n_gains_scalars']} gain scalars")
        for name, label in (("forward", "forward (value)"), ("reverse", "reverse (grad)"), ("forward_mode", "forward mode (jacfwd)"), ("forward_reference", "forward, reference path")):
            d = g[name]
            extra = "" if name == "forward" else f"  = {d['over_forward_wall']:.2f}x forward (cpu {d['over_forward_cpu']:.2f}x)"
            lines.append(f"    {label:<24}{_fmt_t(d)}{extra}   temp {_mb(d['memory']['temp_bytes'])}, compile {d['compile_s']:.1f} s")
    base = res["baselines"]
    scale = 2.0 / base["duration_s"]
    scale_note = "" if scale == 1.0 else f" over {base['duration_s']} s simulated; the ratios scale them by {scale:g} to 2 s"
    lines.append(f"baselines, proposed circle, same ODE{scale_note}")
    lines.append(f"  scipy solve_ivp RK45 rtol 1e-6   {_fmt_t(base['scipy_rk45'])}  nfev {base['scipy_rk45'].get('nfev')}")
    lines.append(f"  numpy RK4 dt 1e-4                {_fmt_t(base['numpy_rk4'])}")
    lines.append("ratios (target)")
    ok = rt["meets"]

    def mark(key: str) -> str:
        return "met" if ok[key] else "NOT met"

    lines += [
        f"  one rollout vs scipy       {rt['single_vs_scipy']:9.1f}x  (cpu {rt['single_vs_scipy_cpu']:.1f}x)   target >= 100x: {mark('single_vs_scipy')}",
        f"  one rollout vs numpy RK4   {rt['single_vs_numpy_rk4']:9.1f}x  (cpu {rt['single_vs_numpy_rk4_cpu']:.1f}x)",
        f"  fast vs reference path     {rt['single_fast_vs_reference']:9.2f}x",
        f"  B=1024 vs scipy per rollout {rt['batch1024_vs_scipy']:8.1f}x  (cpu {rt['batch1024_vs_scipy_cpu']:.1f}x)   target >= 1000x: {mark('batch1024_vs_scipy')}",
        ("" if rt["batch1024_sharded_vs_scipy"] is None else
         f"  B=1024 sharded vs scipy    {rt['batch1024_sharded_vs_scipy']:9.1f}x  (one CPU device per core; the target counts the better of the two)\n") +
        f"  reverse grad / forward     {rt['reverse_over_forward']:9.2f}x  (cpu {rt['reverse_over_forward_cpu']:.2f}x)   target <= 3x: {mark('reverse_over_forward')}",
        f"  forward-mode / forward     {rt['forward_mode_over_forward']:9.2f}x",
        f"  compile                    {rt['compile_s']:9.2f} s   target < 5 s: {mark('compile_s')}",
    ]
    if res["quick"]:
        lines.append("(--quick: fewer repeats; B=64 on 0.2 s and B=1024 on 0.02 s horizons; gradients B=2 on 0.05 s; baselines on 0.2 s,"
                     " before the wall contact, scaled x10: scipy's step count depends on the state, so the quick ratios are rough)")
    else:
        lines.append("(B=1024 on a 0.2 s horizon (2,000 steps); gradients B=8 on 0.5 s (5,000 steps))")
    return "\n".join(lines)
