"""fatjax.sim.loop.batched_as: the identity, batched under vmap exactly where its witness is."""

import jax
import jax.numpy as jnp
import numpy as np
from cases import scan_linearizations

from fatjax.sim.loop import batched_as


def _seen_batched():
    """(probe, seen): probe(x) is x, and records True where vmap calls it with x batched (with every
    input unbatched vmap calls no rule, so nothing is recorded)."""
    seen = []

    @jax.custom_batching.custom_vmap
    def probe(x):
        return x

    @probe.def_vmap
    def _rule(axis_size, in_batched, x):
        seen.append(bool(in_batched[0]))
        return x, in_batched[0]

    return probe, seen


def test_batched_as_is_the_identity_in_values_and_derivatives():
    tree = {"a": jnp.array([1.0, -2.0, 3.0]), "b": jnp.array(0.5)}
    w = {"g": jnp.array([2.0, 3.0])}
    out = batched_as(tree, w)
    for k in tree:
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(tree[k]))
    out_jit = jax.jit(batched_as)(tree, w)
    np.testing.assert_array_equal(np.asarray(out_jit["a"]), np.asarray(tree["a"]))

    def f(x, w):
        t = batched_as({"x": x}, w)["x"]
        return jnp.sum(t**2) + jnp.sum(w**3)

    x = jnp.array([1.0, -2.0, 3.0])
    gx, gw = jax.grad(f, argnums=(0, 1))(x, w["g"])
    np.testing.assert_array_equal(np.asarray(gx), 2 * np.asarray(x))
    np.testing.assert_array_equal(np.asarray(gw), 3 * np.asarray(w["g"]) ** 2)  # no contribution through batched_as
    _, tangent = jax.jvp(lambda x: batched_as(x, w), (x,), (jnp.ones(3),))
    np.testing.assert_array_equal(np.asarray(tangent), np.ones(3))
    # under vmap, the batched gradient equals the loop's
    ws = jnp.array([[1.0, 2.0], [3.0, 4.0]])
    gb = jax.vmap(lambda w: jax.grad(f)(x, w))(ws)
    for i in range(2):
        np.testing.assert_array_equal(np.asarray(gb[i]), np.asarray(jax.grad(f)(x, ws[i])))


def test_batched_as_batches_the_tree_where_the_witness_is_batched_only():
    probe, seen = _seen_batched()
    const = jnp.zeros(3)
    out = jax.vmap(lambda w: probe(batched_as(const, w)))(jnp.arange(4.0))
    assert seen == [True] and out.shape == (4, 3)
    np.testing.assert_array_equal(np.asarray(out), np.zeros((4, 3)))
    seen.clear()
    # the witness unbatched (another argument is): the tree stays unbatched (vmap calls no rule then)
    jax.vmap(lambda w, v: probe(batched_as(const, w)) + v, in_axes=(None, 0))(1.0, jnp.arange(4.0)[:, None])
    assert seen == []
    seen.clear()
    # a tree batched, its witness not: it stays batched
    jax.vmap(lambda w, v: probe(batched_as(v, w)), in_axes=(None, 0))(1.0, jnp.arange(4.0))
    assert seen == [True]
    seen.clear()
    # a tree already batched stays so; a pytree of leaves, each batched
    jax.vmap(lambda w: probe(batched_as({"c": const, "w": w}, w)["c"]) + probe(batched_as(w, w)))(jnp.arange(4.0))
    assert seen == [True, True]


def test_batched_as_gives_the_carry_a_tangent_where_the_witness_has_one(monkeypatch):
    # lax.scan's linearisation finds the carry leaves with a tangent by a fixpoint, linearising the body
    # once more for each found after a step; a carry that starts with one is linearised once.
    def f(p, start):
        def body(c, _):
            return c * p, None

        return jnp.sum(jax.lax.scan(body, start(jnp.ones(3), p), None, length=4)[0])

    calls = scan_linearizations(monkeypatch)
    g = jax.grad(f)(2.0, batched_as)
    n_as = len(calls)
    calls.clear()
    g_plain = jax.grad(f)(2.0, lambda tree, w: tree)
    assert n_as == len(calls) - 1  # the fixpoint's second pass, which batched_as saves
    assert float(g) == float(g_plain) == 3 * 4 * 2.0**3
    # forward mode: the instantiated tangent is a zero, for an inf witness tangent too; under vmap, both ways
    np.testing.assert_array_equal(np.asarray(jax.jvp(lambda p: batched_as(jnp.ones(3), p), (2.0,), (1.0,))[1]), np.zeros(3))
    np.testing.assert_array_equal(np.asarray(jax.jvp(lambda p: batched_as(jnp.ones(3), p), (2.0,), (jnp.inf,))[1]), np.zeros(3))
    ps = jnp.array([1.0, 2.0, 3.0])
    for vj in (jax.vmap(lambda p: jax.jvp(lambda q: f(q, batched_as), (p,), (1.0,))),
               lambda ps: jax.jvp(jax.vmap(lambda q: f(q, batched_as)), (ps,), (jnp.ones(3),))):
        val, tan = vj(ps)
        np.testing.assert_array_equal(np.asarray(tan), [float(jax.grad(f)(p, lambda t, w: t)) for p in ps])
        np.testing.assert_array_equal(np.asarray(val), [float(f(p, lambda t, w: t)) for p in ps])
    # its transpose sends the witness a zero cotangent even for a NaN one (a select, not 0 x ct)
    _, back = jax.vjp(lambda w: batched_as(jnp.ones(3), w), jnp.array([2.0, 3.0]))
    np.testing.assert_array_equal(np.asarray(back(jnp.full(3, jnp.nan))[0]), np.zeros(2))
