"""Threefry-2x32 (Salmon et al., SC'11: 20 rounds), the hash behind ``jax.random``, written out
round by round on arrays of any shape.

JAX lowers its hash on the CPU as a loop of five iterations of four rounds: inside a rollout's
step that is a loop within the loop, whose every iteration is a pass over the batch, so that
noise drawn with one key per rollout would cost more than the rest of the step. Unrolled, the
rounds fuse with the rest of the step. The words are those of ``jax.extend.random.threefry_2x32`` (tested
bit for bit), so :func:`fold_in` and :func:`random_bits` reproduce ``jax.random`` exactly.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.random import threefry2x32_p

ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
PARITY = 0x1BD11BDA


def _rotate_left(x, d: int):
    return (x << np.uint32(d)) | (x >> np.uint32(32 - d))


def _unrolled(k1, k2, x1, x2):
    ks = (k1, k2, k1 ^ k2 ^ np.uint32(PARITY))
    x = [x1 + ks[0], x2 + ks[1]]
    for group in range(5):
        for r in ROTATIONS[group % 2]:
            x[0] = x[0] + x[1]
            x[1] = x[0] ^ _rotate_left(x[1], r)
        x[0] = x[0] + ks[(group + 1) % 3]
        x[1] = x[1] + ks[(group + 2) % 3] + np.uint32(group + 1)
    return x[0], x[1]


@jax.custom_batching.custom_vmap
def _hash(k1, k2, x1, x2):
    return tuple(threefry2x32_p.bind(k1, k2, x1, x2))


@_hash.def_vmap
def _hash_rows(axis_size, in_batched, k1, k2, x1, x2):
    if not any(in_batched):  # the same words for every row: JAX's own hash, once
        return _hash(k1, k2, x1, x2), (False, False)
    args = [a if batched else jnp.broadcast_to(a, (axis_size, *a.shape))
            for a, batched in zip((k1, k2, x1, x2), in_batched)]
    return _unrolled(*args), (True, True)


def hash_2x32(k1, k2, x1, x2):
    """The Threefry-2x32 hash of the counter words (x1, x2) under the key (k1, k2): two uint32
    words, elementwise over the arguments' broadcast shape. Under ``vmap`` with any argument
    batched, the unrolled rounds; otherwise JAX's own: with every lane holding the same words,
    the unrolled rounds inside a rollout stall LLVM's loop vectoriser
    (``llvm::vputils::isUniformAcrossVFsAndUFs``), so the program does not compile in useful time."""
    args = jnp.broadcast_arrays(*(jnp.asarray(a, jnp.uint32) for a in (k1, k2, x1, x2)))
    return _hash(*args)


def fold_in(key, data):
    """The key ``jax.random.fold_in(key, data)`` makes, as its two words: the hash of the counter
    (0, data) (``data`` a uint32 scalar or array; ``key`` a uint32 pair)."""
    key = jnp.asarray(key, jnp.uint32)
    return hash_2x32(key[..., 0], key[..., 1], jnp.zeros_like(jnp.asarray(data, jnp.uint32)), data)


def random_bits(key_words, index: int, width: int):
    """Element ``index`` of ``jax.random.bits(key, (n,), uint<width>)`` (n > index; partitionable
    Threefry, the default of jax >= 0.5), for the key given as its two words: the hash of the
    counter (0, index), its words XOR-ed (32 bits) or joined (64 bits)."""
    k1, k2 = key_words
    hi, lo = hash_2x32(k1, k2, np.uint32(0), np.uint32(index))
    if width == 32:
        return hi ^ lo
    if width == 64:
        return (hi.astype(jnp.uint64) << np.uint64(32)) | lo.astype(jnp.uint64)
    raise ValueError(f"width: must be 32 or 64, got {width!r}")
