"""The sensors' noise: tabjax.model._threefry's hash and tabjax.model._sensors.standard_normals
against the Threefry-2x32 known answers (Random123's kat_vectors), a NumPy Threefry written
here, and jax.random itself, bit for bit; under vmap with every combination of batched
arguments (the unrolled rounds) and without (JAX's own hash)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special

from tabjax.model import _sensors as sensors, _threefry as threefry

# (key, counter) -> words: Random123's known answers for Threefry-2x32, 20 rounds
KNOWN = [((0x00000000, 0x00000000), (0x00000000, 0x00000000), (0x6B200159, 0x99BA4EFE)),
         ((0xFFFFFFFF, 0xFFFFFFFF), (0xFFFFFFFF, 0xFFFFFFFF), (0x1CB996FC, 0xBB002BE7)),
         ((0x13198A2E, 0x03707344), (0x243F6A88, 0x85A308D3), (0xC4923A9C, 0x483DF7A0))]


def numpy_threefry(key, counter):
    """Threefry-2x32-20 from its definition (Salmon et al., SC'11), in NumPy uint32."""
    with np.errstate(over="ignore"):
        k = [np.uint32(key[0]), np.uint32(key[1])]
        k.append(k[0] ^ k[1] ^ np.uint32(0x1BD11BDA))
        x = [np.uint32(counter[0]) + k[0], np.uint32(counter[1]) + k[1]]
        rotations = [13, 15, 26, 6, 17, 29, 16, 24]
        for r in range(20):
            d = rotations[r % 8]
            x[0] = x[0] + x[1]
            x[1] = ((x[1] << np.uint32(d)) | (x[1] >> np.uint32(32 - d))) ^ x[0]
            if r % 4 == 3:
                s = r // 4 + 1
                x[0] = x[0] + k[s % 3]
                x[1] = x[1] + k[(s + 1) % 3] + np.uint32(s)
    return int(x[0]), int(x[1])


@pytest.mark.parametrize("key, counter, words", KNOWN)
def test_the_hash_gives_the_known_answers(key, counter, words):
    assert numpy_threefry(key, counter) == words
    assert tuple(int(w) for w in threefry.hash_2x32(*key, *counter)) == words
    batched = jax.jit(jax.vmap(lambda k, c: jnp.stack(threefry.hash_2x32(k[0], k[1], c[0], c[1]))))
    out = np.asarray(batched(np.uint32([key, key]), np.uint32([counter, counter])))
    assert [tuple(int(w) for w in row) for row in out] == [words, words]


@pytest.mark.parametrize("batched", [(True, True), (True, False), (False, True)], ids=["both", "key", "counter"])
def test_the_batched_hash_is_the_numpy_hash_and_jaxs(batched):
    rng = np.random.default_rng(7)
    keys = rng.integers(0, 2**32, (64, 2), dtype=np.uint64).astype(np.uint32)
    counters = rng.integers(0, 2**32, (64, 2), dtype=np.uint64).astype(np.uint32)
    key_axis, counter_axis = (0 if b else None for b in batched)
    k_in = keys if batched[0] else keys[0]
    c_in = counters if batched[1] else counters[0]
    ours = jax.jit(jax.vmap(lambda k, c: jnp.stack(threefry.hash_2x32(k[0], k[1], c[0], c[1])),
                            (key_axis, counter_axis)))(k_in, c_in)
    jaxs = jax.vmap(jax.extend.random.threefry_2x32, (key_axis, counter_axis))(k_in, c_in)
    assert np.array_equal(np.asarray(ours), np.asarray(jaxs))
    expected = [numpy_threefry(keys[i] if batched[0] else keys[0], counters[i] if batched[1] else counters[0])
                for i in range(64)]
    assert [tuple(int(w) for w in row) for row in np.asarray(ours)] == expected


def _noise(key, k, dtype):
    return jnp.stack(sensors.standard_normals(key, k, dtype))


def _jax_noise(key, k, dtype):
    return jax.random.normal(jax.random.fold_in(key, k), (2,), dtype)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64], ids=["float32", "float64"])
def test_the_noise_is_jax_randoms_normal_bit_for_bit(dtype):
    rng = np.random.default_rng(3)
    keys = jnp.asarray(rng.integers(0, 2**32, (40, 2), dtype=np.uint64).astype(np.uint32))
    steps = jnp.asarray(np.r_[0, 1, 2, rng.integers(0, 2**31, 37)], jnp.uint32)
    grid = lambda f: jax.jit(jax.vmap(jax.vmap(lambda key, k: f(key, k, dtype), (None, 0)), (0, None)))
    ours = np.asarray(grid(_noise)(keys, steps))
    assert ours.dtype == np.dtype(dtype)
    assert np.array_equal(ours, np.asarray(grid(_jax_noise)(keys, steps)))
    # one shared key (JAX's own hash under vmap) and no vmap at all
    shared = jax.jit(jax.vmap(lambda k: _noise(keys[0], k, dtype)))(steps)
    assert np.array_equal(np.asarray(shared), ours[0])
    assert np.array_equal(np.asarray(_noise(keys[1], steps[5], dtype)), ours[1, 5])


def test_the_normal_transform_against_numpy_and_scipy():
    """From the raw bits of jax.random.bits: the uniform on (-1, 1) of the top 23 mantissa bits
    and sqrt(2) erfinv (SciPy, float64) agree with the float32 draws to within 1e-6 of the draws'
    unit scale (XLA's float32 erfinv) plus one float32 rounding of the uniform carried through
    the slope of sqrt(2) erfinv, sqrt(pi/2) exp(x^2 / 2) (830 at x = 3.6)."""
    rng = np.random.default_rng(11)
    keys = rng.integers(0, 2**32, (2000, 2), dtype=np.uint64).astype(np.uint32)
    ks = rng.integers(0, 2**31, 2000).astype(np.uint32)
    draws = np.asarray(jax.jit(jax.vmap(lambda key, k: _noise(key, k, jnp.float32)))(keys, ks), np.float64)
    bits = np.asarray(jax.vmap(lambda key, k: jax.random.bits(jax.random.fold_in(key, k), (2,), jnp.uint32))(keys, ks))
    unit = ((bits >> 9) | np.uint32(0x3F800000)).view(np.float32).astype(np.float64) - 1.0
    low = float(np.nextafter(np.float32(-1.0), np.float32(0.0)))
    expected = np.sqrt(2.0) * special.erfinv(np.maximum(low, unit * (1.0 - low) + low))
    slope = np.sqrt(np.pi / 2) * np.exp(expected**2 / 2)
    assert np.all(np.abs(draws - expected) <= 1e-6 + 2.0**-24 * slope)
    assert np.abs(expected).max() > 3.0  # the tails were reached
