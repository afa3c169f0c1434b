"""The differentiable closed-loop rollout: plant + controller + metrics, RK4 in one lax.scan.

    result = rollout(params, static)

`params` (a Params pytree, every leaf an array) carries everything gradients or vmap
may reach; `static` (a frozen, hashable Static) carries the structure. `rollout` is
the single jit boundary; vmap it at the outermost level for batches:

    batched = jax.vmap(lambda p: rollout(p, static))

This module is the dispatch: values from the fast formulation (fatjax.sim.fast) where the
controller has a LinearForm and the integrator a tableau, derivatives (a custom_jvp) and every
other case from the straightforward one (fatjax.sim.reference); `rollout_direct` is the same dispatch with
the fast formulation's own derivatives, for forward mode. The types are fatjax.sim.types,
the closed loop both formulations share fatjax.sim.loop; they are re-exported here.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
from jax import Array
from jax.custom_derivatives import SymbolicZero

from fatjax.controllers import spec as controller_spec
from fatjax.sim.fast import rollout_fast as _rollout_fast
from fatjax.sim.integrator import INTEGRATORS, TABLEAUS
from fatjax.sim.loop import closed_loop as closed_loop
from fatjax.sim.loop import controller_of as controller_of
from fatjax.sim.loop import current_decay as current_decay
from fatjax.sim.loop import reference_at as reference_at
from fatjax.sim.loop import reference_signals as reference_signals
from fatjax.sim.reference import rollout_straightforward as _rollout_reference
from fatjax.sim.types import Params as Params
from fatjax.sim.types import RolloutResult as RolloutResult
from fatjax.sim.types import Sample as Sample
from fatjax.sim.types import Static as Static
from fatjax.util.schema import ConfigError


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _rollout_fast_primal(params: Params, static: Static) -> RolloutResult:
    return _rollout_fast(params, static)


def _rollout_fast_jvp(static: Static, primals: tuple[Params], tangents: tuple[Params]) -> tuple[RolloutResult, RolloutResult]:
    # Derivatives (jvp, jacfwd, and grad / vjp through the linearised jvp) come from the
    # straightforward formulation: its checkpointed scan differentiates into far fewer,
    # larger kernels than the scalar code of the fast path (measured by fatjax.studies.bench).
    # Only the leaves with a nonzero tangent are differentiated: instantiating the symbolic
    # zeros of the other leaves (custom_jvp's default) made jax.grad w.r.t. one gain 1.4x
    # slower than differentiating the reference formulation directly.
    (params,), (tangent,) = primals, tangents
    leaves, treedef = jax.tree_util.tree_flatten(params)
    t_leaves = jax.tree_util.tree_leaves(tangent, is_leaf=lambda x: isinstance(x, SymbolicZero))
    live = [i for i, t in enumerate(t_leaves) if not isinstance(t, SymbolicZero)]

    def of_live(*xs: Array) -> RolloutResult:
        full = list(leaves)
        for i, x in zip(live, xs, strict=True):
            full[i] = x
        return _rollout_reference(jax.tree_util.tree_unflatten(treedef, full), static)

    primal_out, tangent_out = jax.jvp(of_live, tuple(leaves[i] for i in live), tuple(t_leaves[i] for i in live))
    # Integer / boolean outputs (the divergence flag) take float0 tangents.
    return primal_out, tangent_out


_rollout_fast_primal.defjvp(_rollout_fast_jvp, symbolic_zeros=True)


def check_pair(params: Params, static: Static) -> None:
    """ConfigError (one line) unless params and static come from one build: the types, the controller
    the gains are for, the number of links, and JAX's float width against the one they were built in.
    At trace time, on static information only: nothing is computed."""
    if not isinstance(static, Static):
        raise ConfigError(f"rollout: static must be the Static of fatjax.build(config), got {type(static).__name__}")
    if not isinstance(params, Params):
        raise ConfigError(f"rollout: params must be the Params of fatjax.build(config), got {type(params).__name__}")
    want = controller_spec(static.controller).gains
    if type(params.controller.gains) is not want:
        raise ConfigError(f"rollout: params hold {type(params.controller.gains).__name__} but static is for the {static.controller!r} "
                          "controller; build both from one config")
    n = jax.numpy.shape(params.plant.arm.link_lengths)[-1:]
    if n != (static.n_links,):
        raise ConfigError(f"rollout: params are for a {n[0] if n else '?'}-link arm, static for a {static.n_links}-link one; build both from one config")
    if static.precision is not None and (static.precision == "float64") != bool(jax.config.jax_enable_x64):
        now = "float64" if jax.config.jax_enable_x64 else "float32"
        raise ConfigError(f"simulation.precision: these Params were built in {static.precision}, but JAX now runs {now} (a later "
                          "fatjax.build of the other precision, or jax.enable_x64, switched it); build them again, or set jax_enable_x64 back")


def _dispatch(params: Params, static: Static, fast: Callable[[Params, Static], RolloutResult]) -> RolloutResult:
    """`fast` where the controller has a LinearForm and the integrator a tableau, else the straightforward
    formulation. Whatever static.stages: the stage layout is the straightforward formulation's (every
    derivative of `rollout`); the values stay the fast formulation's, which for the standard controller are
    about twice as fast as the rolled straightforward ones (docs/performance.md, "Rolled stages")."""
    check_pair(params, static)
    if static.integrator not in INTEGRATORS:
        raise ValueError(f"simulation.integrator: unknown {static.integrator!r}; expected one of {tuple(INTEGRATORS)}")
    if static.integrator in TABLEAUS and controller_spec(static.controller).linear_form is not None:
        return fast(params, static)
    return _rollout_reference(params, static)


def _rollout(params: Params, static: Static) -> RolloutResult:
    return _dispatch(params, static, _rollout_fast_primal)


rollout = jax.jit(_rollout, static_argnames="static")
rollout.__doc__ = """Simulate one scenario: `rollout(params: Params, static: Static) -> RolloutResult`.

Pure and differentiable in every leaf of `params` (reverse mode checkpoints each
step, so memory is one flat state per step). Divergence never raises: the state
freezes at the last finite value, `metrics.diverged` is True and
`metrics.divergence_time` gives the time (s); other metrics stay finite.

Values come from the fast formulation (_rollout_fast); derivatives (jax.grad, jvp,
jacfwd) from the straightforward one (rollout_reference), which agrees with it to
rounding (a test checks 1e-12) and differentiates more cheaply. Under differentiation
the values returned alongside the derivatives (jax.value_and_grad, jax.jvp) are the
straightforward formulation's too, so they can differ from a plain call in the last
bits.
"""


def _rollout_direct(params: Params, static: Static) -> RolloutResult:
    return _dispatch(params, static, _rollout_fast)


rollout_direct = jax.jit(_rollout_direct, static_argnames="static")
rollout_direct.__doc__ = """`rollout` whose derivatives come from differentiating the fast formulation itself, for forward
mode: `rollout_direct(params: Params, static: Static) -> RolloutResult`, the same values as `rollout`.

Forward mode (jax.jvp, jax.jacfwd) through the fast formulation's scalar code is cheaper than through
the straightforward one for a few tangents: `python docs/probes/forward_mode.py` printed the gradient
with respect to one gain at 2.7x a forward pass this way, against 3.7x through `rollout`
(docs/performance.md, "Forward-mode sensitivities"). For reverse mode (jax.grad) use `rollout`: the
straightforward formulation's checkpointed scan compiles much faster backwards (docs/tuning.md).
Where the fast formulation does not apply (a controller without a LinearForm, such as the nominal
one, or an integrator without a tableau) both are the straightforward formulation. Under
differentiation `rollout` returns the straightforward formulation's values alongside the derivatives,
this one the fast formulation's: they agree to rounding.
"""

def _rollout_reference_checked(params: Params, static: Static) -> RolloutResult:
    check_pair(params, static)
    return _rollout_reference(params, static)


rollout_reference = jax.jit(_rollout_reference_checked, static_argnames="static")
rollout_reference.__doc__ = """`rollout` by the straightforward formulation (flat state, generic integrator, the
controller's step): slower; equal to `rollout` up to rounding (a test checks 1e-12)."""
