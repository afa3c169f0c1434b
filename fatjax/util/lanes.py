"""Small vectors held as tuples of 0-d arrays, so that XLA:CPU compiles scalar code.

Why: XLA:CPU makes a separate kernel of every small-vector intermediate that has more
than one user (a (2,) array built by jnp.stack and then used twice, say), while 0-d
intermediates are duplicated into their users and fuse. The RK4 stages of the fast
rollout are a few hundred flops on (n,) vectors, so per-kernel overhead, not
arithmetic, set their cost: in Lanes form a stage compiles to a couple of kernels
instead of about thirty (see fatjax.studies.bench).

A `Lanes` supports elementwise arithmetic with Lanes, Python numbers, 0-d arrays and
(n,) arrays (indexed lane by lane), integer indexing (a 0-d array) and slicing (a
Lanes). It is a pytree whose leaves are its lanes, so ravel_pytree, tree_map and
jax.vmap see through it. jnp functions do not accept it: use the helpers here
(`concat`, `outer_flat`, `lane_sum`, `as_array`) or convert with `as_array`.
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
from jax import Array


@jax.tree_util.register_pytree_node_class
class Lanes:
    """An (n,) vector as n 0-d arrays (units are those of the vector it stands for); a Lanes of
    Lanes is a small matrix (rows), indexed m[i, j], with .T."""

    __slots__ = ("xs",)

    def __init__(self, xs: Iterable[Any]):
        self.xs = tuple(xs)

    @classmethod
    def of(cls, a: Any) -> Lanes:
        """A Lanes view of an (n,) array (a Lanes is returned unchanged)."""
        if isinstance(a, Lanes):
            return a
        return cls(a[i] for i in range(a.shape[0]))

    # pytree protocol
    def tree_flatten(self) -> tuple[tuple[Any, ...], None]:
        return self.xs, None

    @classmethod
    def tree_unflatten(cls, aux: None, children: Sequence[Any]) -> Lanes:
        return cls(children)

    # array-like basics
    @property
    def shape(self) -> tuple[int, ...]:
        first = self.xs[0] if self.xs else None
        return (len(self.xs),) + (first.shape if isinstance(first, Lanes) else ())

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def T(self) -> Lanes:
        """The transpose of a Lanes of Lanes (a small matrix, rows as Lanes)."""
        return Lanes(Lanes(row[j] for row in self.xs) for j in range(self.shape[1]))

    def __len__(self) -> int:
        return len(self.xs)

    def __iter__(self):
        return iter(self.xs)

    def __getitem__(self, i: int | slice | tuple) -> Any:
        if isinstance(i, tuple):
            if not all(isinstance(j, int) for j in i):
                raise TypeError(f"Lanes: only integer tuple indices are supported, got {i!r}")
            head, *rest = i
            got = self[head]
            return got[tuple(rest)] if rest else got
        if isinstance(i, slice):
            return Lanes(self.xs[i])
        return self.xs[i]

    def __repr__(self) -> str:
        return f"Lanes({self.xs!r})"

    # elementwise arithmetic
    def _lane(self, other: Any, i: int) -> Any:
        if isinstance(other, Lanes):
            return other.xs[i]
        if getattr(other, "ndim", 0) == 0:
            return other
        if other.shape != self.shape:
            raise ValueError(f"Lanes of shape {self.shape} combined with shape {other.shape}")
        return other[i]

    def _binop(self, other: Any, op: Callable[[Any, Any], Any], reflected: bool = False) -> Lanes:
        if reflected:
            return Lanes(op(self._lane(other, i), x) for i, x in enumerate(self.xs))
        return Lanes(op(x, self._lane(other, i)) for i, x in enumerate(self.xs))

    def __add__(self, o: Any) -> Lanes:
        return self._binop(o, operator.add)

    def __radd__(self, o: Any) -> Lanes:
        return self._binop(o, operator.add, True)

    def __sub__(self, o: Any) -> Lanes:
        return self._binop(o, operator.sub)

    def __rsub__(self, o: Any) -> Lanes:
        return self._binop(o, operator.sub, True)

    def __mul__(self, o: Any) -> Lanes:
        return self._binop(o, operator.mul)

    def __rmul__(self, o: Any) -> Lanes:
        return self._binop(o, operator.mul, True)

    def __truediv__(self, o: Any) -> Lanes:
        if isinstance(o, Lanes):
            return self._binop(o, operator.truediv)
        # By a number or an array (a parameter, or a 0-d intermediate such as a determinant):
        # multiply by its reciprocal. XLA:CPU counts a float divide as expensive and will not
        # duplicate it into several users, so a divide per lane would materialise a kernel
        # per lane; the reciprocal of a loop-invariant parameter is hoisted out of the loop.
        # (Differs from x / o by at most an ulp or so.)
        return self._binop(1.0 / (o if getattr(o, "ndim", 0) == 0 else jnp.asarray(o)), operator.mul)

    def __rtruediv__(self, o: Any) -> Lanes:
        return self._binop(o, operator.truediv, True)

    def __pow__(self, o: Any) -> Lanes:
        return self._binop(o, operator.pow)

    def __neg__(self) -> Lanes:
        return Lanes(-x for x in self.xs)


def as_array(x: Any) -> Array:
    """A Lanes stacked into an (n,) array; anything else through jnp.asarray."""
    if isinstance(x, Lanes):
        return jnp.stack(x.xs)
    return jnp.asarray(x)


def as_arrays(tree: Any) -> Any:
    """The pytree with every Lanes in it stacked into an array."""
    return jax.tree_util.tree_map(as_array, tree, is_leaf=lambda a: isinstance(a, Lanes))


def concat(parts: Sequence[Any]) -> Any:
    """jnp.concatenate of 1-d parts; a Lanes if any part is a Lanes."""
    if any(isinstance(p, Lanes) for p in parts):
        return Lanes(x for p in parts for x in Lanes.of(p))
    return jnp.concatenate(parts)


def outer_flat(a: Any, b: Any) -> Any:
    """jnp.outer(a, b).ravel() (row-major), shape (len(a) len(b),); a Lanes if a or b is."""
    if isinstance(a, Lanes) or isinstance(b, Lanes):
        la, lb = Lanes.of(a), Lanes.of(b)
        return Lanes(x * y for x in la for y in lb)
    return jnp.outer(a, b).ravel()


def lane_sum(x: Any) -> Any:
    """Sum over the lanes (jnp.sum for an array)."""
    if isinstance(x, Lanes):
        acc = x.xs[0]
        for v in x.xs[1:]:
            acc = acc + v
        return acc
    return jnp.sum(x)


def larger(a: Any, b: Any) -> Any:
    """max(a, b) whose tangent is one side's, picked by one comparison (b's where b > a, else a's,
    at a tie too). jnp.maximum's and jnp.max's tangent rules find the larger side by comparing each
    operand with the result; XLA's algebraic simplifier may compute the two copies of an operand
    differently in the last bit, and then no side compares equal: a zero tangent from jnp.maximum,
    0 / 0 from jnp.max (docs/probes/peak_tangent.py, docs/testing.md)."""
    return jnp.where(b > a, b, a)


def lane_max_abs(v: Any) -> Any:
    """max |v_i| over the lanes of an (n,) vector (Lanes or array), folded by `larger`."""
    xs = v.xs if isinstance(v, Lanes) else [v[i] for i in range(v.shape[0])]
    acc = jnp.abs(xs[0])
    for x in xs[1:]:
        acc = larger(acc, jnp.abs(x))
    return acc


def zeros_like(x: Any) -> Any:
    """Zeros shaped like x (a Lanes of zeros for a Lanes)."""
    if isinstance(x, Lanes):
        return Lanes(jnp.zeros_like(v) for v in x.xs)
    return jnp.zeros_like(x)
