"""The paper's whole comparison (Section 5; docs/model.md §16): 2 controllers x 4 scenarios, side by side with ours.

    cases = load_cases()                          # the 8 (scenario, controller) configs
    results = run_cases(cases, save_every=10)     # metrics (+ trajectories) per case
    costs = measure_costs(cases)                  # measured cost per step of each controller
    report = build_report(results, costs)         # the table data (a JSON-able dict)
    write_report(report, "out/reproduce")         # report.md + report.json

`reproduce(out)` does all of it and the figures; `fatjax reproduce` is its command line.

The standard controller is a RECONSTRUCTION (docs/model.md §11): the paper only names it, and its
gains ("same as ref 28") are not given, so ours are the defaults of docs/model.md §11.4.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple, TextIO

import jax
import jax.numpy as jnp
import numpy as np

from fatjax.config.load import Config, ConfigError, build, load_config, use_precision
from fatjax.controllers import ControllerInputs, registry
from fatjax.runs.simulate import metrics_dict
from fatjax.sim.rollout import Static, controller_of, reference_signals, rollout
from fatjax.studies.paper import PAPER, PAPER_CONTROLLERS, paper_matrices
from fatjax.util.io import json_safe


class Scenario(NamedTuple):
    """name: config file stem in configs/; title: the paper's name of the case."""

    name: str
    title: str


SCENARIOS: tuple[Scenario, ...] = (
    Scenario("circle", "circle"),
    Scenario("circle_payload", "circle + payload (4 kg, 0.8-1.5 s)"),
    Scenario("square", "square"),
    Scenario("square_payload", "square + payload (4 kg, 0.8-2.5 s)"),
)
def controllers() -> tuple[str, ...]:
    """The paper's two controllers, then every other registered one (the baselines)."""
    return (*PAPER_CONTROLLERS, *(c for c in registry.names() if c not in PAPER_CONTROLLERS))
PAPER_COMPARED = ("mse_task", "mse_current")
DASH = "—"


@dataclasses.dataclass(frozen=True)
class Case:
    """One run: a scenario under a controller, with its validated config."""

    scenario: str
    controller: str
    config: Config

    @property
    def label(self) -> str:
        return f"{self.scenario}/{self.controller}"


@dataclasses.dataclass(frozen=True)
class CaseResult:
    """metrics: {name: float | bool} (docs/model.md §13); trajectory: {name: array with leading time axis},
    None when run with save_every = 0; seconds: wall time of the call (the first call of each
    Static includes its compilation)."""

    case: Case
    metrics: dict[str, Any]
    trajectory: dict[str, np.ndarray] | None
    seconds: float
    error: str | None = None  # why the case failed (its metrics are then NaN): reported, never fatal to the others


def default_config_dir() -> Path:
    """configs/ of the working directory if it holds the cases, else the repository's (beside the package)."""
    from fatjax.config.load import repository_config_dir

    candidates = [Path.cwd() / "configs", repository_config_dir()]
    for c in candidates:
        if all((c / f"{s.name}.toml").is_file() for s in SCENARIOS):
            return c
    return candidates[0]


def load_cases(
    config_dir: str | Path | None = None,
    overrides: Iterable[str] | Mapping[str, Any] | None = None,
    scenarios: Sequence[str] | None = None,
) -> list[Case]:
    """The cases in table order (scenario major, then controllers(): the paper's two, then the baselines), from config_dir/<scenario>.toml.

    overrides ("TABLE.KEY=VALUE" strings or a {dotted key: value} mapping) apply to every case;
    controller.kind is set per case and may not be overridden. Raises ConfigError.
    """
    config_dir = Path(config_dir) if config_dir is not None else default_config_dir()
    over: dict[str, Any] = {}
    if overrides:
        from fatjax.config.load import parse_override

        items = overrides.items() if isinstance(overrides, Mapping) else (parse_override(o) for o in overrides)
        over = dict(items)
    if "controller.kind" in over:
        raise ConfigError("controller.kind: set per case by reproduce (every registered controller runs); do not override it")
    names = [s.name for s in SCENARIOS]
    chosen = list(scenarios) if scenarios is not None else names
    for name in chosen:
        if name not in names:
            raise ConfigError(f"scenario {name!r}: not one of {', '.join(names)}")
    cases = []
    for name in chosen:
        path = config_dir / f"{name}.toml"
        if not path.is_file():
            raise ConfigError(f"{path}: no such config file (reproduce needs {', '.join(n + '.toml' for n in names)} in {config_dir})")
        for kind in controllers():
            # A controller's gains apply to its own cases only (they would do nothing in the others').
            mine = {k: v for k, v in over.items() if k.split(".")[0] not in registry.REGISTRY or k.split(".")[0] == kind}
            cases.append(Case(name, kind, load_config(path, {**mine, "controller.kind": kind})))
    return cases


def trajectory_dict(sample: Any, cfg: Config) -> dict[str, np.ndarray]:
    """A recorded Sample as numpy arrays, plus f_true = L I_d' + R I + Kb q' (eq 20; I_d' by
    numerical differentiation of the recorded I_d), as fatjax.runs.simulate records it."""
    traj = {k: np.asarray(v) for k, v in sample._asdict().items()}
    m, t = cfg["motor"], traj["t"]
    did = np.gradient(traj["current_ref"], t, axis=0) if t.size > 1 else np.zeros_like(traj["current_ref"])
    traj["f_true"] = np.asarray(m["inductance"]) * did + np.asarray(m["resistance"]) * traj["current"] + np.asarray(m["back_emf"]) * traj["qd"]
    return traj


def _log(stream: TextIO | None, text: str) -> None:
    if stream is not None:
        stream.write(text + "\n")
        stream.flush()


def _why(err: BaseException) -> str:
    text = str(err).splitlines()[0] if str(err) else ""
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def failed_metrics() -> dict[str, Any]:
    """A failed case's metrics: NaN everywhere (so no table or statistic mistakes it for a result)."""
    from fatjax.sim.metrics import METRIC_NAMES

    return {k: math.nan for k in METRIC_NAMES}


def run_cases(
    cases: Sequence[Case],
    save_every: int | None = None,
    stream: TextIO | None = sys.stderr,
    on_result: Callable[[CaseResult], Any] | None = None,
) -> list[CaseResult]:
    """Run each case's rollout; one progress line per case on `stream` (None: quiet).

    save_every: None uses each config's simulation.save_every; 0 records no trajectory.
    Cases that share a Static (same controller and trajectory kind, e.g. circle and
    circle_payload: the payload is a parameter) reuse one compiled rollout. A case that raises
    is kept with its error (CaseResult.error, NaN metrics) and the others still run;
    on_result(result) is called as soon as each case is done (reproduce writes it to disk).
    """
    from fatjax.runs.memory import check_run, check_trajectory

    for case in cases:  # before the first run: every case's work and trajectory must fit
        check_run(case.config)
        check_trajectory(case.config, save_every)
    if cases:
        use_precision(cases[0].config)
    results = []
    seen: set[Static] = set()
    for i, case in enumerate(cases):
        t0 = time.perf_counter()
        try:
            params, static = build(case.config, save_every=save_every)
            res = rollout(params, static)
            jax.block_until_ready(res)
            seconds = time.perf_counter() - t0
            metrics = metrics_dict(res.metrics)
            traj = trajectory_dict(res.trajectory, case.config) if res.trajectory is not None else None
        except Exception as err:  # one case's failure must not take the others (or the report) down
            result = CaseResult(case, failed_metrics(), None, time.perf_counter() - t0, _why(err))
            results.append(result)
            _log(stream, f"reproduce [{i + 1}/{len(cases)}] {case.label:<24} FAILED ({result.error})")
            if on_result is not None:
                on_result(result)
            continue
        results.append(CaseResult(case, metrics, traj, seconds))
        if on_result is not None:
            on_result(results[-1])
        paper = PAPER.get((case.scenario, case.controller), {}).get("mse_task")
        note = "compile + run" if static not in seen else "run"
        seen.add(static)
        flag = "  DIVERGED" if metrics["diverged"] else ""
        _log(
            stream,
            f"reproduce [{i + 1}/{len(cases)}] {case.label:<24} mse_task {metrics['mse_task']:.4g} "
            f"(paper {_fmt(paper)})  mse_current {metrics['mse_current']:.4g}  {seconds:.1f} s {note}{flag}",
        )
    return results


def weight_shapes(case: Case) -> dict[str, tuple[int, ...]]:
    """Shapes of the adaptive weight arrays the controller integrates (its state fields w_*)."""
    from fatjax.physics.plant import initial_state, measure
    from fatjax.physics.trajectory import task_start

    params, static = build(case.config, save_every=0)
    ctrl = controller_of(static)

    def init() -> Any:
        x0 = initial_state(params.plant, task_start(params.trajectory, static.n_links))
        ref = reference_signals(params, static, jnp.zeros(()))
        return ctrl.init(params.controller, ControllerInputs(measure(params.plant, x0), ref))

    state = jax.eval_shape(init)  # shapes only: nothing is computed
    return {k: tuple(v.shape) for k, v in state._asdict().items() if k.startswith("w_")}


def independent_weights(case: Case, samples: int = 64, seed: int = 0) -> int:
    """How many of the controller's weights the control law can tell apart (a measured count).

    The law is linear in its weights, so this is the rank of d(I_d, u)/d(weights), stacked over
    `samples` random instants (time, pose near the start, velocities, currents, force, target
    state). The proposed law's Z = 1_n (x) z repeats z n times, so only the sum of the n copies of
    each coefficient enters (and, starting equal, the copies stay equal under eq 29): its rank is
    2 n beta of its 2 n^2 beta entries. Every coefficient of the standard law acts on its own.
    """
    from jax.flatten_util import ravel_pytree

    from fatjax.physics.plant import initial_state, measure
    from fatjax.physics.signals import Measurement
    from fatjax.physics.trajectory import task_start

    params, static = build(case.config, save_every=0)
    key = (static, samples, seed, repr(dict(case.config[static.controller])), repr(dict(case.config["trajectory"])))
    if key in _RANKS:
        return _RANKS[key]
    ctrl = controller_of(static)
    n, cp, pp = static.n_links, params.controller, params.plant
    rng = np.random.default_rng(seed)
    dtype = params.plant.arm.link_lengths.dtype

    def draw(*shape: int, scale: float = 1.0) -> Any:
        return jnp.asarray(rng.normal(scale=scale, size=(samples, *shape)), dtype)

    times = jnp.asarray(rng.uniform(0.0, static.duration, samples), dtype)
    dq, qd, cur, force, dht, ht_dot = draw(n, scale=0.1), draw(n), draw(n), draw(n, scale=10.0), draw(n, scale=0.01), draw(n)

    @jax.jit
    def rank_matrix() -> Any:
        x0 = initial_state(pp, task_start(params.trajectory, n))
        ref0 = reference_signals(params, static, jnp.zeros((), dtype))
        s0 = ctrl.init(cp, ControllerInputs(measure(pp, x0), ref0))
        weights = {k: v for k, v in s0._asdict().items() if k.startswith("w_")}
        flat, unravel = ravel_pytree(weights)
        if flat.size == 0:  # a controller without adaptive weights
            return jnp.zeros((1, 0), dtype)

        def outputs(w: Any) -> Any:
            def one(t: Any, dq: Any, qd: Any, cur: Any, force: Any, dht: Any, ht_dot: Any) -> Any:
                q = x0.q + dq
                m = measure(pp, x0._replace(q=q, qd=qd, current=cur))
                meas = Measurement(q, qd, cur, m.h, m.hd, force)
                ref = reference_signals(params, static, t)
                st = s0._replace(ht=ref.desired.pos + dht, ht_dot=ht_dot, **unravel(w))
                out = ctrl.step(cp, st, ControllerInputs(meas, ref))[1]
                return jnp.concatenate([out.current_ref, out.voltage])

            return jax.vmap(one)(times, dq, qd, cur, force, dht, ht_dot).ravel()

        return jax.jacfwd(outputs)(flat)

    jac = np.asarray(rank_matrix())
    sv = np.linalg.svd(jac, compute_uv=False) if jac.size else np.zeros(0)
    _RANKS[key] = int(np.sum(sv > sv[0] * 1e-9)) if sv.size else 0
    return _RANKS[key]


_RANKS: dict[tuple, int] = {}  # independent_weights per (Static, sampling, gains, task): one compile each


def _controller_only(case: Case, n_evals: int) -> Callable[[], Any]:
    """A compiled loop of n_evals evaluations of the controller alone (no plant), at fixed
    measurements and the scenario's time-only signals; returns a thunk that runs it once."""
    params, static = build(case.config, save_every=0)
    ctrl = controller_of(static)
    from fatjax.physics.plant import initial_state, measure
    from fatjax.physics.trajectory import task_start

    pp, cp = params.plant, params.controller
    x0 = initial_state(pp, task_start(params.trajectory, static.n_links))
    meas = measure(pp, x0)

    @jax.jit
    def loop(params_c: Any) -> Any:
        t = jnp.arange(n_evals, dtype=x0.q.dtype) * static.dt
        refs = reference_signals(params, static, t)
        s0 = ctrl.init(params_c, ControllerInputs(meas, jax.tree_util.tree_map(lambda a: a[0], refs)))

        def body(s: Any, ref: Any) -> tuple[Any, Any]:
            sd, out = ctrl.step(params_c, s, ControllerInputs(meas, ref))
            return jax.tree_util.tree_map(lambda a, b: a + static.dt * b, s, sd), out.voltage[0]

        return jax.lax.scan(body, s0, refs)[1].sum()

    return lambda: jax.block_until_ready(loop(cp))


def measure_costs(cases: Sequence[Case], repeats: int = 5, controller_evals: int = 20000, stream: TextIO | None = sys.stderr) -> dict[str, dict[str, Any]]:
    """Measured cost of each controller on the first scenario of `cases` (the circle by default).

    rollout_us_per_step: median over `repeats` calls of a compiled save_every = 0 rollout, divided
    by its steps (plant + controller + RK4: 4 controller evaluations per step);
    controller_us_per_eval: median over `repeats` of a compiled loop of `controller_evals`
    controller evaluations alone (no plant, forward-Euler update of its state), per evaluation.
    Both in microseconds, on this process's default JAX device; compile time is excluded, and
    the controllers are timed in turn within each repeat, so that a change in the machine's load
    affects both alike.
    """
    first = cases[0].scenario if cases else None
    timed: dict[str, tuple[Callable[[], Any], Callable[[], Any], int, str]] = {}
    for case in cases:
        if case.scenario != first or case.controller in timed:
            continue
        params, static = build(case.config, save_every=0)
        full = functools.partial(lambda p, s: jax.block_until_ready(rollout(p, s)), params, static)
        alone = _controller_only(case, controller_evals)
        full(), alone()  # compile
        timed[case.controller] = (full, alone, static.n_steps, case.scenario)
    samples: dict[str, tuple[list[float], list[float]]] = {k: ([], []) for k in timed}
    for _ in range(repeats):
        for kind, (full, alone, _, _) in timed.items():
            for thunk, store in ((full, samples[kind][0]), (alone, samples[kind][1])):
                t0 = time.perf_counter()
                thunk()
                store.append(time.perf_counter() - t0)
    out: dict[str, dict[str, Any]] = {}
    for kind, (_, _, steps, scenario) in timed.items():
        out[kind] = {
            "scenario": scenario,
            "steps": steps,
            "repeats": repeats,
            "rollout_us_per_step": 1e6 * statistics.median(samples[kind][0]) / steps,
            "controller_us_per_eval": 1e6 * statistics.median(samples[kind][1]) / controller_evals,
            "rollout_us_per_step_min": 1e6 * min(samples[kind][0]) / steps,
            "controller_us_per_eval_min": 1e6 * min(samples[kind][1]) / controller_evals,
        }
        _log(
            stream,
            f"reproduce cost {kind:<9} rollout {out[kind]['rollout_us_per_step']:.2f} us/step, "
            f"controller alone {out[kind]['controller_us_per_eval']:.3f} us/evaluation (median of {repeats}; "
            f"min {out[kind]['rollout_us_per_step_min']:.2f}, {out[kind]['controller_us_per_eval_min']:.3f})",
        )
    return out


def _ratio(ours: float, paper: float | None) -> float | None:
    if paper is None or not math.isfinite(ours):
        return None
    return ours / paper


def case_rows(results: Sequence[CaseResult]) -> list[dict[str, Any]]:
    """Per case: the paper's numbers (None where it gives none), ours, the ratio ours / paper."""
    rows = []
    for r in results:
        paper = PAPER.get((r.case.scenario, r.case.controller), {})
        m = r.metrics
        rows.append(
            {
                "scenario": r.case.scenario,
                "title": dict(SCENARIOS).get(r.case.scenario, r.case.scenario),
                "controller": r.case.controller,
                "config": r.case.config.source,
                "paper": {k: paper.get(k) for k in PAPER_COMPARED},
                "ours": dict(m),
                "ratio": {k: _ratio(m[k], paper.get(k)) for k in PAPER_COMPARED},
                "peak_voltage": m["peak_voltage"],
                "peak_force": m["peak_force"],
                "diverged": m["diverged"],
                "error": r.error,
            }
        )
    return rows


def build_report(results: Sequence[CaseResult], costs: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """The report's data: per case the paper's and our metrics and their ratio (case_rows); per
    scenario who wins, in the paper and in ours; per controller the adaptive weights (ours, how
    many are independent, the paper's claimed matrices) and the measured cost."""
    rows = case_rows(results)
    failures: list[dict[str, str]] = [{"stage": "run", "case": r.case.label, "error": r.error} for r in results if r.error]
    controllers: dict[str, Any] = {}
    for r in results:
        kind = r.case.controller
        if kind in controllers:
            continue
        try:
            params, static = build(r.case.config, save_every=0)
            ctrl = controller_of(static)
            shapes = weight_shapes(r.case)
            mats = paper_matrices(kind, static.n_links, static.basis_terms)
        except Exception as err:  # the report is still written, with this controller's failure in it
            failures.append({"stage": "weights", "case": r.case.label, "error": _why(err)})
            continue
        try:
            independent = independent_weights(r.case)
        except Exception as err:  # e.g. numpy's "SVD did not converge" on a non-finite Jacobian
            independent = None
            failures.append({"stage": "independent weights", "case": r.case.label, "error": _why(err)})
        controllers[kind] = {
            "summary": registry.get(kind).summary,
            "num_weights": ctrl.num_weights,
            "independent_weights": independent,
            "weights": {k: list(v) for k, v in shapes.items()},
            "paper_matrices": {name: [rows_, cols] for name, rows_, cols in mats},
            "paper_matrix_entries": sum(rows_ * cols for _, rows_, cols in mats),
            "cost": dict(costs.get(kind, {})) if costs else {},
        }
    comparison = []
    by = {(r["scenario"], r["controller"]): r for r in rows}
    for s in SCENARIOS:
        p, q = (by.get((s.name, k)) for k in PAPER_CONTROLLERS)  # the paper's comparison: proposed, standard
        if p is None or q is None:
            continue
        paper_ratio = q["paper"]["mse_task"] / p["paper"]["mse_task"]
        ours_ratio = q["ours"]["mse_task"] / p["ours"]["mse_task"] if p["ours"]["mse_task"] > 0 else (math.nan if math.isnan(p["ours"]["mse_task"]) else math.inf)
        comparison.append({"scenario": s.name, "paper_standard_over_proposed": paper_ratio, "ours_standard_over_proposed": ours_ratio})
    return {
        "paper": "Izadbakhsh, Kheirkhahan, Khorashadizadeh, Robotica 2019, Section 5",
        "note": "The standard controller is a reconstruction (docs/model.md §11): the paper gives neither its equations nor its gains.",
        "device": f"{jax.default_backend()} ({jax.devices()[0].device_kind})",
        "cases": rows,
        "comparison": comparison,
        "controllers": controllers,
        "failures": failures,
    }


def _fmt(x: float | None, spec: str = ".4g") -> str:
    if x is None:
        return DASH
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    return format(x, spec)


def _cost(cost: Mapping[str, Any], key: str) -> str:
    text = _fmt(cost.get(key), ".3g")
    return f"{text} ({_fmt(cost[key + '_min'], '.3g')})" if key + "_min" in cost else text


def format_markdown(report: Mapping[str, Any]) -> str:
    """report.md: the reproduction table, the controller comparison, weights and cost."""
    lines = [
        "# Reproduction of the paper's comparison (Section 5)",
        "",
        f"{report['note']} Ratio = ours / paper; {DASH} where the paper gives no number.",
        "mse_task = 1/2 int |h - h_t|^2 dt (m^2 s), mse_current = 1/2 int |I - I_d|^2 dt (A^2 s).",
        "",
        "| case | controller | mse_task paper | mse_task ours | ratio | mse_current paper | mse_current ours | ratio | peak voltage [V] | peak force [N] |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    baselines = list(dict.fromkeys(r["controller"] for r in report["cases"] if r["controller"] not in PAPER_CONTROLLERS))
    if baselines:  # extra columns: the baselines on the same scenario (the paper has no such rows)
        lines[-2] = lines[-2] + "".join(f" mse_task {b} (ours, no paper value) |" for b in baselines)
        lines[-1] = lines[-1] + "---|" * len(baselines)
    base = {(r["scenario"], r["controller"]): r for r in report["cases"]}
    for r in report["cases"]:
        if r["controller"] not in PAPER_CONTROLLERS:
            continue
        o, p, q = r["ours"], r["paper"], r["ratio"]
        div = " (FAILED)" if r.get("error") else (" (diverged)" if r["diverged"] else "")
        extra = ""
        for b in baselines:
            br = base.get((r["scenario"], b))
            extra += f" {_fmt(br['ours']['mse_task']) + (' (diverged)' if br['diverged'] else '') if br else DASH} |"
        lines.append(
            f"| {r['title']} | {r['controller']}{div} | {_fmt(p['mse_task'])} | {_fmt(o['mse_task'])} | {_fmt(q['mse_task'], '.3g')} "
            f"| {_fmt(p['mse_current'])} | {_fmt(o['mse_current'])} | {_fmt(q['mse_current'], '.3g')} "
            f"| {_fmt(r['peak_voltage'], '.4g')} | {_fmt(r['peak_force'], '.4g')} |{extra}"
        )
    summaries = [(k, c.get("summary")) for k, c in report["controllers"].items() if c.get("summary")]
    if summaries:
        lines += ["", "What each controller is and knows of the plant:", ""]
        lines += [f"- {k}: {text}." for k, text in summaries]
    if report["comparison"]:
        lines += ["", "Who wins (mse_task of standard / proposed; above 1: the proposed controller tracks better):", ""]
        lines += ["| case | paper | ours |", "|---|---|---|"]
        for c in report["comparison"]:
            title = dict(SCENARIOS).get(c["scenario"], c["scenario"])
            lines.append(f"| {title} | {_fmt(c['paper_standard_over_proposed'], '.3g')} | {_fmt(c['ours_standard_over_proposed'], '.3g')} |")
    lines += [
        "",
        "Adaptive weights and measured cost (cost: median (min) of repeated calls of compiled code, the controllers "
        f"timed in turn, device {report['device']}; a rollout step is one RK4 step = 4 controller evaluations):",
        "",
        "| controller | weights carried (ours) | independent | our arrays | paper's matrices | paper's matrix entries | rollout [us/step] | controller alone [us/evaluation] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for kind, c in report["controllers"].items():
        ours = ", ".join(f"{k} {'x'.join(map(str, v))}" for k, v in c["weights"].items())
        paper = ", ".join(f"{k} {r}x{cc}" for k, (r, cc) in c["paper_matrices"].items())
        cost = c["cost"]
        lines.append(
            f"| {kind} | {c['num_weights']} | {_fmt(c['independent_weights'])} | {ours} | {paper} | {c['paper_matrix_entries']} "
            f"| {_cost(cost, 'rollout_us_per_step')} | {_cost(cost, 'controller_us_per_eval')} |"
        )
    lines += [
        "",
        "Independent: how many weights the law can tell apart, the rank of d(I_d, u)/d(weights) over random instants",
        "(fatjax.studies.reproduce.independent_weights); the proposed law's Z = 1_n (x) z repeats z n times, so only the sum",
        "of the n copies of each coefficient acts (the copies start equal and stay equal under eq 29).",
    ]
    if report.get("failures"):
        lines += ["", f"FAILURES ({len(report['failures'])}): these parts have no result; everything else above is complete:", ""]
        lines += [f"- {f['stage']} of {f['case']}: {f['error']}" for f in report["failures"]]
    if report.get("figures"):
        lines += ["", f"Figures ({len(report['figures'])} PNG files beside this report):", ""]
        lines += [f"- {Path(f).name}" for f in report["figures"]]
    return "\n".join(lines) + "\n"


def write_report(report: Mapping[str, Any], out: str | Path) -> list[Path]:
    """Write out/report.md and out/report.json (non-finite floats become null; each atomically); returns the paths."""
    from fatjax.util.io import atomic_write_text, check_output_dir

    out = check_output_dir(out, "out", REPORT_FILES)
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / "report.md", out / "report.json"
    atomic_write_text(md, format_markdown(report))
    atomic_write_text(js, json.dumps(json_safe(dict(report)), indent=2, default=str) + "\n")
    return [md, js]


REPORT_FILES = ("report.md", "report.json")


def output_names(cases: Sequence[Case], figures: bool = True) -> list[str]:
    """Every file name reproduce writes into its directory (checked before the cases run)."""
    from fatjax.studies.plots import simulation_figure_names
    from fatjax.studies.plots_compare import comparison_figure_names

    names = list(REPORT_FILES)
    if figures:
        for c in cases:
            names += simulation_figure_names(c.scenario, c.controller)
        by_scenario = [c.scenario for c in cases]
        names += [n for s in dict.fromkeys(by_scenario) if by_scenario.count(s) > 1 for n in comparison_figure_names(s)]
        names.append("summary_mse_task.png")
    return names


def make_figures(
    results: Sequence[CaseResult], out: str | Path, stream: TextIO | None = sys.stderr, failures: list[dict[str, str]] | None = None,
) -> list[Path]:
    """One PNG per figure: each case's Figs 1-6 / 7-14 style set, and per scenario the
    comparison figures overlaying the controllers (Figs 15, 24 style). failures: a list that
    collects the figures that could not be drawn (the others are still drawn); None: raise."""
    from fatjax.studies.plots import simulation_figures
    from fatjax.studies.plots_compare import comparison_figures, summary_figure

    out = Path(out)
    t0 = time.perf_counter()
    files: list[Path] = []
    by_scenario: dict[str, list[CaseResult]] = {}

    def attempt(what: str, make: Callable[[], list[Path]]) -> None:
        try:
            files.extend(make())
        except Exception as err:  # a figure that cannot be drawn (a diverged trajectory) costs only itself
            if failures is None:
                raise
            failures.append({"stage": "figures", "case": what, "error": _why(err)})

    for r in results:
        if r.trajectory is None:
            continue
        attempt(r.case.label, lambda r=r: simulation_figures(r.trajectory, r.case.config["wall"]["position"], r.case.scenario, out, r.case.controller))
        by_scenario.setdefault(r.case.scenario, []).append(r)
    for name, rs in by_scenario.items():
        if len(rs) > 1:
            title = dict(SCENARIOS).get(name, name)
            attempt(f"{name} comparison", lambda rs=rs, name=name, title=title: comparison_figures(
                [(r.case.controller, r.trajectory) for r in rs], rs[0].case.config["wall"]["position"], name, title, out))
    if results:
        attempt("summary", lambda: [summary_figure(case_rows(results), out / "summary_mse_task.png")])
    _log(stream, f"reproduce: wrote {len(files)} figures to {out}/ ({time.perf_counter() - t0:.1f} s)")
    return files


def reproduce(
    out: str | Path = "out/reproduce",
    config_dir: str | Path | None = None,
    overrides: Iterable[str] | Mapping[str, Any] | None = None,
    figures: bool = True,
    repeats: int = 5,
    stream: TextIO | None = sys.stderr,
    out_key: str = "out",
) -> dict[str, Any]:
    """Run every scenario under every registered controller, measure the costs, write report.md, report.json and the figures into `out`.

    Every input, `out` and the memory of the trajectories are checked before the first case runs
    (ConfigError naming the key or "out"). Nothing is lost at the end: each case's result is
    written to out/cases/<scenario>_<controller>.json as soon as it exists, the report before
    the figures (and again with them); a case, a cost measurement or a figure that fails is
    listed in report["failures"] and the rest still runs. The folder is claimed with
    fatjax.util.rundir (a lock, a manifest whose stale files are removed, an INCOMPLETE marker)."""
    from fatjax.runs.memory import check_run, check_trajectory
    from fatjax.util.io import atomic_write_text, check_output_dir
    from fatjax.util.rundir import run_dir

    t0 = time.perf_counter()
    cases = load_cases(config_dir, overrides)
    out = check_output_dir(out, out_key, output_names(cases, figures))
    check_output_dir(out / CASES_DIR, out_key, case_file_names(cases))
    for case in cases:  # before the folder is claimed: the work budget and the memory
        check_run(case.config)
        check_run(case.config, 1, 1 + repeats, "--repeats")  # measure_costs: a compiling call and `repeats` timed ones
        check_trajectory(case.config, None if figures else 0)
    with run_dir(out, out_key, "fatjax reproduce"):
        (out / CASES_DIR).mkdir(parents=True, exist_ok=True)

        def keep(r: CaseResult) -> None:
            row = {**case_rows([r])[0], "seconds": r.seconds}
            atomic_write_text(out / CASES_DIR / case_file_name(r.case), json.dumps(json_safe(row), indent=2, default=str) + "\n")

        results = run_cases(cases, save_every=None if figures else 0, stream=stream, on_result=keep)
        cost_failure = []
        try:
            failed = {r.case.label for r in results if r.error}
            costs = measure_costs([c for c in cases if c.label not in failed], repeats=repeats, stream=stream)
        except Exception as err:
            costs, cost_failure = {}, [{"stage": "cost", "case": "all", "error": _why(err)}]
        report = build_report(results, costs)
        report["failures"] += cost_failure
        report["figures"] = []
        report["seconds"] = time.perf_counter() - t0
        write_report(report, out)  # before the figures: a figure that fails cannot cost the report
        if figures:
            report["figures"] = [str(f) for f in make_figures(results, out, stream, failures=report["failures"])]
            report["seconds"] = time.perf_counter() - t0
            write_report(report, out)
    return report


CASES_DIR = "cases"


def case_file_name(case: Case) -> str:
    return f"{case.scenario}_{case.controller}.json"


def case_file_names(cases: Sequence[Case]) -> list[str]:
    """The per-case result files, in out/cases/ (written as each case finishes)."""
    return [case_file_name(c) for c in cases]
