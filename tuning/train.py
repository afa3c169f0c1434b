"""The tuning loop for every method: validation, cost counters, one-file checkpoints, exact resume."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from fatjax.config.load import Config, build, use_precision
from fatjax.sim.rollout import Params, Static
from fatjax.studies.sweep import sample
from tuning.methods import Method, Objective, StepInfo, make_method, takes_full_gradient
from tuning.objective import (
    Theta,
    aggregate,
    effort_of,
    gains_of,
    initial_theta,
    make_batch_loss,
    make_batch_parts,
    make_batch_parts_jacobian,
    make_batch_residuals,
    parts_of,
    project,
)
from tuning.spec import TuneSpec, parse_tune


@dataclasses.dataclass
class Problem:
    """Everything a tuning run derives from its config (recomputed identically on resume)."""

    config: Config
    spec: TuneSpec
    params: Params
    static: Static
    train: dict[str, jax.Array]
    val: dict[str, jax.Array]
    train_limits: jax.Array
    val_limits: jax.Array
    initial_val_metrics: Any
    split: bool = False  # the loss runs as a SplitLoss (uses_split_loss for the method setup warmed: make_evaluator, objective_of)


def _limits(spec: TuneSpec, metrics: Any, n: int) -> jax.Array:
    if spec.voltage_limit == "initial":
        return spec.voltage_margin * effort_of(metrics, spec)
    return jnp.full((n,), float(spec.voltage_limit) * spec.voltage_margin)


def training_stages() -> str:
    """What `simulation.stages = "auto"` means for fatjax-tune's training (train, compare, evaluate's job):
    "rolled" under XLA:CPU's whole-loop kernels, which those commands take (fatjax.util.xla), "inline"
    otherwise. A cold job is compile-bound: under whole-loop kernels the rolled stages compile the
    value-and-gradient about 3x faster for calls about 1.4x slower (the values stay the fast formulation's);
    under the thunk runtime rolled calls are slower still (docs/performance.md, "Rolled stages")."""
    from fatjax.util.xla import whole_loops_active

    return "rolled" if jax.default_backend() == "cpu" and whole_loops_active() else "inline"


def resolved_stages(config: Config, auto_stages: str) -> str:
    """The stage layout a run of `config` takes: its simulation.stages, or auto_stages where that is "auto"."""
    stages = config["simulation"]["stages"]
    return auto_stages if stages == "auto" else stages


def setup(config: Config, warm: str | None = None, auto_stages: str = "inline", idle: Callable[[], Any] | None = None) -> Problem:
    """Sample the training and validation sets and evaluate the initial gains on both.

    auto_stages: the stage layout (Static.stages) where the config leaves simulation.stages at "auto":
    "inline" (the race, grad-cost) or "rolled" (training: `training_stages()`). With rolled stages,
    tune.mode = "auto" is reverse mode whatever the number of tuned scalars (the Problem's spec says so).

    warm: a method name (tune.method's registry) whose programs compile in a second thread meanwhile
    (Method.warmup on the same training data with placeholder voltage limits: the limits are data, so
    the compiled programs are the run's own). Tracing is Python and takes turns with the main thread,
    but XLA's compilations of the forward evaluator and of the method's gradient run side by side: on
    the 2-core machine a cold tuning job's setup and first round took 2-3 s less (docs/tuning.md). With a
    SplitLoss (`uses_split_loss` for the warmed method: Problem.split) the forward is the evaluator, and
    the backward's compilation starts first, in a thread of its own (docs/performance.md, "The gradient in two programs"). A
    method's programs compiled per instance rather than in tuning.methods' shared cache (lbfgs's update,
    a small program: its line search calls the objective back) compile again in its first round.

    idle: called in this thread once its evaluations are done, while the second thread may still be
    compiling (the wait's time put to use: fatjax-tune imports its plotting there)."""
    use_precision(config)
    spec = parse_tune(config)
    params, static = build(config, save_every=0)
    static = dataclasses.replace(static, stages=resolved_stages(config, auto_stages))
    if static.stages == "rolled" and spec.mode == "auto":
        # reverse mode with rolled stages: 0.26-0.39 s a value-and-gradient at 2-4 tuned scalars, where forward
        # mode measured 2.2-2.9x slower (through the straightforward formulation then; docs/tuning.md, "Gradients")
        spec = dataclasses.replace(spec, mode="reverse")
    train = {k: jnp.asarray(v) for k, v in sample(spec.dists, spec.train_samples, spec.seed).items()}
    val = {k: jnp.asarray(v) for k, v in sample(spec.dists, spec.validation_samples, spec.validation_seed).items()}
    split = warm is not None and uses_split_loss(static, spec, warm)  # decided by the method that will run
    evaluate = make_evaluator(static, spec, split)
    theta0 = initial_theta(params, spec)
    ones_t, ones_v = jnp.ones(spec.train_samples), jnp.ones(spec.validation_samples)
    ahead = None
    if warm is not None:
        placeholder = Problem(config, spec, params, static, train, val, ones_t, ones_v, None, split)
        job = None
        if split:
            # The forward traced here, once (the evaluations below compile it), and the backward, the longest
            # compilation, traced and lowered from its output types and compiled in a thread of its own from
            # here on: before the second thread builds the method (about 1 s of Python, then beside that
            # compilation; the method's warmup waits for it) and before this thread lowers the forward, so
            # nothing takes turns with it for the interpreter.
            job = split_loss(static, spec).compile(theta0, (params, train, ones_t), wait=False)

        def work() -> None:
            try:
                problem_method(placeholder, warm).warmup(theta0)
            except BaseException:
                if job is not None:  # no compilation left running behind the setup
                    job.thread.join()
                raise
            if job is not None:
                job.join()  # and its error, if it failed (a warm-up that does not wait for it would drop it)

        ahead = _Ahead(work)
    try:
        _, (_, m_train) = evaluate(theta0, params, train, ones_t)
        _, (_, m_val) = evaluate(theta0, params, val, ones_v)
        if idle is not None:
            idle()
        if ahead is not None:
            ahead.join()  # raises the second thread's error
    except BaseException:
        # whatever failed or interrupted this thread (the join included): no thread left compiling behind the
        # caller, nor inside XLA at exit; the second thread's own error, if any, is dropped for this one
        if ahead is not None:
            ahead.thread.join()
        raise
    return Problem(
        config, spec, params, static, train, val,
        _limits(spec, m_train, spec.train_samples), _limits(spec, m_val, spec.validation_samples), m_val, split,
    )


class _Ahead:
    """`work` in a daemon thread; join() waits for it and raises what it raised."""

    def __init__(self, work: Callable[[], Any]):
        import threading

        self.error: BaseException | None = None

        def run() -> None:
            try:
                work()
            except BaseException as e:  # re-raised in the caller's thread by join()
                self.error = e

        self.thread = threading.Thread(target=run, name="fatjax-compile-ahead", daemon=True)
        self.thread.start()

    def join(self) -> None:
        self.thread.join()
        if self.error is not None:
            raise self.error


_EVALUATORS: dict[tuple, Callable[..., Any]] = {}

# mode: the loss's rollout follows it (tuning.objective.rollout_for: rollout_direct in forward mode).
_LOSS_FIELDS = ("controller", "gains", "objective", "cvar_alpha", "weight_current", "weight_effort", "hinge", "hinge_sharpness", "effort",
                "divergence_loss", "mode")


def loss_key(static: Static, spec: TuneSpec) -> tuple:
    """Everything the compiled loss depends on besides its arguments (the scenario data are arguments)."""
    return (static,) + tuple(getattr(spec, f) for f in _LOSS_FIELDS)


class SplitLoss:
    """The training loss and its reverse-mode gradient as two programs (`split_loss`):

    forward(theta, params, scenarios, limits) -> (loss, pullback, (losses (B,), metrics (B,))): the batch
        loss (tuning.objective.make_batch_loss) by jax.vjp, so it also returns the residuals its gradient
        needs (`pullback`, a pytree of arrays: 23 MB for the shipped job's 8 scenarios);
    backward(pullback, loss) -> d loss / d theta (theta's pytree).

    The forward is the training's evaluator too (make_evaluator), so a cold job compiles two programs
    where it compiled three (the evaluator, and value-and-gradient's forward and backward in one), and
    the backward, the larger, compiles beside the forward (in a thread of its own: `compile`, which setup
    calls first)."""

    def __init__(self, forward: Callable[..., Any], backward: Callable[..., Any]):
        import threading

        self.forward, self.backward = forward, backward
        self._lock = threading.Lock()
        self._jobs: dict[Any, _Ahead] = {}

    def value_and_grad(self, theta: Theta, data: Any) -> tuple[jax.Array, Theta]:
        """(loss, d loss / d theta) at theta on data = (params, scenarios, limits)."""
        loss, pullback, _ = self.forward(theta, *data)
        return loss, self.backward(pullback, loss)

    def compile(self, theta: Theta, data: Any, wait: bool = True) -> _Ahead:
        """Compile both programs for these argument types, running neither (JAX's caches then serve the calls):
        traced and lowered in this thread (a second trace of the forward is a cache hit), compiled in a thread
        of its own, the backward first; once per argument types, a second call (another thread's) waits for
        the first's job. wait=False returns once the job has started: join() the returned job."""
        traced = self.forward.trace(theta, *data)
        leaves, tree = jax.tree_util.tree_flatten((theta, data))
        signature = (tree, tuple((np.shape(x), x.dtype if hasattr(x, "dtype") else np.result_type(x), bool(getattr(x, "weak_type", False)))
                                 for x in leaves))
        with self._lock:
            job = self._jobs.get(signature)
            if job is None:
                lowered = self.backward.trace(traced.out_info[1], traced.out_info[0]).lower()

                def build() -> None:
                    try:
                        lowered.compile()
                        traced.lower().compile()
                    except BaseException:
                        with self._lock:  # a failure is not kept: the next caller tries again
                            self._jobs.pop(signature, None)
                        raise

                job = self._jobs[signature] = _Ahead(build)
        if wait:
            job.join()
        return job


_SPLITS: dict[tuple, SplitLoss] = {}


def uses_split_loss(static: Static, spec: TuneSpec, method: str) -> bool:
    """Whether a training run of `method` runs its loss as a SplitLoss: with rolled stages (fatjax-tune's
    training under whole-loop kernels: `training_stages`) in reverse mode, for a method whose steps take
    the full set's gradient (tuning.methods.takes_full_gradient: lbfgsb, the configs' default). There the
    two programs compile in less wall time on two cores and run as fast (docs/performance.md, "The
    gradient in two programs"); elsewhere (inline stages, forward mode, a gradient-free or minibatch
    method, and a setup without a method to warm: the race, grad-cost) the evaluator is the forward alone
    and a gradient one program. setup decides it (Problem.split)."""
    return static.stages == "rolled" and spec.mode == "reverse" and takes_full_gradient(method, spec)


def split_loss(static: Static, spec: TuneSpec) -> SplitLoss:
    """The SplitLoss of (static, spec)'s batch loss, cached per loss_key (so its compiled programs are shared)."""
    key = loss_key(static, spec)
    if key not in _SPLITS:
        batch_loss = make_batch_loss(static, spec)

        def forward(theta: Theta, params: Params, scenarios: dict[str, jax.Array], limits: jax.Array) -> Any:
            loss, pullback, aux = jax.vjp(lambda th: batch_loss(th, params, scenarios, limits), theta, has_aux=True)
            return loss, pullback, aux

        def backward(pullback: Any, loss: jax.Array) -> Theta:
            return pullback(jnp.ones_like(loss))[0]

        _SPLITS[key] = SplitLoss(jax.jit(forward), jax.jit(backward))
    return _SPLITS[key]


def make_evaluator(static: Static, spec: TuneSpec, split: bool = False) -> Callable[..., Any]:
    """evaluate(theta, params, scenarios, limits) -> (loss, (losses (B,), metrics (B,))) for any B.

    One compiled program per (static, loss), of batch size tune.train_samples: a larger set (the
    validation and held-out sets) runs through it in chunks of that size, the last padded with
    copies of its last scenario (whose results are dropped), and the loss is aggregated over all
    B scenarios (tuning.objective.aggregate). So the training, validation and held-out sets share
    one forward compilation (each batch shape compiled its own: seconds on a cold cache). With split
    (a Problem's `split`: the training runs a SplitLoss) that program is the split's forward, the pullback
    dropped: it also writes the gradient's residuals (23 MB a call at the shipped job's 8 scenarios, what
    a value-and-gradient of the training set holds anyway) and runs as fast as the forward alone
    (docs/performance.md, "The gradient in two programs")."""
    key = (loss_key(static, spec), split)
    if key not in _EVALUATORS:
        if split:  # the split's forward, its pullback dropped: one program for both
            split_forward = split_loss(static, spec).forward

            def forward(theta: Theta, params: Params, scenarios: dict[str, jax.Array], limits: jax.Array) -> Any:
                loss, _, aux = split_forward(theta, params, scenarios, limits)
                return loss, aux

            _EVALUATORS[key] = forward
        else:
            _EVALUATORS[key] = jax.jit(make_batch_loss(static, spec))
    compiled, size = _EVALUATORS[key], spec.train_samples

    def evaluate(theta: Theta, params: Params, scenarios: dict[str, jax.Array], limits: jax.Array) -> Any:
        n = int(limits.shape[0])
        if n == size:
            return compiled(theta, params, scenarios, limits)
        idx = np.minimum(np.arange(-(-n // size) * size), n - 1).reshape(-1, size)  # pad: repeat the last
        parts = [compiled(theta, params, {k: v[i] for k, v in scenarios.items()}, limits[i])[1] for i in idx]
        losses, metrics = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs)[:n], *parts)
        return aggregate(losses, spec), (losses, metrics)

    return evaluate


def evaluator_of(pb: Problem) -> Callable[..., Any]:
    """`make_evaluator` for a Problem: its static structure, its spec and its `split`, so every caller
    reuses the program setup compiled for the training set."""
    return make_evaluator(pb.static, pb.spec, pb.split)


def objective_of(pb: Problem) -> Objective:
    """The training objective on the full training set (adam draws minibatches through `subset`)."""
    batch_loss = make_batch_loss(pb.static, pb.spec)

    def loss(theta: Theta, data: Any) -> jax.Array:
        return batch_loss(theta, *data)[0]

    def subset(data: Any, idx: jax.Array) -> Any:
        params, scenarios, limits = data
        return params, {k: v[idx] for k, v in scenarios.items()}, limits[idx]

    evaluate = evaluator_of(pb)  # compiled by setup for the training set's shape

    def value(theta: Theta, data: Any) -> jax.Array:
        return evaluate(theta, *data)[0]

    residuals = None
    if pb.spec.objective == "mean":
        batch_residuals = make_batch_residuals(pb.static, pb.spec)

        def residuals(theta: Theta, data: Any) -> jax.Array:
            return batch_residuals(theta, *data)

    parts = parts_jacobian = None
    if pb.spec.objective == "mean":
        batch_parts = make_batch_parts(pb.static, pb.spec)
        batch_parts_jacobian = make_batch_parts_jacobian(pb.static, pb.spec, pb.spec.sqp_peaks(), pb.spec.sqp_gauss_newton())

        def parts(theta: Theta, data: Any) -> tuple[jax.Array, jax.Array]:
            return batch_parts(theta, *data)

        def parts_jacobian(theta: Theta, data: Any) -> tuple[jax.Array, ...]:
            return batch_parts_jacobian(theta, *data)

    def value_limits(theta: Theta, data: Any) -> tuple[Any, Any]:
        loss_value, (_, m) = evaluate(theta, *data)
        return loss_value, parts_of(m, data[2], pb.spec)[1]

    value_and_grad = compile_gradient = None
    if pb.split:
        split = split_loss(pb.static, pb.spec)
        value_and_grad, compile_gradient = split.value_and_grad, split.compile

    return Objective(loss, (pb.params, pb.train, pb.train_limits), pb.spec.train_samples, subset,
                     key=loss_key(pb.static, pb.spec), value=value, residuals=residuals, parts=parts,
                     parts_jacobian=parts_jacobian, value_limits=value_limits, value_and_grad=value_and_grad,
                     compile_gradient=compile_gradient)


def problem_method(pb: Problem, name: str | None = None) -> Method:
    """The method `name` (default: tune.method) on this problem's training objective."""
    theta0 = initial_theta(pb.params, pb.spec)
    return make_method(name or pb.spec.method, pb.spec, objective_of(pb), theta0)


def config_fingerprint(config: Config) -> str:
    text = json.dumps(config.to_dict(), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- checkpoints
CHECKPOINT = "checkpoint.ckpt"
_MAGIC = b"fatjax-tune checkpoint 2 npz+json\n"  # fatjax.util.checkpoint: no pickle, nothing executable
_PICKLED = {b"fatjax-tune checkpoint 1\n": "an old pickled checkpoint, refused unread (loading it could run code planted in it); "
                                            "delete it and run without --resume"}
_FIELDS = frozenset({"fingerprint", "method", "step", "best_val", "best_theta", "history", "counters", "state"})


def save_checkpoint(out: Path, payload: dict[str, Any]) -> Path:
    """One file, DIR/checkpoint.ckpt (fatjax.util.checkpoint: arrays + JSON, SHA-256, atomic)."""
    from fatjax.util.checkpoint import write_tree

    return write_tree(Path(out) / CHECKPOINT, payload, _MAGIC)


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint's payload, its hash checked, never executed; a one-line UsageError naming the file otherwise."""
    from fatjax.cli.main import UsageError
    from fatjax.util.checkpoint import CheckpointError, read_tree

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--resume: no checkpoint {path}")
    try:
        payload = read_tree(path, _MAGIC, _PICKLED)
    except CheckpointError as err:
        raise UsageError(str(err)) from None
    if not isinstance(payload, dict) or not _FIELDS <= payload.keys():
        raise UsageError(f"{path}: corrupt or truncated checkpoint (missing fields); delete it, or run without --resume")
    return payload


def refuse_earlier_checkpoint(out: str | Path) -> None:
    """A fresh run must not silently replace an earlier run's checkpoint in `out`."""
    from fatjax.cli.main import UsageError

    if (Path(out) / CHECKPOINT).exists():
        raise UsageError(f"--out: {out} holds the checkpoint of an earlier run; continue it with --resume, or replace it with --force")


def check_resume(config: Config, out: str | Path, stages: str | None = None) -> dict[str, Any]:
    """Read and check `out`'s checkpoint against `config` (cheap: before any compilation); stages: the
    stage layout this run takes (Static.stages), which must be the checkpoint's (their values differ in
    the last bits, so a resume across layouts would not be exact). A checkpoint without the field
    (written before the fifteenth session) ran inline."""
    from fatjax.cli.main import UsageError

    payload = read_checkpoint(Path(out) / CHECKPOINT)
    if payload["fingerprint"] != config_fingerprint(config):
        raise UsageError(f"--resume: the checkpoint in {out} was made with a different config (or --seed)")
    made = payload.get("stages", "inline")
    if stages is not None and made != stages:
        raise UsageError(f"--resume: the checkpoint in {out} was made with {made} stages and this run would take {stages} "
                         f"(simulation.stages = \"auto\" follows FATJAX_XLA_WHOLE_LOOPS); resume with the same setting, "
                         f"or set simulation.stages = \"{made}\"")
    return payload


# ----------------------------------------------------------------------------- loop
@dataclasses.dataclass
class TuneResult:
    problem: Problem
    theta: Theta
    best_theta: Theta
    history: list[dict[str, Any]]
    skipped: int
    wall_time: float
    method: str = "adam"
    setup_s: float = math.nan  # sampling + the initial gains on both sets (their forward compilation included)


def _point_key(theta: Theta) -> bytes:
    return b"".join(np.asarray(v).tobytes() for _, v in sorted(theta.items()))


def drive(
    pb: Problem,
    method: Method,
    *,
    iterations: int | None = None,
    budget_s: float | None = None,
    budget_cost: float | None = None,
    grad_cost: float = 1.0,
    validate_every: int = 1,
    checkpoint_every: int | None = None,
    out: Path | None = None,
    fingerprint: str = "",
    resume: dict[str, Any] | None = None,
    stop_after: int | None = None,
    progress: bool = True,
    label: str = "tuning",
) -> tuple[Theta, Theta, list[dict[str, Any]], int]:
    """Run `method` until `iterations`, `stop_after`, `budget_s` (seconds inside its steps) or
    `budget_cost` (rollout-equivalents: forward scenario-rollouts + grad_cost x scenario-gradients).

    Validation (the point the method returns, on the held-out set) is timed and counted apart:
    it is measurement, not search. Returns (final point, best validated point, history, skipped).
    """
    from fatjax.util.progress import Progress

    evaluate = evaluator_of(pb)
    theta0 = initial_theta(pb.params, pb.spec)
    cache: dict[bytes, float] = {}

    def validate(th: Theta) -> float:
        key = _point_key(th)
        if key not in cache:
            cache[key] = float(evaluate(th, pb.params, pb.val, pb.val_limits)[0])
        return cache[key]

    if resume is not None:
        state = method.load(resume["state"], theta0)
        start, best_val, history = int(resume["step"]), float(resume["best_val"]), list(resume["history"])
        best_theta = {k: jnp.asarray(v) for k, v in resume["best_theta"].items()}
        counters = dict(resume["counters"])
    else:
        state = method.init(theta0)
        start, counters = 0, {"wall_s": 0.0, "rollouts": 0, "grad_evals": 0, "skipped": 0}
        best_theta = method.point(state)
        best_val = validate(best_theta)
        history = [_row(0, math.nan, math.nan, best_val, best_val, counters, grad_cost, best_theta)]

    def cost() -> float:
        return counters["rollouts"] - counters["grad_evals"] + grad_cost * counters["grad_evals"]

    total = iterations if iterations is not None else 0
    bar = Progress(total, label) if progress and total else None
    if bar:
        bar.count = start
    k = start
    while True:
        if (iterations is not None and k >= iterations) or (stop_after is not None and k >= stop_after):
            break
        if (budget_s is not None and counters["wall_s"] >= budget_s) or (budget_cost is not None and cost() >= budget_cost):
            break
        t0 = time.perf_counter()
        state, info = method.step(state, k)
        counters["wall_s"] += time.perf_counter() - t0
        counters["rollouts"] += info.rollouts
        counters["grad_evals"] += info.grad_evals
        counters["skipped"] = info.skipped
        k += 1
        point = method.point(state)
        val = math.nan
        if k % validate_every == 0 or k == iterations or info.done:
            val = validate(point)
            if val < best_val:
                best_val, best_theta = val, point
        history.append(_row(k, info.loss, info.grad_norm, val, best_val, counters, grad_cost, point))
        if out is not None and checkpoint_every and (k % checkpoint_every == 0 or k == iterations or k == stop_after or info.done):
            payload = {
                "fingerprint": fingerprint, "stages": pb.static.stages, "method": method.name, "step": k, "best_val": best_val,
                "best_theta": {n: np.asarray(v) for n, v in best_theta.items()}, "history": history,
                "counters": counters, "state": method.dump(state),
            }
            save_checkpoint(out, payload)
        if bar:
            note = f"loss {info.loss:.4g}" + (f" |g| {info.grad_norm:.3g}" if info.grad_norm == info.grad_norm else "")
            bar.update(1, note + (f" val {val:.4g}" if val == val else "") + f" best {best_val:.4g}")
        elif progress and iterations is None and k % 5 == 0:
            print(f"{label}: {k} iterations, {counters['wall_s']:.1f} s, best val {best_val:.4g}", file=sys.stderr)
        if info.done:  # converged or stopped (lbfgsb): further iterations would evaluate nothing
            break
    return method.point(state), best_theta, history, int(counters["skipped"])


def train(
    config: Config,
    out: str | Path,
    resume: bool = False,
    stop_after: int | None = None,
    progress: bool = True,
    problem: Problem | None = None,
    method: str | None = None,
    idle: Callable[[], Any] | None = None,
) -> TuneResult:
    """Tune the gains named in [tune] with tune.method (or `method`); checkpoint to `out` every
    tune.checkpoint_every iterations.

    stop_after: end after this many total iterations (as an interruption would), leaving a
    checkpoint that `resume=True` continues exactly (bitwise on CPU). idle: setup's (run while its
    second thread compiles; not called with a given `problem`, which is set up already).
    """
    out = Path(out)
    t_start = time.perf_counter()
    stages = problem.static.stages if problem is not None else resolved_stages(config, training_stages())
    payload = check_resume(config, out, stages) if resume else None  # before any compilation
    out.mkdir(parents=True, exist_ok=True)
    t_setup = time.perf_counter()
    pb = problem
    if pb is None:
        name = method or parse_tune(config).method
        if progress:  # the longest silent part of a cold job: say what it is doing
            print(f"tuning ({name}): sampling the scenarios, evaluating the initial gains and compiling the method's programs ...",
                  file=sys.stderr, flush=True)
        pb = setup(config, warm=name, auto_stages=stages, idle=idle)
        if progress:
            print(f"tuning ({name}): set up in {time.perf_counter() - t_setup:.1f} s", file=sys.stderr, flush=True)
    setup_s = time.perf_counter() - t_setup
    spec = pb.spec
    m = problem_method(pb, method)
    if payload is not None and payload["method"] != m.name:
        from fatjax.cli.main import UsageError

        raise UsageError(f"--resume: the checkpoint in {out} is of method {payload['method']!r}, not {m.name!r}")
    theta, best_theta, history, skipped = drive(
        pb, m, iterations=spec.iterations, validate_every=spec.validate_every, checkpoint_every=spec.checkpoint_every,
        out=out, fingerprint=config_fingerprint(config), resume=payload, stop_after=stop_after, progress=progress,
        label=f"tuning ({m.name})",
    )
    return TuneResult(pb, theta, best_theta, history, skipped, time.perf_counter() - t_start, m.name, setup_s)


def _row(step: int, loss: float, gnorm: float, val: float, best: float, counters: dict[str, Any], grad_cost: float, theta: Theta) -> dict[str, Any]:
    row: dict[str, Any] = {
        "step": step, "loss": loss, "grad_norm": gnorm, "val_loss": val, "best_val_loss": best,
        "skipped": counters["skipped"], "wall_s": counters["wall_s"], "rollouts": counters["rollouts"],
        "grad_evals": counters["grad_evals"],
        "rollout_equiv": counters["rollouts"] - counters["grad_evals"] + grad_cost * counters["grad_evals"],
    }
    for k, v in gains_of(theta).items():
        vals = np.atleast_1d(np.asarray(v))
        for i, x in enumerate(vals):
            row[f"{k}[{i}]" if vals.size > 1 else k] = float(x)
    return row


__all__ = [
    "CHECKPOINT", "Problem", "StepInfo", "TuneResult", "check_resume", "drive", "evaluator_of", "make_evaluator",
    "objective_of", "problem_method", "project", "read_checkpoint", "refuse_earlier_checkpoint", "save_checkpoint", "setup", "train",
]
