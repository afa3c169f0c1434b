"""The seven tuners behind one interface: `lbfgsb`, `gauss_newton`, `sqp`, `adam`, `lbfgs`, `cmaes`, `random`.

All seven minimise the same training objective (tuning.objective: mse_task + penalties,
the mean or CVaR over scenarios) over the same log-space box [tune.bounds]:

- adam: optax adam on log-gains, projected into the box after every step (tuning.train's
  optimiser, unchanged); a minibatch of `tune.batch` scenarios per step.
- lbfgs: optax.lbfgs with its zoom line search on the full training set (a deterministic
  objective). It works in unconstrained coordinates u with log-gain = lo + (hi - lo) sigmoid(u),
  so the line search never evaluates a gain outside the box. Gradients in tune.mode, as adam's.
- lbfgsb: scipy's L-BFGS-B in z (box-normalised log-gains), driven one value-and-gradient at a
  time through its reverse-communication routine, so its state is numpy arrays (exact resume);
  K starts in lockstep, their points one batched call; optional forward-only screening.
- gauss_newton: Levenberg-Marquardt on the loss's residuals (tuning.objective.make_batch_residuals)
  in the same z, J by forward mode reduced to J^T J inside the compiled call; one evaluation
  (normal equations or a forward-only trial) per iteration; numpy state (exact resume).
- sqp: trust-region SQP on the loss's parts (tuning.objective.make_batch_parts): BFGS (or, with
  tune.sqp.hessian = "gauss_newton", its residuals' Gauss-Newton matrix) on the smooth tracking part,
  each scenario's voltage limit linearised inside the penalty, the model minimised over
  box and trust region; optionally after `explore` CMA-ES generations; numpy state (exact resume).
- cmaes: pycma's CMAEvolutionStrategy in box-normalised coordinates z in [0, 1]^d
  (z = (log-gain - lo) / (hi - lo), pycma's BoundTransform keeps candidates inside);
  each generation's candidates x training scenarios are one vmapped call.
- random: candidates uniform in z (log-uniform gains), `population` per iteration, one
  batched call each; the floor every other method must beat.

A method's state is a pytree or a small dict; `dump` turns it into arrays, numbers and
lists (what fatjax.util.checkpoint stores, no pickle; CMA-ES as its seed's replay: every
generation's fitness values) and `load` restores it bit-exactly, so a resumed run equals an
uninterrupted one. Costs are counted per iteration: scenario-rollouts (every scenario
simulated, forward or as part of a gradient) and scenario-gradients.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable, Hashable, Iterator
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from fatjax.util import levenberg
from tuning.objective import Theta, pick_mode, project
from tuning.spec import TuneSpec


# Adam (the `adam` method): clip, adam(schedule), skip non-finite steps, project into the bounds.
def make_optimizer(spec: TuneSpec) -> optax.GradientTransformation:
    """clip_by_global_norm -> adam(schedule), skipping non-finite updates (counted in the state)."""
    if spec.schedule == "cosine":
        lr: Any = optax.cosine_decay_schedule(spec.learning_rate, spec.iterations, alpha=0.05)
    else:
        lr = spec.learning_rate
    opt = optax.chain(optax.clip_by_global_norm(spec.clip_norm), optax.adam(lr))
    return optax.apply_if_finite(opt, max_consecutive_errors=10**9)


def apply_update(opt: optax.GradientTransformation, spec: TuneSpec, theta: Theta, grads: Theta, state: Any) -> tuple[Theta, Any]:
    """One optimiser step then projection into the bounds; a non-finite gradient leaves theta unchanged."""
    updates, state = opt.update(grads, state, theta)
    return project(optax.apply_updates(theta, updates), spec), state


def skipped_steps(state: Any) -> int:
    return int(state.total_notfinite)


__all__ = ["Adam", "Box", "Cmaes", "Lbfgs", "Lbfgsb", "Method", "Objective", "RandomSearch", "Sqp", "StepInfo", "make_method",
           "takes_full_gradient"]


@dataclasses.dataclass(frozen=True)
class Objective:
    """The training objective a method minimises.

    loss(theta, data) -> scalar, traceable; data: a pytree of arrays passed as an argument
    (so compiled functions are reused); n: scenarios in data; subset(data, idx): the data
    of scenarios idx (adam's minibatches; None: always the full set); key: hashable, what
    loss depends on besides its arguments, so compiled functions are cached per key
    (None: never cached, as for a test's closed-form objective); value(theta, data) -> scalar:
    optional, the same loss as a function already compiled for data's shape (tuning.train's
    evaluator), so that forward-only evaluations one point at a time (lbfgsb's screening) add no
    compilation to a run (None: lbfgsb screens by one batched call of its own); residuals(theta, data) ->
    (M,): optional, a vector whose squares sum to loss (gauss_newton needs it); parts(theta, data) ->
    (smooth, c (B,)): optional, loss = smooth + (weight_effort / B) sum hinge(c_i)^2
    (tuning.objective.make_batch_parts; sqp models the two apart; None: all of loss is smooth);
    parts_jacobian(theta, data) -> (u, du / dx) or (u, du / dx, A): optional, [smooth, c...] and its Jacobian
    in the flat log-gains, built per scenario (tuning.objective.make_batch_parts_jacobian; None: sqp takes the
    Jacobian of parts by forward mode), and with tune.sqp.hessian = "gauss_newton" the smooth part's
    Gauss-Newton matrix / 2 in the same flat coordinates; value_limits(theta, data) -> (loss, c (B,)): optional, value's loss
    and each scenario's limit c_i of parts from the same compiled call (sqp's second-order correction);
    value_and_grad(theta, data) -> (loss, d loss / d theta): optional, the reverse-mode value-and-gradient
    as the objective compiles it (tuning.train.SplitLoss: the evaluator's program, then a backward one;
    None: jit(value_and_grad(loss))), taken by every method that asks for the full set's gradient
    (full_value_and_grad); compile_gradient(theta, data): optional, compiles value_and_grad for these
    argument types without running it (lbfgsb's warmup).
    """

    loss: Callable[[Theta, Any], jax.Array]
    data: Any
    n: int
    subset: Callable[[Any, jax.Array], Any] | None = None
    key: Hashable | None = None
    value: Callable[[Theta, Any], Any] | None = None
    residuals: Callable[[Theta, Any], jax.Array] | None = None
    parts: Callable[[Theta, Any], tuple[jax.Array, jax.Array]] | None = None
    parts_jacobian: Callable[[Theta, Any], tuple[jax.Array, ...]] | None = None
    value_limits: Callable[[Theta, Any], tuple[Any, Any]] | None = None
    value_and_grad: Callable[[Theta, Any], tuple[jax.Array, Any]] | None = None
    compile_gradient: Callable[[Theta, Any], Any] | None = None


@dataclasses.dataclass
class StepInfo:
    loss: float  # training loss: at the iterate before the step (adam, lbfgs), best so far (lbfgsb, cmaes, random)
    grad_norm: float  # of the training loss at that iterate; nan for the gradient-free methods
    rollouts: int  # scenario-rollouts simulated in this iteration (forward, or inside a gradient)
    grad_evals: int  # scenario-gradients in this iteration
    skipped: int = 0  # total non-finite steps skipped so far (adam; lbfgsb: non-finite evaluations replaced)
    done: bool = False  # the method has converged or stopped: further steps would do nothing (lbfgsb)


_JIT: dict[Hashable, Callable[..., Any]] = {}


def _cached(key: Hashable | None, build: Callable[[], Callable[..., Any]]) -> Callable[..., Any]:
    if key is None:
        return build()
    if key not in _JIT:
        _JIT[key] = build()
    return _JIT[key]


class Box:
    """Log-space box bounds as flat vectors: theta <-> z in [0, 1]^d."""

    def __init__(self, bounds: dict[str, tuple[float, float]], theta_like: Theta):
        flat, self._unravel = ravel_pytree({k: jnp.asarray(v) for k, v in theta_like.items()})
        lo, _ = ravel_pytree({k: jnp.full_like(jnp.asarray(v), math.log(bounds[k][0])) for k, v in theta_like.items()})
        hi, _ = ravel_pytree({k: jnp.full_like(jnp.asarray(v), math.log(bounds[k][1])) for k, v in theta_like.items()})
        self.lo, self.width = np.asarray(lo), np.asarray(hi) - np.asarray(lo)
        self.dim = int(flat.size)

    def to_theta(self, z: jax.Array) -> Theta:
        return self._unravel(jnp.asarray(self.lo) + jnp.asarray(z) * jnp.asarray(self.width))

    def host_theta(self, z: Any) -> Theta:
        """to_theta outside jit, as uncommitted arrays: a committed argument would recompile the rollout's jit."""
        return host(self.to_theta(jnp.asarray(np.asarray(z))))

    def from_theta(self, theta: Theta) -> np.ndarray:
        flat, _ = ravel_pytree({k: jnp.asarray(v) for k, v in theta.items()})
        return (np.asarray(flat) - self.lo) / self.width


def host(theta: Theta) -> Theta:
    """theta via host memory: plain uncommitted device arrays, so every compiled function sees the same kind
    of argument (jit keys its cache on committed-ness; an output of a compiled call or a callback is committed)."""
    return {k: jnp.asarray(np.asarray(v)) for k, v in theta.items()}


def _leaves_dump(state: Any) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]


def _leaves_load(blob: list[np.ndarray], like: Any) -> Any:
    leaves = jax.tree_util.tree_leaves(like)
    if len(blob) != len(leaves):
        raise ValueError(f"expected {len(leaves)} state arrays, found {len(blob)}")
    restored = [jnp.asarray(b, dtype=jnp.asarray(x).dtype).reshape(jnp.shape(x)) for b, x in zip(blob, leaves, strict=True)]
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(like), restored)


class Method:
    """init(theta0) -> state; step(state, k) -> (state, StepInfo); point(state) -> the gains it returns now."""

    name = ""
    gradient = False

    def __init__(self, spec: TuneSpec, objective: Objective, seed: int):
        self.spec, self.obj, self.seed = spec, objective, seed

    def init(self, theta0: Theta) -> Any:
        raise NotImplementedError

    def step(self, state: Any, k: int) -> tuple[Any, StepInfo]:
        raise NotImplementedError

    def point(self, state: Any) -> Theta:
        raise NotImplementedError

    def warmup(self, theta0: Theta) -> None:
        """Compile everything step() runs (here: by one step on a throwaway state)."""
        self.step(self.init(theta0), 0)

    def dump(self, state: Any) -> Any:
        return _leaves_dump(state)

    def load(self, blob: Any, theta0: Theta) -> Any:
        return _leaves_load(blob, self.init(theta0))

    def _key(self, *extra: Hashable) -> Hashable | None:
        return None if self.obj.key is None else (self.obj.key, self.name, *extra)


def _value_and_grad(f: Callable[..., jax.Array], mode: str) -> Callable[..., tuple[jax.Array, Any]]:
    """value_and_grad of f(theta, *args) in theta, reverse or forward (jacfwd); "auto" decides at trace
    time by the number of scalars in theta (tuning.objective.pick_mode)."""

    def vg(theta: Any, *args: Any) -> tuple[jax.Array, Any]:
        leaves = theta if isinstance(theta, dict) else {"x": theta}
        if pick_mode(mode, leaves) == "reverse":
            return jax.value_and_grad(f)(theta, *args)

        def both(th: Theta) -> tuple[jax.Array, jax.Array]:
            v = f(th, *args)
            return v, v

        grad, value = jax.jacfwd(both, has_aux=True)(theta)
        return value, grad

    return vg


def full_value_and_grad(obj: Objective, mode: str = "reverse") -> Callable[..., tuple[jax.Array, Any]]:
    """jit(value_and_grad(obj.loss)) in `mode`, cached: shared by adam, lbfgs and the race's cost probe;
    the objective's own value_and_grad where it has one (it is reverse mode: tuning.train.uses_split_loss)."""
    if obj.value_and_grad is not None:
        return obj.value_and_grad
    return _cached(None if obj.key is None else (obj.key, "vg", mode), lambda: jax.jit(_value_and_grad(obj.loss, mode)))


class Adam(Method):
    """Today's tuner: clip_by_global_norm -> adam(schedule), apply_if_finite, projection; minibatch per step."""

    name, gradient = "adam", True

    def __init__(self, spec: TuneSpec, objective: Objective, seed: int):

        super().__init__(spec, objective, seed)
        self.opt = make_optimizer(spec)
        self.batch = min(spec.batch, objective.n) if objective.subset is not None else objective.n
        opt = self.opt
        self._vg = full_value_and_grad(objective, spec.mode)
        self._subset = _cached(self._key("subset"), lambda: jax.jit(objective.subset)) if objective.subset is not None else None

        def update(theta: Theta, grads: Any, opt_state: Any):
            theta, opt_state = apply_update(opt, spec, theta, grads, opt_state)
            return theta, opt_state, optax.tree.norm(grads)

        key = self._key(spec.learning_rate, spec.schedule, spec.clip_norm, spec.iterations, tuple(sorted(spec.bounds.items())))
        self._update = _cached(key, lambda: jax.jit(update))

    def init(self, theta0: Theta) -> Any:
        return (theta0, self.opt.init(theta0))

    def step(self, state: Any, k: int) -> tuple[Any, StepInfo]:

        theta, opt_state = state
        data = self.obj.data
        if self.batch < self.obj.n:
            idx = jax.random.choice(jax.random.fold_in(jax.random.key(self.seed), k), self.obj.n, (self.batch,), replace=False)
            data = self._subset(data, idx)
        loss, grads = self._vg(host(theta), data)
        theta, opt_state, gnorm = self._update(theta, grads, opt_state)
        info = StepInfo(float(loss), float(gnorm), self.batch, self.batch, skipped_steps(opt_state))
        return (theta, opt_state), info

    def point(self, state: Any) -> Theta:
        return state[0]


class Lbfgs(Method):
    """optax.lbfgs + zoom line search on the full training set, in sigmoid coordinates inside the box."""

    name, gradient = "lbfgs", True
    EDGE = 1e-6  # initial z kept this far inside the box (sigmoid's logit is infinite on the bound)

    def __init__(self, spec: TuneSpec, objective: Objective, seed: int, box: Box):
        super().__init__(spec, objective, seed)
        o = spec.opts("lbfgs")
        self.box = box
        self.opt = optax.lbfgs(
            memory_size=o["memory_size"],
            linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=o["max_linesearch_steps"], verbose=False),
        )
        opt = self.opt
        self._vg = full_value_and_grad(objective, spec.mode)
        fn = self._host_objective()

        def step(u: jax.Array, state: Any, value: jax.Array, grad: jax.Array):
            updates, state = opt.update(grad, state, u, value=value, grad=grad, value_fn=fn)
            return optax.apply_updates(u, updates), state, optax.tree.get(state, "num_linesearch_steps")

        self._step = jax.jit(step)  # cheap to compile: the objective inside is a callback
        self._compiled: Any = None

    def warmup(self, theta0: Theta) -> None:
        """Compile the value_and_grad (one evaluation) and the L-BFGS update (ahead of time, without
        running a whole line search on a throwaway state)."""
        u, opt_state = self.init(theta0)
        value, grad = (jnp.asarray(x) for x in self.value_and_grad_u(u))
        self._compiled = self._step.lower(u, opt_state, value, grad).compile()

    def value_and_grad_u(self, u: Any) -> tuple[np.ndarray, np.ndarray]:
        """(loss, d loss / du) at u, through the shared compiled value_and_grad in log-gains:
        d/du loss(lo + w sigmoid(u)) = d loss / d theta x w s (1 - s), in Box's flat order."""
        s = self.sigmoid(u)
        # JAX runs callbacks under default_device(cpu:0), which is part of jit's cache key: unset it,
        # or the rollout's value_and_grad would compile a second time for the line search.
        with jax.default_device(None):
            value, g_theta = self._vg(self.box.host_theta(s), self.obj.data)
        grad = np.asarray(ravel_pytree(g_theta)[0]) * self.box.width * s * (1.0 - s)
        return np.asarray(value, np.float64), grad.astype(np.float64)

    def _host_objective(self) -> Callable[[jax.Array], jax.Array]:
        """The line search's value_fn: a custom-VJP function whose value and gradient come from one
        host callback into the compiled value_and_grad. Inlining the rollout's gradient into the zoom
        line search instead traces it three times (three more gradient compilations, ~1 min each here)."""
        shapes = (jax.ShapeDtypeStruct((), jnp.float64), jax.ShapeDtypeStruct((self.box.dim,), jnp.float64))

        @jax.custom_vjp
        def fn(u: jax.Array) -> jax.Array:
            return jax.pure_callback(lambda x: self.value_and_grad_u(x)[0], shapes[0], u)

        def fwd(u: jax.Array) -> tuple[jax.Array, jax.Array]:
            return jax.pure_callback(self.value_and_grad_u, shapes, u)

        def bwd(grad: jax.Array, ct: jax.Array) -> tuple[jax.Array]:
            return (ct * grad,)

        fn.defvjp(fwd, bwd)
        return fn

    def init(self, theta0: Theta) -> Any:
        z = np.clip(self.box.from_theta(theta0), self.EDGE, 1.0 - self.EDGE)
        u = jnp.asarray(np.log(z) - np.log1p(-z))
        return (u, self.opt.init(u))

    def step(self, state: Any, k: int) -> tuple[Any, StepInfo]:
        u, opt_state = state
        value, grad = optax.tree.get(opt_state, "value"), optax.tree.get(opt_state, "grad")
        fresh = not bool(jnp.isfinite(value))  # the first step: no value or gradient from a line search yet
        if fresh:
            value, grad = (jnp.asarray(x) for x in self.value_and_grad_u(u))
        u, opt_state, ls = (self._compiled or self._step)(u, opt_state, value, grad)
        n = (int(ls) + int(fresh)) * self.obj.n
        return (u, opt_state), StepInfo(float(value), float(jnp.linalg.norm(grad)), n, n)

    @staticmethod
    def sigmoid(u: Any) -> np.ndarray:
        u = np.asarray(u, np.float64)
        return 0.5 * (1.0 + np.tanh(0.5 * u))  # = 1 / (1 + exp(-u)), without overflow

    def point(self, state: Any) -> Theta:
        return self.box.host_theta(self.sigmoid(state[0]))


def _batched_losses(method: Method, box: Box) -> Callable[..., Any]:
    """(Z (P, d), data) -> (P,) losses: every candidate on every scenario, one call."""
    obj = method.obj

    def losses(Z: jax.Array, data: Any) -> jax.Array:
        return jax.vmap(lambda z: obj.loss(box.to_theta(z), data))(Z)

    return _cached(method._key("batched", box.dim, tuple(box.lo), tuple(box.width)), lambda: jax.jit(losses))


def _finite(f: np.ndarray) -> np.ndarray:
    """Non-finite losses (NaN through a diverged gradient-free candidate) rank worst."""
    f = np.asarray(f, float).copy()
    bad = ~np.isfinite(f)
    if bad.any():
        worst = np.max(f[~bad]) if (~bad).any() else 1.0
        f[bad] = 10.0 * abs(worst) + 1.0
    return f


def default_population(dim: int) -> int:
    """pycma's default population, 4 + floor(3 ln d); random search uses it too (one compiled batch shape)."""
    return 4 + int(3 * math.log(dim))


@contextlib.contextmanager
def _numpy_global_rng(state: Any) -> Iterator[dict[str, Any]]:
    """Run pycma (which draws from numpy's global RNG) on its own saved stream, restoring the caller's."""
    saved = np.random.get_state()
    if state is not None:
        np.random.set_state(state)
    out: dict[str, Any] = {}
    try:
        yield out
    finally:
        out["state"] = np.random.get_state()
        np.random.set_state(saved)


class Cmaes(Method):
    """pycma CMA-ES in z in [0, 1]^d; one batched (candidates x scenarios) call per generation."""

    name = "cmaes"

    def __init__(self, spec: TuneSpec, objective: Objective, seed: int, box: Box):
        super().__init__(spec, objective, seed)
        o = spec.opts("cmaes")
        self.box = box
        self.population = int(o["population"]) or default_population(box.dim)
        self.sigma0 = float(o["sigma0"])
        self._losses = _batched_losses(self, box)

    def init(self, theta0: Theta) -> Any:
        from fatjax.util.imports import import_serially

        cma = import_serially("cma")  # pycma imports matplotlib.pyplot, maybe beside setup's plotting import
        z0 = np.clip(self.box.from_theta(theta0), 0.0, 1.0)
        seed = self.seed % (2**32 - 1) + 1
        # pycma draws through opts["randn"]: our own RandomState seeded here, so the strategy is a
        # function of the seed and the told values only, and `load` can rebuild it by replay.
        rs = np.random.RandomState(seed)
        opts = {"bounds": [0.0, 1.0], "popsize": self.population, "seed": seed, "randn": rs.randn, "verbose": -9}
        with _numpy_global_rng(None) as rng:
            es = cma.CMAEvolutionStrategy(z0, self.sigma0, opts)
        fitness = np.zeros((0, self.population))  # every generation's told values: the checkpoint replays them
        return {"es": es, "rng": rng["state"], "best_z": z0, "best_f": math.inf, "fitness": fitness}

    def ask(self, state: dict[str, Any]) -> tuple[list[np.ndarray], np.ndarray]:
        """The next generation's candidates, as pycma gives them and as evaluated (inside [0, 1])."""
        with _numpy_global_rng(state["rng"]) as rng:
            X = state["es"].ask()
        state["rng"] = rng["state"]
        return X, np.clip(np.asarray(X, float), 0.0, 1.0)

    def step(self, state: Any, k: int) -> tuple[Any, StepInfo]:
        X, Z = self.ask(state)
        f = _finite(np.asarray(self._losses(jnp.asarray(Z), self.obj.data)))
        self.tell(state, X, f)
        i = int(np.argmin(f))
        if f[i] < state["best_f"]:
            state["best_z"], state["best_f"] = Z[i].copy(), float(f[i])
        return state, StepInfo(state["best_f"], math.nan, len(X) * self.obj.n, 0)

    def point(self, state: Any) -> Theta:
        return self.box.host_theta(state["best_z"])

    def tell(self, state: dict[str, Any], X: list[np.ndarray], f: np.ndarray) -> None:
        """Tell pycma the generation's values (on its own RNG stream) and record them for replay."""
        with _numpy_global_rng(state["rng"]) as rng:
            state["es"].tell(X, f.tolist())
        state["rng"] = rng["state"]
        state["fitness"] = np.concatenate([state["fitness"], np.asarray(f, float)[None, :]])

    def dump(self, state: Any) -> Any:
        """Arrays only: pycma's object is never serialised (pickle could carry code). Its state is a
        function of the seed and the told values, so `load` replays ask/tell from a fresh strategy."""
        return {"best_z": np.asarray(state["best_z"]), "best_f": float(state["best_f"]), "fitness": np.asarray(state["fitness"])}

    def load(self, blob: Any, theta0: Theta) -> Any:
        fitness = np.asarray(blob["fitness"], float)
        if fitness.ndim != 2 or fitness.shape[1] != self.population:
            raise ValueError(f"cmaes checkpoint: fitness of shape {fitness.shape}, expected (generations, {self.population})")
        state = self.init(theta0)
        for f in fitness:  # deterministic: the same seed and values give the same strategy, bit for bit
            X, _ = self.ask(state)
            self.tell(state, X, f)
        state["best_z"], state["best_f"] = np.asarray(blob["best_z"], float), float(blob["best_f"])
        return state


class RandomSearch(Method):
    """`population` candidates uniform in z (log-uniform gains) per iteration; keeps the best."""

    name = "random"

    def __init__(self, spec: TuneSpec, objective: Objective, seed: int, box: Box):
        super().__init__(spec, objective, seed)
        self.box = box
        self.population = int(spec.opts("random")["population"]) or default_population(box.dim)
        self._losses = _batched_losses(self, box)

    def init(self, theta0: Theta) -> Any:
        return {"best_z": np.clip(self.box.from_theta(theta0), 0.0, 1.0), "best_f": math.inf}

    def candidates(self, k: int) -> np.ndarray:
        """Iteration k's candidates: a function of (seed, k) only, so resume needs no RNG state."""
        return np.random.default_rng([self.seed, k]).uniform(0.0, 1.0, (self.population, self.box.dim))

    def step(self, state: Any, k: int) -> tuple[Any, StepInfo]:
        Z = self.candidates(k)
        f = _finite(np.asarray(self._losses(jnp.asarray(Z), self.obj.data)))
        i = int(np.argmin(f))
        if f[i] < state["best_f"]:
            state = {"best_z": Z[i].copy(), "best_f": float(f[i])}
        return state, StepInfo(state["best_f"], math.nan, self.population * self.obj.n, 0)

    def point(self, state: Any) -> Theta:
        return self.box.host_theta(state["best_z"])

    def dump(self, state: Any) -> Any:
        return dict(state)

    def load(self, blob: Any, theta0: Theta) -> Any:
        return dict(blob)


def batched_value_and_grad(obj: Objective, box: Box, mode: str, starts: int) -> Callable[..., tuple[jax.Array, jax.Array]]:
    """(Z (K, d) in [0, 1], data) -> (losses (K,), d loss / dz (K, d)): K points x every scenario in one call.

    K == 1 reuses the shared full_value_and_grad in log-gains (one compile with adam and the cost
    probe) and applies the chain rule d/dz = d/dtheta x width on the host."""
    if starts == 1:
        vg = full_value_and_grad(obj, mode)
        width = box.width

        def one(Z: Any, data: Any) -> tuple[np.ndarray, np.ndarray]:
            with jax.default_device(None):  # as in Lbfgs: the same compiled value_and_grad, whoever calls
                value, g = vg(box.host_theta(np.asarray(Z)[0]), data)
            return np.asarray([value], np.float64), (np.asarray(ravel_pytree(g)[0]) * width)[None, :]

        return one

    def loss_z(z: jax.Array, data: Any) -> jax.Array:
        return obj.loss(box.to_theta(z), data)

    def build() -> Callable[..., Any]:
        return jax.jit(jax.vmap(_value_and_grad(loss_z, mode), in_axes=(0, None)))

    f = _cached(None if obj.key is None else (obj.key, "vg-z", mode, starts, box.dim, tuple(box.lo), tuple(box.width)), build)

    def many(Z: Any, data: Any) -> tuple[np.ndarray, np.ndarray]:
        value, g = f(jnp.asarray(np.asarray(Z, np.float64)), data)
        return np.asarray(value, np.float64), np.asarray(g, np.float64)

    return many


def space_filling(dim: int, count: int, seed: int) -> np.ndarray:
    """`count` points in [0, 1]^dim: a scrambled Sobol' sequence seeded by `seed` (scipy.stats.qmc), so
    the design is a function of (seed, count) only and a resumed run needs no RNG state."""
    if count == 0:
        return np.zeros((0, dim))
    import warnings

    from scipy.stats import qmc

    with warnings.catch_warnings():  # "balance properties need n = 2^m": a prefix of the sequence is what we want
        warnings.simplefilter("ignore", UserWarning)
        return qmc.Sobol(dim, scramble=True, seed=np.random.default_rng([seed, 20])).random(count)


# L-BFGS-B's reverse-communication codes (scipy.optimize._lbfgsb_py.status_messages).
_START, _NEW_X, _FG = 0, 1, 3


class _NumpyStateMethod(Method):
    """A method whose state is a dict of numpy arrays and numbers with the best point so far in
    state["best_z"] (box coordinates): its point, and a dump / load that round-trips it exactly."""

    box: Box
    _losses: Callable[..., Any] | None = None

    def point(self, state: Any) -> Theta:
        return self.box.host_theta(state["best_z"])

    def _cost(self, z: np.ndarray) -> float:
        """The training loss at z, forward only: through the objective's compiled value when it has one,
        else the method's batched call (self._losses) on one point."""
        if self._losses is not None:
            return float(np.asarray(self._losses(jnp.asarray(z[None, :]), self.obj.data))[0])
        return float(self.obj.value(self.box.host_theta(z), self.obj.data))

    def dump(self, state: Any) -> Any:
        return {k: np.array(v, copy=True) for k, v in state.items()}

    def load(self, blob: Any, theta0: Theta) -> Any:
        like = self.init(theta0)
        if set(blob) != set(like):
            raise ValueError(f"{self.name} state: expected keys {sorted(like)}, found {sorted(blob)}")
        return {k: np.asarray(blob[k], dtype=np.asarray(like[k]).dtype).reshape(np.shape(like[k])).copy() for k in like}


class Lbfgsb(_NumpyStateMethod):
    """scipy's L-BFGS-B (the reference implementation, the routine scipy.optimize.minimize(method=
    "L-BFGS-B") runs) in box-normalised z in [0, 1]^d, driven one value-and-gradient at a time
    through its reverse-communication interface `setulb`, so its whole state (iterate, workspace
    with the curvature pairs, line-search state) is a set of numpy arrays: checkpointed and
    resumed exactly, not restarted.

    One iteration of this method is one round of value-and-gradient evaluations: each of the
    `starts` runs advances to its next requested point, and all K points x every training scenario
    are evaluated in one batched call. With `screen` = M > 0, iteration 0 first evaluates the
    config's gains and M space-filling points (forward only, one batched call) and starts the K
    runs from the best K of them; with M = 0 the starts are the config's gains and K - 1 space-
    filling points. The method's answer is the lowest training loss evaluated so far.
    """

    name, gradient = "lbfgsb", True

    def __init__(self, spec: TuneSpec, objective: Objective, seed: int, box: Box, starts: np.ndarray | None = None):
        super().__init__(spec, objective, seed)
        o = spec.opts("lbfgsb")
        self.box = box
        self.m = int(o["memory_size"])
        self.maxls = int(o["max_linesearch_steps"])
        self.factr, self.pgtol = float(o["factr"]), float(o["pgtol"])
        # L-BFGS-B's first trial step has unit length along -g; it runs in y = z / h, so that first step
        # moves h of the box (h = initial_step), not the whole box. Its later steps are quasi-Newton.
        self.h = float(o["initial_step"])
        self.fixed_starts = None if starts is None else np.atleast_2d(np.asarray(starts, np.float64))
        self.K = int(o["starts"]) if starts is None else len(self.fixed_starts)
        self.screen = int(o["screen"]) if starts is None else 0  # explicit starts: no screening
        self._vg = batched_value_and_grad(objective, box, spec.mode, self.K)
        # Screening: through the objective's compiled forward (one point x the training set per call;
        # no compilation of its own) when it has one, else one batched (points x scenarios) call.
        self._losses = _batched_losses(self, box) if self.screen and objective.value is None else None

    # ----------------------------------------------------------------- state (numpy arrays and numbers only)
    def init(self, theta0: Theta) -> Any:
        n, K, m = self.box.dim, self.K, self.m
        z0 = np.clip(self.box.from_theta(theta0), 0.0, 1.0)
        if self.fixed_starts is not None:
            X = self.fixed_starts.copy()
        else:
            X = np.concatenate([z0[None, :], space_filling(n, K - 1, self.seed)]) if not self.screen else np.tile(z0, (K, 1))
        state = {
            "x": X / self.h, "f": np.zeros(K), "g": np.zeros((K, n)),
            "wa": np.zeros((K, 2 * m * n + 5 * n + 11 * m * m + 8 * m)), "iwa": np.zeros((K, 3 * n), np.int32),
            "task": np.zeros((K, 2), np.int32), "ln_task": np.zeros((K, 2), np.int32), "lsave": np.zeros((K, 4), np.int32),
            "isave": np.zeros((K, 44), np.int32), "dsave": np.zeros((K, 29)),
            "nit": np.zeros(K, np.int64), "nfev": np.zeros(K, np.int64),
            "screened": np.asarray(self.screen == 0), "evaluated": np.asarray(False), "skipped": np.asarray(0),
            "best_z": z0.copy(), "best_f": np.asarray(math.inf),
        }
        if self.screen == 0:
            self._begin(state)
        return state

    def _setulb(self, state: dict[str, Any], i: int) -> None:
        """One call of L-BFGS-B's routine on start i (in place on row copies, written back)."""
        # scipy's private reverse-communication routine (the one scipy.optimize.minimize calls in a loop);
        # its signature is scipy's business, so test_lbfgsb_is_scipys_l_bfgs_b_iterate_for_iterate
        # checks, point for point, that driving it here is minimize(method="L-BFGS-B").
        from scipy.optimize import _lbfgsb

        n = self.box.dim
        row = {k: np.ascontiguousarray(state[k][i]).copy() for k in ("x", "g", "wa", "iwa", "task", "ln_task", "lsave", "isave", "dsave")}
        f = np.array(state["f"][i], np.float64)
        lo, hi, nbd = np.zeros(n), np.full(n, 1.0 / self.h), np.full(n, 2, np.int32)  # y = z / h in [0, 1 / h]
        _lbfgsb.setulb(self.m, row["x"], lo, hi, nbd, f, row["g"], self.factr, self.pgtol, row["wa"], row["iwa"],
                       row["task"], row["lsave"], row["isave"], row["dsave"], self.maxls, row["ln_task"])
        for k, v in row.items():
            state[k][i] = v
        state["f"][i] = f

    def _begin(self, state: dict[str, Any]) -> None:
        """From START each run asks for its first point (its start, projected into the box)."""
        for i in range(self.K):
            state["task"][i] = (_START, 0)
            self._setulb(state, i)

    def _advance(self, state: dict[str, Any], i: int) -> None:
        """Hand start i its last evaluation; run L-BFGS-B until it asks for the next point or stops."""
        while True:
            self._setulb(state, i)
            if state["task"][i][0] == _NEW_X:  # an iterate accepted: count it and go on to the next request
                state["nit"][i] += 1
                continue
            return

    def active(self, state: dict[str, Any]) -> np.ndarray:
        """(K,) bool: runs still asking for evaluations (not converged, stopped or in error)."""
        return np.asarray(state["task"])[:, 0] == _FG

    def step(self, state: Any, k: int) -> tuple[Any, StepInfo]:
        state = {key: np.array(v, copy=True) for key, v in state.items()}  # never mutate the caller's state
        rollouts = 0
        if not bool(state["screened"]):
            Z = np.concatenate([state["best_z"][None, :], space_filling(self.box.dim, self.screen, self.seed)])
            f = _finite(self.screen_losses(Z))
            rollouts += len(Z) * self.obj.n
            j = int(np.argmin(f))
            state["best_z"], state["best_f"] = Z[j].copy(), np.asarray(float(f[j]))
            order = np.argsort(f, kind="stable")[: self.K]
            state["x"] = Z[np.resize(order, self.K)] / self.h  # more starts than screened points: repeat the best
            state["screened"] = np.asarray(True)
            self._begin(state)
        elif bool(state["evaluated"]):
            for i in np.flatnonzero(self.active(state)):
                self._advance(state, int(i))
        live = self.active(state)
        if not live.any():
            return state, StepInfo(float(state["best_f"]), math.nan, rollouts, 0, int(state["skipped"]), done=True)
        Zx = state["x"] * self.h
        f, g = self._vg(Zx, self.obj.data)
        g = g * self.h  # d loss / dy
        bad = ~(np.isfinite(f) & np.all(np.isfinite(g), axis=1))
        if bad.any():
            # A non-finite value or gradient (a start that diverged in a way the objective's
            # divergence_loss does not catch): report a loss above everything seen and no slope,
            # so L-BFGS-B's line search backtracks from that point; counted.
            worst = np.max(np.abs(f[~bad])) if (~bad).any() else 1.0
            worst = max(worst, abs(float(state["best_f"])) if math.isfinite(float(state["best_f"])) else 0.0)
            f, g = f.copy(), g.copy()
            f[bad], g[bad] = 10.0 * worst + 1.0, 0.0
            state["skipped"] = np.asarray(int(state["skipped"]) + int((bad & live).sum()))
        state["f"][live], state["g"][live] = f[live], g[live]
        state["nfev"][live] += 1
        state["evaluated"] = np.asarray(True)
        cand = np.where(live & ~bad, f, np.inf)
        i = int(np.argmin(cand))
        if cand[i] < float(state["best_f"]):
            state["best_z"], state["best_f"] = Zx[i].copy(), np.asarray(float(cand[i]))
        gz = state["g"][i] if live[i] else g[0]
        n = self.K * self.obj.n  # every point in the batch was simulated, live or not
        return state, StepInfo(float(state["best_f"]), float(np.linalg.norm(gz)), rollouts + n, n, int(state["skipped"]))

    def screen_losses(self, Z: np.ndarray) -> np.ndarray:
        """(P,) training losses of the points Z (P, d): forward only, by the objective's compiled value
        one point at a time when it has one (the same numbers as the batched call, to rounding)."""
        if self._losses is not None:
            return np.asarray(self._losses(jnp.asarray(Z), self.obj.data), np.float64)
        value = self.obj.value
        return np.asarray([float(value(self.box.host_theta(z), self.obj.data)) for z in Z], np.float64)

    def warmup(self, theta0: Theta) -> None:
        """Compile the batched value-and-gradient (one evaluation) and the screening call."""
        state = self.init(theta0)
        if self._losses is not None:
            jax.block_until_ready(self._losses(jnp.asarray(np.tile(state["best_z"], (self.screen + 1, 1))), self.obj.data))
        if self.K == 1 and self.obj.compile_gradient is not None:  # compiled, not run (a round's time saved)
            self.obj.compile_gradient(self.box.host_theta(state["best_z"]), self.obj.data)
        else:
            self._vg(np.tile(state["best_z"], (self.K, 1)), self.obj.data)


def normal_equations(obj: Objective, box: Box) -> Callable[..., tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(z (d,) in [0, 1], data) -> (cost, g, A): cost = |r|^2 (the training loss), g = J^T r (d,), A = J^T J
    (d, d), with J = dr/dz by forward mode (one tangent per tuned scalar, no tape), reduced to d x d inside
    the compiled call (the residual vector never leaves it)."""
    if obj.residuals is None:
        raise ValueError("gauss_newton: the objective gives no residuals (its loss is not a sum of squares)")

    def normal(z: jax.Array, data: Any) -> tuple[jax.Array, jax.Array, jax.Array]:
        def r_of(zz: jax.Array) -> jax.Array:
            return obj.residuals(box.to_theta(zz), data)

        r = r_of(z)
        jac = jax.jacfwd(r_of)(z)  # (M, d)
        return r @ r, jac.T @ r, jac.T @ jac

    f = _cached(None if obj.key is None else (obj.key, "gn-normal", box.dim, tuple(box.lo), tuple(box.width)), lambda: jax.jit(normal))

    def call(z: Any, data: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cost, g, a = f(jnp.asarray(np.asarray(z, np.float64)), data)
        return np.asarray(cost, np.float64), np.asarray(g, np.float64), np.asarray(a, np.float64)

    return call


def lm_trial(z: np.ndarray, g: np.ndarray, a: np.ndarray, lam: float, max_step: float) -> tuple[np.ndarray, float]:
    """Levenberg-Marquardt's trial point in the box [0, 1]^d and its predicted decrease of |r|^2.

    At z with g = J^T r and A = J^T J: coordinates on a bound whose descent direction (-g) leaves the box
    are held (an active set); the others solve (A + lam diag(A)) dz = -g (Marquardt's scaling; a floor of
    1e-6 x the largest diagonal keeps the system regular); each coordinate's move is clipped to
    max_step, then the point is projected into the box. Predicted
    decrease: |r|^2 - |r + J dz|^2 = -(2 g.dz + dz.A dz) for the projected dz."""
    d = len(z)
    held = ((z <= 0.0) & (g > 0.0)) | ((z >= 1.0) & (g < 0.0))
    free = np.flatnonzero(~held)
    dz = np.zeros(d)
    if len(free):
        af = a[np.ix_(free, free)]
        diag = np.diag(af).copy()
        diag = np.maximum(diag, 1e-6 * max(float(diag.max()), 1e-300))
        try:
            dz[free] = np.linalg.solve(af + lam * np.diag(diag), -g[free])
        except np.linalg.LinAlgError:
            dz[free] = -g[free] / (lam * diag)
        # Each coordinate clipped on its own (measured: scaling the whole step to max_step let the one
        # coordinate with the largest move set every step's length). A clipped step that is no longer a
        # descent step of the model (pred <= 0) is damped further by the caller, not evaluated.
        dz = np.clip(dz, -max_step, max_step)
    z_new = np.clip(z + dz, 0.0, 1.0)
    dz = z_new - z
    return z_new, float(-(2.0 * g @ dz + dz @ a @ dz))


class GaussNewton(_NumpyStateMethod):
    """Levenberg-Marquardt on the objective's residuals (tuning.objective.make_batch_residuals: the tracking
    error at every RK stage weighted by the step's quadrature, the voltage hinge; their squares sum to the
    loss) in box-normalised z = (log g - lo) / (hi - lo), bounds by an active set and projection (lm_trial).

    One iteration of this method is one evaluation: at an accepted point the normal equations (cost,
    J^T r, J^T J; J by forward mode, `d` tangents), else the cost of a trial point (forward only, through
    the objective's compiled value when it has one). A trial that lowers the cost (gain ratio > 0) is
    accepted and the damping falls, otherwise it rises and the next trial is solved from the same normal
    equations (fatjax.util.levenberg: the rules fatjax-identify's fit uses too); a trial the box's
    projection leaves with no predicted decrease is damped further without an evaluation. Stops (done)
    when an accepted step lowers the cost by less than `ftol` of it, when a trial step is shorter than
    XTOL, or when the damping exceeds 1e12. Its state is numpy arrays: checkpointed and resumed exactly.
    """

    name, gradient = "gauss_newton", True

    def __init__(self, spec: TuneSpec, objective: Objective, seed: int, box: Box):
        super().__init__(spec, objective, seed)
        o = spec.opts("gauss_newton")
        self.box = box
        self.lam0, self.max_step, self.ftol = float(o["damping"]), float(o["max_step"]), float(o["ftol"])
        self._normal = normal_equations(objective, box)
        self._losses = _batched_losses(self, box) if objective.value is None else None

    def init(self, theta0: Theta) -> Any:
        d = self.box.dim
        z0 = np.clip(self.box.from_theta(theta0), 0.0, 1.0)
        return {
            "z": z0, "cost": np.asarray(math.inf), "g": np.zeros(d), "a": np.zeros((d, d)),
            "lam": np.asarray(self.lam0), "nu": np.asarray(2.0), "trial": z0.copy(), "pred": np.asarray(0.0),
            "phase": np.asarray(0), "done": np.asarray(False), "accepted": np.asarray(0),
            "best_z": z0.copy(), "best_f": np.asarray(math.inf), "skipped": np.asarray(0),
        }


    XTOL = 1e-12  # a trial step shorter than this (in box units, every coordinate) ends the method

    def _propose(self, st: dict[str, Any]) -> None:
        st["trial"], pred = lm_trial(st["z"], st["g"], st["a"], float(st["lam"]), self.max_step)
        while not pred > 0.0 and float(st["lam"]) <= 1e12:  # the box's projection spoilt descent: damp more, no evaluation
            lam, nu = levenberg.after_reject(float(st["lam"]), float(st["nu"]))
            st["lam"], st["nu"] = np.asarray(lam), np.asarray(nu)
            st["trial"], pred = lm_trial(st["z"], st["g"], st["a"], float(st["lam"]), self.max_step)
        st["pred"] = np.asarray(pred)
        st["phase"] = np.asarray(1)
        if float(np.max(np.abs(st["trial"] - st["z"]))) <= self.XTOL:
            st["done"] = np.asarray(True)  # at a minimum (or a corner of the box) to rounding: no step left

    def step(self, state: Any, k: int) -> tuple[Any, StepInfo]:
        st = {key: np.array(v, copy=True) for key, v in state.items()}
        n = self.obj.n
        if bool(st["done"]):
            return st, StepInfo(float(st["best_f"]), math.nan, 0, 0, int(st["skipped"]), done=True)
        if int(st["phase"]) == 0:  # normal equations at the accepted point
            cost, g, a = self._normal(st["z"], self.obj.data)
            if not (np.isfinite(cost) and np.all(np.isfinite(g)) and np.all(np.isfinite(a))):
                # Only the start can get here (a trial is accepted on a finite cost): nothing to step from.
                st["skipped"] = np.asarray(int(st["skipped"]) + 1)
                st["done"] = np.asarray(True)
                return st, StepInfo(float(st["best_f"]), math.nan, n, n, int(st["skipped"]), done=True)
            st["cost"], st["g"], st["a"] = np.asarray(float(cost)), g, a
            if float(cost) < float(st["best_f"]):
                st["best_z"], st["best_f"] = st["z"].copy(), np.asarray(float(cost))
            self._propose(st)
            return st, StepInfo(float(st["best_f"]), float(2.0 * np.linalg.norm(g)), n, n, int(st["skipped"]), done=bool(st["done"]))
        f = self._cost(st["trial"])  # phase 1: the trial point's cost, forward only
        cost, pred = float(st["cost"]), float(st["pred"])
        rho = levenberg.gain_ratio(cost, f, pred)
        if not math.isfinite(f):
            st["skipped"] = np.asarray(int(st["skipped"]) + 1)
        if levenberg.accepted(rho):
            st["z"] = st["trial"].copy()
            lam, nu = levenberg.after_accept(float(st["lam"]), rho)
            st["lam"], st["nu"], st["phase"] = np.asarray(lam), np.asarray(nu), np.asarray(0)
            st["accepted"] = np.asarray(int(st["accepted"]) + 1)
            if f < float(st["best_f"]):
                st["best_z"], st["best_f"] = st["trial"].copy(), np.asarray(f)
            if cost - f < self.ftol * cost:
                st["done"] = np.asarray(True)
        else:
            lam, nu = levenberg.after_reject(float(st["lam"]), float(st["nu"]))
            st["lam"], st["nu"] = np.asarray(lam), np.asarray(nu)
            if float(st["lam"]) > 1e12:
                st["done"] = np.asarray(True)
            else:
                self._propose(st)
        return st, StepInfo(float(st["best_f"]), math.nan, n, 0, int(st["skipped"]), done=bool(st["done"]))

    def warmup(self, theta0: Theta) -> None:
        """Compile the normal equations and the trial cost (one evaluation each)."""
        st = self.init(theta0)
        self._normal(st["z"], self.obj.data)
        self._cost(st["z"])



def limit_jacobian(obj: Objective, box: Box, mode: str = "auto", peaks: int = 0,
                   gauss_newton: bool = False) -> Callable[..., tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """(z (d,) in [0, 1], data) -> (u, J, A): u = [smooth, c_1 .. c_B, candidate peaks...] (the objective's
    parts; [loss] when it has none) and J = du/dz (1 + B (1 + peaks), d): the objective's parts_jacobian
    (per scenario, by tune.mode; its candidate rows as tuning.train.objective_of built it, `peaks` their
    number, in the cache key) times the box's widths, or else forward mode through parts (one tangent per
    tuned scalar, one pass; no candidates). A (d, d): with gauss_newton, the smooth part's Gauss-Newton
    matrix / 2 in z, from the parts_jacobian's same pass, or (an objective without parts, all of it smooth)
    J^T J of its residuals (normal_equations); else None. gauss_newton with neither: ValueError."""
    if obj.parts_jacobian is not None:
        # mode, peaks, gauss_newton: the parts_jacobian's own (tune.mode, tune.sqp, which the objective's key does not hold)
        pj = _cached(None if obj.key is None else (obj.key, "sqp-parts-jac", mode, peaks, gauss_newton), lambda: jax.jit(obj.parts_jacobian))
        width = box.width

        def fast(z: Any, data: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
            with jax.default_device(None):
                u, jac, *a = pj(box.host_theta(z), data)
            if gauss_newton and not a:
                raise ValueError("sqp: tune.sqp.hessian = \"gauss_newton\" but the objective's parts_jacobian gives no Gauss-Newton matrix")
            a_z = width[:, None] * np.asarray(a[0], np.float64) * width[None, :] if gauss_newton else None
            return np.asarray(u, np.float64), np.asarray(jac, np.float64) * width[None, :], a_z

        return fast

    normal = None
    if gauss_newton:
        if obj.parts is not None or obj.residuals is None:
            raise ValueError("sqp: tune.sqp.hessian = \"gauss_newton\" needs the objective's parts_jacobian with the "
                             "Gauss-Newton matrix, or residuals of a loss without parts")
        normal = normal_equations(obj, box)

    def u_of(z: jax.Array, data: Any) -> jax.Array:
        theta = box.to_theta(z)
        if obj.parts is None:
            return obj.loss(theta, data)[None]
        smooth, c = obj.parts(theta, data)
        return jnp.concatenate([smooth[None], c])

    def both(z: jax.Array, data: Any) -> tuple[jax.Array, jax.Array]:
        u = u_of(z, data)
        return u, u

    f = _cached(None if obj.key is None else (obj.key, "sqp-jac", box.dim, tuple(box.lo), tuple(box.width)),
                lambda: jax.jit(jax.jacfwd(both, has_aux=True)))

    def call(z: Any, data: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        jac, u = f(jnp.asarray(np.asarray(z, np.float64)), data)
        a = normal(z, data)[2] if normal is not None else None
        return np.asarray(u, np.float64), np.asarray(jac, np.float64), a

    return call


def _hinge_np(x: np.ndarray, spec: TuneSpec) -> tuple[np.ndarray, np.ndarray]:
    """tuning.objective.hinge and its slope, in numpy (the sqp model's penalty)."""
    if spec.hinge == "relu":
        return np.maximum(x, 0.0), (x > 0.0).astype(float)
    s = spec.hinge_sharpness
    return np.logaddexp(0.0, s * x) / s, 0.5 * (1.0 + np.tanh(0.5 * s * x))


def _limit_rows(n_u: int, limits: int | None) -> tuple[int, np.ndarray]:
    """(B, rows (B, 1 + K)) of u's layout [smooth, c_1 .. c_B, K candidates of scenario 1, ...]: B = limits
    (None: every row after the first is a c_i), row i the indices of scenario i's c_i and its candidates."""
    b = n_u - 1 if limits is None else limits
    return b, np.concatenate([np.arange(1, 1 + b)[:, None], (1 + b + np.arange(n_u - 1 - b)).reshape(b, -1)], axis=1)


def sqp_model(d: np.ndarray, u: np.ndarray, jac: np.ndarray, h: np.ndarray, weight: float, spec: TuneSpec,
              limits: int | None = None) -> tuple[float, np.ndarray]:
    """The sqp model of the loss at z + d and its gradient in d: u[0] + J[0] d + d H d / 2 (the smooth part,
    H its BFGS matrix) + (weight / B) sum_i hinge(c_i(d))^2 over the B = `limits` scenarios (None: every row
    after the first is a c_i). Rows 1 .. B are the limits c_i, then (tuning.objective.make_batch_parts_jacobian
    with peaks = K) K candidate peaks per scenario, scenario by scenario; c_i(d) is the largest of the
    linearisations of c_i and of its candidates (the peak is the largest sample, so at d = 0 it is c_i: the
    model equals the loss there)."""
    m = float(u[0] + jac[0] @ d + 0.5 * d @ h @ d)
    grad = jac[0] + h @ d
    if len(u) > 1:
        b, rows = _limit_rows(len(u), limits)
        lin = u[1:] + jac[1:] @ d
        pick = np.argmax(lin[rows - 1], axis=1)  # each scenario's largest linearised row
        top = rows[np.arange(b), pick]
        hv, slope = _hinge_np(lin[top - 1], spec)
        scale = weight / b
        m += scale * float(hv @ hv)
        grad = grad + 2.0 * scale * (jac[top].T @ (hv * slope))
    return m, grad


def sqp_penalty_qp(u: np.ndarray, jac: np.ndarray, h: np.ndarray, weight: float, limits: int | None,
                   lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """A step for sqp_model (tune.hinge = "relu") over the box lo <= d <= hi, solved exactly: the model with
    every limit and candidate row k penalised, u[0] + g d + d H d / 2 + (weight / B) sum_k relu(u_k + J_k d)^2,
    is a bounded least-squares problem in (d, t), since relu(x)^2 = min over t >= 0 of (x + t)^2:

        minimise 1/2 |L^T d + L^-1 g|^2 + 1/2 sum_k (s (u_k + J_k d) + t_k)^2,  lo <= d <= hi, t >= 0,

    H = L L^T, s = sqrt(2 weight / B), one call of scipy's BVLS (convex: its minimum is the model's). It
    counts a scenario's rows past the limit one by one where sqp_model takes their largest: the same while
    at most one row of a scenario is past, as near the wall. The model is stiff (the penalty's curvature
    2 weight / B |J_k|^2 ~ 1e2 against the BFGS eigenvalues ~1e-7 .. 1e-3 of the shipped jobs), where a
    descent solve of it (L-BFGS-B) stops after steps of ~1e-9 of the box (docs/tuning.md, "Peaks as
    candidates, and the model solved exactly")."""
    from scipy.linalg import cholesky, solve_triangular
    from scipy.optimize import lsq_linear

    b, _ = _limit_rows(len(u), limits)
    n, m = len(lo), len(u) - 1
    try:
        lower = cholesky(h, lower=True)
    except np.linalg.LinAlgError:  # H lost positive definiteness to rounding: no exact step (the descent solve's stands)
        return np.zeros_like(lo)
    s = math.sqrt(2.0 * weight / b)
    a = np.block([[lower.T, np.zeros((n, m))], [s * jac[1:], np.eye(m)]])
    r = np.concatenate([-solve_triangular(lower, jac[0], lower=True), -s * u[1:]])
    x = lsq_linear(a, r, bounds=(np.concatenate([lo, np.zeros(m)]), np.concatenate([hi, np.full(m, np.inf)])), method="bvls").x
    return np.clip(x[:n], lo, hi)


def sqp_loss(u: np.ndarray, weight: float, spec: TuneSpec, limits: int | None = None) -> float:
    """The loss from the parts u = [smooth, c_1 .. c_B, candidates...] (B = limits; None: every row after
    the first is a c_i): what the model equals at d = 0."""
    if len(u) == 1:
        return float(u[0])
    n, _ = _limit_rows(len(u), limits)
    hv, _ = _hinge_np(u[1:1 + n], spec)
    return float(u[0] + weight / n * (hv @ hv))


def damped_bfgs(h: np.ndarray, s: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Powell's damped BFGS update of the Hessian model h by the step s and gradient change y: stays
    positive definite whatever the curvature s.y (Nocedal & Wright, Procedure 18.2)."""
    hs = h @ s
    shs = float(s @ hs)
    if not shs > 0.0:
        return h
    sy = float(s @ y)
    theta = 1.0 if sy >= 0.2 * shs else 0.8 * shs / (shs - sy)
    r = theta * y + (1.0 - theta) * hs
    return h - np.outer(hs, hs) / shs + np.outer(r, r) / float(s @ r)


class Sqp(_NumpyStateMethod):
    """Trust-region SQP on the objective's parts (tuning.objective.make_batch_parts): the smooth part
    (mean mse_task, + weight_current x mse_current) modelled by a damped BFGS matrix (hessian =
    "gauss_newton": by 2 A, its Gauss-Newton matrix from the Jacobian's own pass, at every accepted point), each training
    scenario's voltage limit c_i = effort_i / limit_i - 1 by its linearisation inside the penalty
    (weight_effort / B) sum hinge(c_i)^2, so that the model sees the limit's wall where L-BFGS-B's
    curvature pairs do not. The model is minimised over the box [0, 1]^d intersected with an
    infinity-norm trust region (scipy's L-BFGS-B on the d-dimensional model: a pure function of the
    state), the trial's loss is evaluated forward only and the trial taken when it lowers the loss, and
    only then u and du/dz there (limit_jacobian); the radius follows the ratio of actual to predicted
    decrease.

    With `explore` = N > 0 the first N iterations are CMA-ES generations (the `cmaes` method with its
    [tune.cmaes] options) and SQP starts from their best point, at radius `radius`.

    One iteration = one CMA-ES generation, the start's Jacobian, or one trial (a forward evaluation, and
    the Jacobian when the trial is taken). The state is numpy arrays (and
    CMA-ES's told values, replayed on load): checkpointed and resumed exactly.
    """

    name, gradient = "sqp", True
    ACCEPT = 1e-4  # accept a trial whose actual decrease is at least this fraction of the predicted one
    MIN_RADIUS = 1e-10  # the trust region shrank to rounding: stop

    def __init__(self, spec: TuneSpec, objective: Objective, seed: int, box: Box):
        super().__init__(spec, objective, seed)
        o = spec.opts("sqp")
        self.box = box
        self.explore, self.radius0 = int(o["explore"]), float(o["radius"])
        self.weight = float(spec.weight_effort)
        self.cma = Cmaes(spec, objective, seed, box) if self.explore else None
        self.peaks = spec.sqp_peaks()  # the candidate rows tuning.train.objective_of gave the parts_jacobian
        self.exact, self.correct = bool(o["exact_model"]), bool(o["correct"])
        from tuning.objective import pick_mode

        reverse = pick_mode(spec.mode, {"x": np.zeros(box.dim)}) == "reverse"
        self.gauss_newton = spec.sqp_gauss_newton()
        # The Gauss-Newton matrix comes from the Jacobian's own pass, then forward mode (d tangents), which
        # took 3.4 value-and-gradients in a race (out/race_p90_s12b, race.csv: the start's Jacobian 0.64 s
        # against the probe's 0.191 s): charged as the reverse-mode Jacobian's 2 + peaks, not under-counted.
        self.jacobian_gradients = self.JACOBIAN_GRADIENTS + (self.peaks if reverse or self.gauss_newton else 0)
        self._jac = limit_jacobian(objective, box, spec.mode, self.peaks, self.gauss_newton)
        self._losses = _batched_losses(self, box) if objective.value is None else None

    def init(self, theta0: Theta) -> Any:
        d = self.box.dim
        z0 = np.clip(self.box.from_theta(theta0), 0.0, 1.0)
        return {
            "phase": np.asarray(0 if self.explore else 1), "cma": self.cma.init(theta0) if self.cma else None,
            "z": z0, "f": np.asarray(math.inf), "u": np.zeros(0), "jac": np.zeros((0, d)), "h": np.eye(d),
            "radius": np.asarray(self.radius0), "scaled": np.asarray(False), "best_z": z0.copy(), "best_f": np.asarray(math.inf),
            "skipped": np.asarray(0), "done": np.asarray(False),
        }

    # A Jacobian of the two parts of each scenario counts as two scenario-gradients (reverse mode: two
    # cotangents pulled back; docs/probes/sqp_jacobian.py measured it at 2.3x a value-and-gradient), and in
    # reverse mode each candidate peak's row as one more (one more cotangent; not measured apart: the
    # charge is the count of cotangents), so the race's rollout-equivalents charge it at 2 (+ peaks)
    # times the measured gradient cost. Forward mode's tangents do not grow with the rows (but the Gauss-Newton
    # pass, forward mode, is charged as the reverse Jacobian: __init__).
    JACOBIAN_GRADIENTS = 2  # self.jacobian_gradients: this, + peaks in reverse mode or with the Gauss-Newton matrix

    def _info(self, st: dict[str, Any], forward: int, jacobians: int) -> StepInfo:
        """StepInfo after `forward` forward evaluations and `jacobians` Jacobians of the training set;
        grad_norm: the loss's gradient at the current point (the model's at d = 0)."""
        n, g = self.obj.n, self.jacobian_gradients
        gnorm = math.nan
        if len(st["u"]):
            gnorm = float(np.linalg.norm(sqp_model(np.zeros(self.box.dim), st["u"], st["jac"], st["h"], self.weight, self.spec, self.obj.n)[1]))
        return StepInfo(float(st["best_f"]), gnorm, n * (forward + g * jacobians), n * g * jacobians, int(st["skipped"]),
                        done=bool(st["done"]))

    def step(self, state: Any, k: int) -> tuple[Any, StepInfo]:
        st = {key: (v if key == "cma" else np.array(v, copy=True)) for key, v in state.items()}
        if bool(st["done"]):
            return st, StepInfo(float(st["best_f"]), math.nan, 0, 0, int(st["skipped"]), done=True)
        if int(st["phase"]) == 0:  # CMA-ES explores
            st["cma"], info = self.cma.step(st["cma"], k)
            if float(st["cma"]["best_f"]) < float(st["best_f"]):
                st["best_z"], st["best_f"] = np.asarray(st["cma"]["best_z"], float).copy(), np.asarray(float(st["cma"]["best_f"]))
            if len(st["cma"]["fitness"]) >= self.explore:
                st["z"], st["phase"] = st["best_z"].copy(), np.asarray(1)
            return st, info
        if int(st["phase"]) == 1:  # the model's first point: the start
            u, jac, a = self._jac(st["z"], self.obj.data)
            f = sqp_loss(u, self.weight, self.spec, self.obj.n)
            if not self._finite(f, jac, a):
                st["skipped"], st["done"] = np.asarray(int(st["skipped"]) + 1), np.asarray(True)
                return st, self._info(st, 0, 1)
            g = jac[0]
            st["u"], st["jac"], st["f"], st["phase"] = u, jac, np.asarray(f), np.asarray(2)
            if self.gauss_newton:
                st["h"] = self.gauss_newton_matrix(a)
            else:
                # The first model step, unconstrained, has the length of the trust region.
                st["h"] = np.eye(self.box.dim) * max(float(np.linalg.norm(g)), 1e-300) / float(st["radius"])
            if f < float(st["best_f"]):
                st["best_z"], st["best_f"] = st["z"].copy(), np.asarray(f)
            return st, self._info(st, 0, 1)
        st, forward, jacobians = self._trial(st)
        return st, self._info(st, forward, jacobians)

    def model_step(self, st: dict[str, Any], u: np.ndarray | None = None) -> np.ndarray:
        """The step d minimising the model over box and trust region (infinity norm, radius r).

        Solved by scipy's L-BFGS-B on the model; if that finds no descent (its line search failed at
        small radii on the standard controller), again in x = d / r in [-1, 1]^d (within the box) with the
        model's change divided by r |grad|, so both are of order one; if that finds none either, the
        projected steepest-descent step, halved until the model decreases."""
        from scipy.optimize import minimize

        z, r = st["z"], float(st["radius"])
        args = (st["u"] if u is None else u, st["jac"], st["h"], self.weight, self.spec, self.obj.n)
        m0, g0 = sqp_model(np.zeros_like(z), *args)
        lo, hi = (np.maximum(0.0, z - r) - z) / r, (np.minimum(1.0, z + r) - z) / r
        scale = max(r * float(np.linalg.norm(g0)), 1e-300)

        def scaled(x: np.ndarray) -> tuple[float, np.ndarray]:
            m, g = sqp_model(r * x, *args)
            return (m - m0) / scale, g * (r / scale)

        # First the model as it is (the solve behind the races in docs/tuning.md); its line search can fail
        # at small radii and return no step, then the scaled model.
        res = minimize(sqp_model, np.zeros_like(z), args=args, jac=True, method="L-BFGS-B", bounds=list(zip(r * lo, r * hi, strict=True)),
                       options={"ftol": 1e-15, "gtol": 1e-14, "maxiter": 500})
        x = np.clip(res.x / r, lo, hi)
        if self.exact and self.spec.hinge == "relu":
            # The penalty model solved exactly (sqp_penalty_qp): kept when it is lower than the descent solve's.
            xq = np.clip(sqp_penalty_qp(args[0], args[1], args[2], self.weight, self.obj.n, r * lo, r * hi) / r, lo, hi)
            if scaled(xq)[0] < scaled(x)[0]:
                x = xq
        if scaled(x)[0] < 0.0:
            return r * x
        res = minimize(scaled, np.zeros_like(z), jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi, strict=True)),
                       options={"ftol": 1e-13, "gtol": 1e-10, "maxiter": 500})
        x = np.clip(res.x, lo, hi)
        if scaled(x)[0] < 0.0:
            return r * x
        x = np.clip(-g0 / max(float(np.max(np.abs(g0))), 1e-300), lo, hi)  # projected steepest descent, unit length
        for _ in range(40):
            if scaled(x)[0] < 0.0:
                return r * x
            x = 0.5 * x
        return np.zeros_like(z)

    def _trial(self, st: dict[str, Any]) -> tuple[dict[str, Any], int, int]:
        """One trial: the model's step, its loss forward only, and the Jacobian there only if the loss
        accepts it (a rejected trial costs a forward rollout, not a Jacobian; two with `correct` when the
        corrected step is tried). Returns (state, forward evaluations, Jacobians): (0, 0) when the model had
        no descent (the region shrank, nothing ran)."""
        z, r, f = st["z"], float(st["radius"]), float(st["f"])
        d = self.model_step(st)
        pred = f - sqp_model(d, st["u"], st["jac"], st["h"], self.weight, self.spec, self.obj.n)[0]
        if not pred > 0.0 or float(np.max(np.abs(d))) <= 1e-14:
            # No descent of the model inside box and trust region: shrink the region, no evaluation; a
            # region shrunk to rounding means a stationary point of the model (the method stops).
            st["radius"] = np.asarray(0.25 * r)
            st["done"] = np.asarray(0.25 * r < self.MIN_RADIUS)
            return st, 0, 0
        zt = z + d
        ft, ct = self._cost_limits(zt)
        rho = (f - ft) / pred if math.isfinite(ft) else -1.0
        taken = rho > self.ACCEPT
        forward, jacobians = 1, 0
        if not taken and self.correct and ct is not None and math.isfinite(ft):
            # Second-order correction (Nocedal & Wright 18.3): the limits' curvature, which their
            # linearisation misses, measured at the trial by its own forward call; the model solved again
            # with each c_i raised by what it under-predicted there, and that step tried once, judged
            # against the first step's predicted decrease.
            u, jac = st["u"], st["jac"]
            b, rows = _limit_rows(len(u), self.obj.n)
            predicted = (u[rows] + jac[rows] @ d).max(axis=1)  # the model's c_i at the trial: its largest row
            short = np.maximum(ct - predicted, 0.0)
            if self.spec.hinge == "relu":
                short = np.where(ct > 0.0, short, 0.0)  # below the limit relu is flat: nothing to correct
            if float(np.max(short)) > 0.0:
                u2 = u.copy()
                u2[1:1 + b] += short
                d2 = self.model_step(st, u2)
                if float(np.max(np.abs(d2 - d))) > 1e-14 and float(np.max(np.abs(d2))) > 1e-14:
                    f2, _ = self._cost_limits(z + d2)
                    forward += 1
                    rho2 = (f - f2) / pred if math.isfinite(f2) else -1.0
                    if rho2 > self.ACCEPT:
                        d, zt, ft, rho, taken = d2, z + d2, f2, rho2, True
        if taken:
            u, jac, a = self._jac(zt, self.obj.data)
            jacobians = 1
            if not self._finite(sqp_loss(u, self.weight, self.spec, self.obj.n), jac, a):
                taken, rho = False, -1.0
        if rho == -1.0:
            st["skipped"] = np.asarray(int(st["skipped"]) + 1)
        step = float(np.max(np.abs(d)))
        if rho < 0.25:
            r = 0.25 * step
        elif rho > 0.75 and step >= 0.9 * r:
            r = min(2.0 * r, 1.0)
        st["radius"] = np.asarray(r)
        if taken:
            if self.gauss_newton:
                st["h"] = self.gauss_newton_matrix(a)
            else:
                y = jac[0] - st["jac"][0]
                if not bool(st["scaled"]) and float(d @ y) > 0.0:
                    # The first pair rescales the initial matrix to the curvature it measured (Shanno and Phua;
                    # Nocedal & Wright eq. 6.20): the start's |g| / radius is a guess of the step, not of curvature.
                    st["h"], st["scaled"] = np.eye(len(d)) * (float(y @ y) / float(d @ y)), np.asarray(True)
                st["h"] = damped_bfgs(st["h"], d, y)
            ft = sqp_loss(u, self.weight, self.spec, self.obj.n)  # the model's constant: the loss from its own parts
            st["z"], st["u"], st["jac"], st["f"] = zt, u, jac, np.asarray(ft)
            if ft < float(st["best_f"]):
                st["best_z"], st["best_f"] = zt.copy(), np.asarray(ft)
        if r < self.MIN_RADIUS:
            st["done"] = np.asarray(True)
        return st, forward, jacobians

    @staticmethod
    def _finite(f: float, jac: np.ndarray, a: np.ndarray | None) -> bool:
        """A model point the method can use: a finite loss, Jacobian and (with hessian = "gauss_newton") matrix."""
        return math.isfinite(f) and bool(np.all(np.isfinite(jac))) and (a is None or bool(np.all(np.isfinite(a))))

    RIDGE = 1e-12  # x the mean diagonal, added to the Gauss-Newton matrix: positive definite for the exact solve's Cholesky

    def gauss_newton_matrix(self, a: np.ndarray) -> np.ndarray:
        """The model's matrix from A = R^T R of the smooth part's residuals (limit_jacobian): 2 A, its
        Gauss-Newton Hessian in z, with a ridge of RIDGE x its mean diagonal (the model's gradient stays the
        Jacobian's exact row)."""
        h = 2.0 * a
        return h + self.RIDGE * max(float(np.trace(h)) / len(h), 1e-300) * np.eye(len(h))

    def _cost_limits(self, z: np.ndarray) -> tuple[float, np.ndarray | None]:
        """The training loss at z, forward only, and each scenario's limit c_i when the objective gives
        them from the same call (Objective.value_limits), else None."""
        if self.obj.value_limits is None:
            return self._cost(z), None
        f, c = self.obj.value_limits(self.box.host_theta(z), self.obj.data)
        return float(f), np.asarray(c, np.float64)

    def dump(self, state: Any) -> Any:
        blob = {k: np.array(v, copy=True) for k, v in state.items() if k != "cma"}
        blob["cma"] = self.cma.dump(state["cma"]) if self.cma else None
        return blob

    def load(self, blob: Any, theta0: Theta) -> Any:
        like = self.init(theta0)
        if set(blob) != set(like):
            raise ValueError(f"sqp state: expected keys {sorted(like)}, found {sorted(blob)}")
        st = {}
        for k in like:
            if k != "cma":  # u and jac grow from empty at the first evaluation: only scalars are reshaped
                v = np.asarray(blob[k], dtype=np.asarray(like[k]).dtype)
                st[k] = (v.reshape(()) if np.ndim(like[k]) == 0 else v).copy()
        st["cma"] = self.cma.load(blob["cma"], theta0) if self.cma else None
        return st

    def warmup(self, theta0: Theta) -> None:
        """Compile CMA-ES's batched generation (when it explores), the Jacobian and the forward trial."""
        if self.cma:
            self.cma.warmup(theta0)
        z0 = np.clip(self.box.from_theta(theta0), 0.0, 1.0)
        self._jac(z0, self.obj.data)
        self._cost(z0)


def takes_full_gradient(name: str, spec: TuneSpec) -> bool:
    """Whether method `name`'s steps take the full training set's value-and-gradient (full_value_and_grad):
    lbfgs, lbfgsb with one start, adam when its minibatch is the whole set (tuning.train.setup compiles it
    first when the objective has its own: Objective.compile_gradient)."""
    if name == "adam":
        return spec.batch >= spec.train_samples
    return name == "lbfgs" or (name == "lbfgsb" and spec.opts("lbfgsb")["starts"] == 1)


def make_method(name: str, spec: TuneSpec, objective: Objective, theta_like: Theta, seed: int | None = None) -> Method:
    seed = spec.seed if seed is None else seed
    if name == "adam":
        return Adam(spec, objective, seed)
    box = Box(dict(spec.bounds), theta_like)
    cls = {"lbfgs": Lbfgs, "lbfgsb": Lbfgsb, "gauss_newton": GaussNewton, "sqp": Sqp, "cmaes": Cmaes, "random": RandomSearch}[name]
    return cls(spec, objective, seed, box)

