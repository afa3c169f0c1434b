"""Helpers for the fast formulation's scalar code (fatjax.sim.fast), each shaped by how XLA:CPU
compiles a loop body: vectors of at most 8 (a concatenate of more operands is not fused), 0-d
entries, an optimization barrier between the law and the plant, a flag computed once."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jax import Array

from fatjax.util.lanes import Lanes


def combine(terms: list[tuple[float, Array]]) -> Array | None:
    """sum of coef * x over the terms with coef != 0, left to right; None if there are none."""
    acc = None
    for coef, x in terms:
        if coef == 0.0 or x is None:
            continue
        term = x if coef == 1.0 else coef * x
        acc = term if acc is None else acc + term
    return acc


def chunks(entries: list[Array], size: int = 8) -> tuple[Array, ...]:
    """0-d arrays stacked into vectors of at most `size` (XLA:CPU leaves a concatenate of more
    than 8 operands unfused, each operand a kernel of its own, and flattens nested ones)."""
    return tuple(jnp.stack(entries[i : i + size]) for i in range(0, len(entries), size))


def scalars(tree: Any) -> list[Array]:
    """The 0-d entries of every leaf of `tree` (Lanes count as their lanes), in ravel_pytree order."""
    out: list[Array] = []
    for leaf in jax.tree_util.tree_leaves(tree):
        leaf = jnp.ravel(leaf)
        out.extend(leaf[i] for i in range(leaf.shape[0]))
    return out


def barrier(tree: Any) -> Any:
    """The tree's values through one optimization barrier, in stacks of at most 8."""
    leaves, treedef = jax.tree_util.tree_flatten(tree, is_leaf=lambda a: isinstance(a, Lanes))
    entries = scalars(leaves)
    stacked = jax.lax.optimization_barrier(chunks(entries))
    flat = scalars(stacked)
    out, i = [], 0
    for leaf in leaves:
        size = len(scalars(leaf))
        part = flat[i : i + size]
        i += size
        out.append(Lanes(part) if isinstance(leaf, Lanes) else jnp.stack(part).reshape(jnp.shape(leaf)) if jnp.ndim(leaf) else part[0])
    return jax.tree_util.tree_unflatten(treedef, out)


def once(flag: Array, dtype: Any) -> Array:
    """`flag` (one bool per scenario), routed through a reduction so that it is computed once.

    XLA's fusion duplicates cheap elementwise producers into each consumer, element by
    element; it does not duplicate a reduction. Under vmap the step's final selects
    (every state entry and weight: where(keep, old, new)) otherwise recomputed the whole
    finiteness test per entry, a quarter of a B = 1024 step (measured with perf);
    with one scenario it costs nothing.
    """
    return jnp.max(jnp.stack([flag.astype(dtype), jnp.zeros((), dtype)])) > 0.5


def _multiply_sum(w: Array, z: Array) -> Array:
    return jnp.sum(w[:, None, :] * z[None, :, :], axis=-1)


@jax.custom_batching.custom_vmap
def _project_dispatch(w: Array, z: Array) -> Array:
    return _multiply_sum(w, z)


# einsum specs by which of (w, z) carry the batch axis (a vmap rule is called only when one does)
_BATCHED_SPECS = {(True, False): "brk,mk->brm", (False, True): "rk,bmk->brm"}


def _sum_over_k(w: Array, z: Array) -> Array:
    """(B, rows, m) from w (B, rows, K) and z (B, m, K), as K multiply-adds of (B, rows, m) slices."""
    acc = w[:, :, 0, None] * z[:, None, :, 0]
    for k in range(1, w.shape[-1]):
        acc = acc + w[:, :, k, None] * z[:, None, :, k]
    return acc


@_project_dispatch.def_vmap
def _project_batched(axis_size: int, in_batched: list[bool], w: Array, z: Array) -> tuple[Array, bool]:
    if all(in_batched):
        # z batched too (a batch whose basis period or trajectory is per scenario): a dot per scenario of
        # these small sizes is a batched matrix product, which XLA:CPU hands to YNNPACK and runs slower than
        # K multiply-adds fused into one loop (a B = 1024 step of the bench's case with every leaf batched:
        # 0.60-0.67 us against 0.70-0.76 us in five alternated rounds,
        # `python docs/probes/batch_shared_leaves.py 5 1024 stacked,stacked-einsum`)
        return _sum_over_k(w, z), True
    return jnp.einsum(_BATCHED_SPECS[tuple(in_batched)], w, z, precision=jax.lax.Precision.HIGHEST), True


@jax.custom_jvp
def project(w: Array, z: Array) -> Array:
    """w z^T, (rows, m) from w (rows, K) and z (m, K): the weights' products with the regressor.

    One scenario: a multiply-and-sum, which XLA:CPU fuses with its neighbours (a dot of these small
    sizes is a kernel of its own, and was slower). Under jax.vmap (custom_vmap), when only one of w and
    z is batched: one dot over the whole batch, a single matrix product when z is shared (time-only),
    which XLA:CPU runs faster than the multiply-and-sum it hands to its YNNPACK library with z broadcast
    to the batch (`python docs/probes/batch_variants.py 3 base,dot`; docs/performance.md); when both
    are (a batched basis period or trajectory): K multiply-adds, fused into one loop (_project_batched).
    They round differently in the last bits. Derivatives (custom_jvp): the bilinear identity, as
    multiply-and-sums."""
    return _project_dispatch(w, z)


@project.defjvp
def _project_jvp(primals: tuple[Array, Array], tangents: tuple[Array, Array]) -> tuple[Array, Array]:
    (w, z), (dw, dz) = primals, tangents
    dout = _multiply_sum(dw, z) + _multiply_sum(w, dz)
    return project(w, z), dout


def all_finite(arrays: list[Array]) -> Array:
    """True (0-d) when every entry of every array is finite.

    Tested as the sum of x * 0 over the entries, which is 0 when all are finite and NaN otherwise
    (inf * 0 and nan * 0 are NaN; XLA does not fold a float x * 0). Under vmap this is one
    multiply-add over each (B, size) array and a reduction, where a chain of isfinite-and on each
    0-d entry read every entry of the batch-major chunks with a stride: the guard's reduction was
    the dearest kernel of a B = 1024 step (`python docs/probes/batch_variants.py 3 base,and-finite`,
    docs/performance.md, "The divergence guard's finiteness test").
    """
    probe = None
    for a in arrays:
        s = jnp.sum(a * jnp.zeros((), a.dtype))
        probe = s if probe is None else probe + s
    return jnp.isfinite(probe)
