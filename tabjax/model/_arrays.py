"""Array helpers the model's pure functions are written with: values computed once
(:func:`materialize`, :func:`computed_once`) and selection by a batched index without a gather
(:func:`select_by_index`). Each shapes how XLA fuses the loop body; none changes a value."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def materialize(tree):
    """The same values, computed once: XLA's CPU fusion duplicates cheap-looking producers (a
    sine, the whole control law) into every consumer fusion, and the loop body has dozens of
    consumers (one per carried value). A reduction ends a fusion, so x -> sum([x, 0]) (exact:
    x + 0 = x) makes XLA write x once and read it back; the bench (tabjax bench,
    results/bench/bench.json) measures the effect, see docs/performance.md."""
    return jax.tree_util.tree_map(lambda x: jnp.sum(jnp.stack([x, jnp.zeros_like(x)]), axis=0, dtype=x.dtype), tree)


def select_by_index(index, values):
    """values[index] for a (possibly batched) integer index, by a chain of selects: under vmap an
    index by a batched value is a gather, which ends XLA's elementwise fusions. An index out of
    range gives values[0]."""
    out = values[0]
    for i, value in enumerate(values[1:], start=1):
        out = jax.tree_util.tree_map(lambda a, b: jnp.where(index == i, a, b), value, out)
    return out


def computed_once(fn):
    """A unary elementwise function (sin, exp, ...) whose value and derivative are each computed
    once and stored (:func:`materialize`), with a custom JVP so that forward mode reuses the
    stored derivative. An implicit step's Jacobian has n^2 entries, and XLA's CPU fusion
    recomputes an unstored sine (and its cosine) inside every entry that depends on it."""

    @jax.custom_jvp
    def once(x):
        return materialize(fn(x))

    @once.defjvp
    def _jvp(primals, tangents):
        (x,), (dx,) = primals, tangents
        value, slope = materialize(jax.jvp(fn, (x,), (jnp.ones_like(x),)))
        return value, slope * dx

    once.__name__ = once.__doc__ = f"{getattr(fn, '__name__', 'fn')}, computed once"
    return once


sin_once = computed_once(jnp.sin)
cos_once = computed_once(jnp.cos)
exp_once = computed_once(jnp.exp)
tanh_once = computed_once(jnp.tanh)
