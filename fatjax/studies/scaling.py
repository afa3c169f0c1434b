"""The paper's scaling claim, measured: adaptive weights, flops and time per step against n (n-link arms).

The paper (Section 1) says the standard FAT law needs weight matrices of sizes
(n^2 beta) x n (inertia), (n^2 beta) x n (Coriolis), (n beta) x n (gravity) and
(n beta) x n (actuator), the proposed law only two (n beta) x n, and that the
advantage "becomes more dominant" as n grows. For each supported n (2: h = (x, y);
3: h = (x, y, phi); a planar task has no fourth coordinate, so n <= 3) and both
controllers this module reports:

- the paper's matrix sizes and their total entry count;
- the adaptive scalars our implementation integrates (Controller.num_weights);
- flops from XLA's cost analysis of one controller evaluation (Controller.step) and of
  one RK4 step in the straightforward formulation (four evaluations of plant +
  controller, as fatjax.sim.rollout.rollout_reference steps), each compiled on its own (the
  cost analysis of a lax.scan counts its body once, so a rollout's count is no use);
- the measured median wall time per step of `rollout` (its fast path, which reads the
  weights once per step) and per step of the reverse-mode gradient of mse_task with
  respect to all the controller's gains.

The scenario is the paper's circle (n = 2) and configs/circle_3link.toml's (n = 3),
both from the built-in defaults.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from fatjax.config.load import Config, build, load_config
from fatjax.controllers import ControllerInputs, make_controller, spec
from fatjax.physics import plant as plant_mod
from fatjax.physics.trajectory import task_start
from fatjax.runs.batch import replace
from fatjax.sim.integrator import INTEGRATORS
from fatjax.sim.rollout import Params, Static, closed_loop, controller_of, reference_signals, rollout
from fatjax.studies.paper import PAPER_CONTROLLERS, paper_entries, paper_matrices
from fatjax.util.io import json_safe
from fatjax.util.timing import once

SUPPORTED_N = (2, 3)
CONTROLLERS = PAPER_CONTROLLERS  # the paper's claim is about its two controllers
# Link lengths of the scaling scenarios; every other value is the config default for that n.
LINKS = {2: [0.75, 0.75], 3: [0.75, 0.75, 0.3]}


class Row(NamedTuple):
    """One (n, controller) measurement; flops are XLA's counts (float64).

    time_per_step, grad_time_per_step: median process CPU time per step (s), robust to
    other processes on a shared machine; wall_*: the median wall-clock times (s).
    """

    n: int
    controller: str
    beta: int
    paper_matrices: list[tuple[str, int, int]]
    paper_entries: int
    weights: int
    controller_flops: float
    step_flops: float
    time_per_step: float
    grad_time_per_step: float
    wall_time_per_step: float = math.nan
    wall_grad_time_per_step: float = math.nan


def scenario(n: int, kind: str, duration: float = 0.5) -> Config:
    """The circle scenario for n links and controller `kind`, `duration` s long."""
    if n not in SUPPORTED_N:
        raise ValueError(f"n: {n} links unsupported (supported: {SUPPORTED_N}; a planar task has at most (x, y, phi))")
    # A uniform 1e-4 s grid: the measurement is the cost of a step, on a fixed number of them.
    return load_config(None, {"robot.link_lengths": LINKS[n], "controller.kind": kind, "simulation.duration": duration,
                              "simulation.dt": 1e-4})


def rk4_step(params: Params, static: Static) -> tuple[Callable[[Array, Any], Array], Array, Any]:
    """One closed-loop step y -> y(t + dt) as the rollout computes it (without its divergence guard).

    Returns (step, y0, stage_inputs): the flat state y0 (n_state,) at t = 0 and the
    stage inputs ((Reference, payload_on) at t, t + dt/2, t + dt) for the first step.
    """
    pp = params.plant
    t = jnp.asarray([0.0, 0.5 * static.dt, static.dt], pp.arm.link_lengths.dtype)
    ref = reference_signals(params, static, t)
    stages = tuple((jax.tree_util.tree_map(lambda a, i=i: a[i], ref), jnp.asarray(False)) for i in range(3))
    y0, closed, _ = closed_loop(params, static)  # the rollout's vector field, written once

    def field(y: Array, stage: tuple) -> tuple[Array, None]:
        return closed(y, *stage)[0], None

    def step(y: Array, stage_inputs: Any) -> Array:
        return INTEGRATORS[static.integrator](field, y, stage_inputs, static.dt)[0]

    return step, y0, stages


def _flops(fn: Callable, *args: Any) -> float:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jax returns one dict per device
        cost = cost[0]
    return float(cost["flops"])


def step_flops(params: Params, static: Static) -> tuple[float, float]:
    """XLA flops of (one controller evaluation, one RK4 step of plant + controller)."""
    step, y0, stages = rk4_step(params, static)
    n = static.n_links
    pp, cp = params.plant, params.controller
    ctrl = controller_of(static)
    x0 = plant_mod.initial_state(pp, task_start(params.trajectory, n))
    inputs = ControllerInputs(plant_mod.measure(pp, x0), stages[0][0])
    c0 = ctrl.init(cp, inputs)
    ctrl_flops = _flops(lambda c, s, i: ctrl.step(c, s, i), cp, c0, inputs)
    return ctrl_flops, _flops(step, y0, stages)


def _gain_loss(params: Params, static: Static) -> Callable[[Any], Array]:
    def loss(gains: Any) -> Array:
        p = replace(params, {f"{static.controller}.{k}": v for k, v in gains._asdict().items()})  # every gain
        return rollout(p, static).metrics.mse_task

    return loss


class _Case(NamedTuple):
    n: int
    kind: str
    static: Static
    forward: Callable[[], Any]
    gradient: Callable[[], Any] | None
    flops: tuple[float, float]


def _prepare(n: int, kind: str, steps: int, gradient: bool) -> _Case:
    """Build, compile and warm up the forward rollout (and its gradient) of one pair."""
    params, static = build(scenario(n, kind, duration=steps * 1e-4), save_every=0)
    flops = step_flops(params, static)

    def forward() -> Array:
        return rollout(params, static).metrics.mse_task

    jax.block_until_ready(forward())
    grad_fn = None
    if gradient:
        g = jax.jit(jax.grad(_gain_loss(params, static)))

        def grad_fn() -> Any:
            return g(params.controller.gains)

        jax.block_until_ready(grad_fn())
    return _Case(n, kind, static, forward, grad_fn, flops)


def run_scaling(
    steps: int = 5000, repeats: int = 5, gradient: bool = True, log: Callable[[str], None] = print
) -> list[Row]:
    """Measure every (n, controller) pair in SUPPORTED_N x CONTROLLERS (float64 must be enabled).

    All pairs are compiled first; then `repeats` rounds time each pair's forward rollout and
    gradient in turn, so that load from other processes falls on all pairs alike; the
    median over rounds, divided by `steps`, is reported, as process CPU time (what the
    table shows: on a shared machine wall time mostly measures the other processes) and
    as wall time. gradient=False skips the gradient
    (its compile dominates the run); its column is then NaN.
    """
    cases = []
    for n in SUPPORTED_N:
        for kind in CONTROLLERS:
            t0 = time.perf_counter()
            cases.append(_prepare(n, kind, steps, gradient))
            log(f"  n = {n}, {kind}: compiled in {time.perf_counter() - t0:.1f} s")
    fwd: list[list[tuple[float, float]]] = [[] for _ in cases]
    bwd: list[list[tuple[float, float]]] = [[] for _ in cases]
    for _ in range(repeats):
        for i, c in enumerate(cases):
            fwd[i].append(once(c.forward)[:2])
            if c.gradient is not None:
                bwd[i].append(once(c.gradient)[:2])
    rows = []
    for c, tf, tb in zip(cases, fwd, bwd, strict=True):
        beta = c.static.basis_terms
        weights = controller_of(c.static).num_weights
        n_steps = c.static.n_steps

        def per_step(samples: list[tuple[float, float]], which: int, n_steps: int = n_steps) -> float:
            # samples: (wall, CPU) per repeat (fatjax.util.timing.once); which: 0 wall, 1 CPU
            return statistics.median(x[which] for x in samples) / n_steps if samples else math.nan

        rows.append(
            Row(
                c.n, c.kind, beta, paper_matrices(c.kind, c.n, beta), paper_entries(c.kind, c.n, beta), weights,
                c.flops[0], c.flops[1], per_step(tf, 1), per_step(tb, 1), per_step(tf, 0), per_step(tb, 0),
            )
        )
    return rows


def _us(seconds: float) -> str:
    return "-" if math.isnan(seconds) else f"{1e6 * seconds:.2f}"


def _ratio(a: float, b: float) -> str:
    return "-" if math.isnan(a) or math.isnan(b) else f"{a / b:.2f}"


def _dims(m: list[tuple[str, int, int]]) -> str:
    return ", ".join(f"{r}x{c}" for _, r, c in m)


def format_table(rows: list[Row]) -> str:
    """Markdown table of the measurements plus the standard/proposed ratios per n."""
    head = (
        "| n | controller | paper's weight matrices | paper's entries | adaptive scalars (ours) "
        "| controller flops/eval | RK4 step flops | CPU us/step | CPU us/gradient step |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
    )
    body = "".join(
        f"| {r.n} | {r.controller} | {_dims(r.paper_matrices)} | {r.paper_entries} | {r.weights} "
        f"| {r.controller_flops:.0f} | {r.step_flops:.0f} | {1e6 * r.time_per_step:.2f} | {_us(r.grad_time_per_step)} |\n"
        for r in rows
    )
    ratio_head = (
        "\n| n | standard / proposed: paper's entries | adaptive scalars | controller flops | RK4 step flops "
        "| CPU time/step | CPU time/gradient step |\n|---|---|---|---|---|---|---|\n"
    )
    ratios = ""
    for n in sorted({r.n for r in rows}):
        by = {r.controller: r for r in rows if r.n == n}
        if set(by) >= set(PAPER_CONTROLLERS):
            p, s = (by[k] for k in PAPER_CONTROLLERS)  # the paper's claim: standard against proposed
            ratios += (
                f"| {n} | {s.paper_entries / p.paper_entries:.2f} | {s.weights / p.weights:.2f} "
                f"| {s.controller_flops / p.controller_flops:.2f} | {s.step_flops / p.step_flops:.2f} "
                f"| {_ratio(s.time_per_step, p.time_per_step)} | {_ratio(s.grad_time_per_step, p.grad_time_per_step)} |\n"
            )
    return head + body + (ratio_head + ratios if ratios else "")


def plot(rows: list[Row], path: Path) -> Path:
    """Four panels against n: weights (paper's and ours), controller flops, step flops, times."""
    from fatjax.studies.plots import plt, save_figure

    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6))
    colors = dict(zip(PAPER_CONTROLLERS, ("tab:blue", "tab:red"), strict=True))
    for kind in CONTROLLERS:
        rs = [r for r in rows if r.controller == kind]
        if not rs:
            continue
        ns = [r.n for r in rs]
        c = colors[kind]
        axes[0].plot(ns, [r.paper_entries for r in rs], "o--", color=c, label=f"{kind}: paper's matrix entries")
        axes[0].plot(ns, [r.weights for r in rs], "s-", color=c, label=f"{kind}: adaptive scalars (ours)")
        axes[1].plot(ns, [r.controller_flops for r in rs], "s-", color=c, label=kind)
        axes[2].plot(ns, [r.step_flops for r in rs], "s-", color=c, label=kind)
        axes[3].plot(ns, [1e6 * r.time_per_step for r in rs], "s-", color=c, label=f"{kind}: forward")
        axes[3].plot(ns, [1e6 * r.grad_time_per_step for r in rs], "o--", color=c, label=f"{kind}: gradient")
    titles = ["adaptive weights", "flops per controller evaluation", "flops per RK4 step (plant + controller)", "CPU time per step [us]"]
    for ax, title in zip(axes, titles, strict=True):
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("n (links = task dimension)")
        ax.set_xticks(sorted({r.n for r in rows}))
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    axes[3].set_yscale("log")
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_figure(fig, path)


def save(rows: list[Row], out: Path, meta: dict[str, Any]) -> list[Path]:
    """Write scaling.md, scaling.json and scaling.png into `out` (each atomically); returns the paths."""
    from fatjax.util.io import atomic_write_text, check_output_dir

    out = check_output_dir(out, "out", OUTPUT_FILES)
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / "scaling.md", out / "scaling.json"
    atomic_write_text(md, format_table(rows))
    atomic_write_text(js, json.dumps(json_safe({"meta": meta, "rows": [r._asdict() for r in rows]}), indent=2) + "\n")
    return [md, js, plot(rows, out / "scaling.png")]


OUTPUT_FILES = ("scaling.md", "scaling.json", "scaling.png")


def _num_weights(kind: str, n: int, beta: int) -> int:
    """The controller's adaptive scalars at its default options with basis_terms = beta."""
    options = {k: spec(kind).table[k].default for k in spec(kind).options} | {"basis_terms": beta}
    return make_controller(kind, n, options).num_weights


def formula_table(ns: tuple[int, ...] = (2, 3, 4, 6), beta: int = 11) -> str:
    """The paper's entry counts and our adaptive-scalar counts by formula only (no n > 3 plant exists)."""
    lines = ["| n | paper: proposed | paper: standard | ratio | ours: proposed | ours: standard | ratio |", "|---|---|---|---|---|---|---|"]
    for n in ns:
        pp, ps = (paper_entries(kind, n, beta) for kind in PAPER_CONTROLLERS)
        op, os_ = (_num_weights(kind, n, beta) for kind in PAPER_CONTROLLERS)
        lines.append(f"| {n} | {pp} | {ps} | {ps / pp:.2f} | {op} | {os_} | {os_ / op:.2f} |")
    return "\n".join(lines) + "\n"


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')}"


__all__ = [
    "CONTROLLERS", "OUTPUT_FILES", "SUPPORTED_N", "Row", "format_table", "formula_table", "paper_entries",
    "paper_matrices", "plot", "rk4_step", "run_scaling", "save", "scenario", "step_flops",
]
