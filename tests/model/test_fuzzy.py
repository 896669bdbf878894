"""Normalised fuzzy basis (eq. 15, 35): sums to one, never NaN, equals the direct formula."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tabjax.model._fuzzy import FuzzySets, basis

SETS = FuzzySets()
DEG = np.pi / 180
grid_basis = jax.jit(jax.vmap(jax.vmap(lambda a, v: basis(SETS, a, v), (None, 0)), (0, None)))


def direct(alpha_deg, rate_deg_s):
    mu = np.exp(-(alpha_deg - np.array(SETS.alpha_centres_deg)) ** 2 / (2 * SETS.alpha_sigma_deg**2))
    nu = np.exp(-(rate_deg_s - np.array(SETS.rate_centres_deg_s)) ** 2 / (2 * SETS.rate_sigma_deg_s**2))
    products = np.outer(mu, nu)
    return products / products.sum()


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_sums_to_one_and_finite_everywhere(dtype):
    alpha = jnp.linspace(-180, 180, 721, dtype=dtype) * DEG
    rate = jnp.concatenate([jnp.linspace(-1e4, 1e4, 801), jnp.array([0.0])]).astype(dtype) * DEG
    phi = grid_basis(alpha, rate)
    assert phi.shape == (721, 802, 5, 5)
    assert bool(jnp.all(jnp.isfinite(phi)))
    assert bool(jnp.all(phi >= 0))
    tol = 1e-5 if dtype == jnp.float32 else 1e-12
    np.testing.assert_allclose(np.asarray(phi.sum(axis=(-2, -1))), 1.0, atol=tol)


def test_finite_where_the_direct_formula_is_nan():
    # alpha(0) = 5 deg lies ~7 sigma below the lowest alpha set; at 60 deg/s every raw product
    # underflows in float64 and the textbook formula is 0/0.
    with np.errstate(invalid="ignore"):
        assert np.isnan(direct(5.0, 60.0)).all()
    phi = basis(SETS, 5 * DEG, 60 * DEG)
    assert bool(jnp.all(jnp.isfinite(phi)))
    np.testing.assert_allclose(float(phi.sum()), 1.0, atol=1e-12)
    # the rule nearest the point (lowest alpha set, fastest positive-rate set) takes all the weight
    assert float(phi[0, 0]) > 0.999


def test_equals_direct_formula_where_it_does_not_underflow():
    rng = np.random.default_rng(0)
    for _ in range(200):
        a, v = rng.uniform(10, 35), rng.uniform(-10, 10)
        expected = direct(a, v)
        assert np.all(np.isfinite(expected))
        np.testing.assert_allclose(np.asarray(basis(SETS, a * DEG, v * DEG)), expected, rtol=1e-10, atol=1e-300)


def test_optional_regulariser_matches_textbook_formula():
    reg = 1e-3
    sets = SETS._replace(denominator_regulariser=reg)
    a, v = 20.0, 3.0
    mu = np.exp(-(a - np.array(SETS.alpha_centres_deg)) ** 2 / (2 * SETS.alpha_sigma_deg**2))
    nu = np.exp(-(v - np.array(SETS.rate_centres_deg_s)) ** 2 / (2 * SETS.rate_sigma_deg_s**2))
    products = np.outer(mu, nu)
    expected = products / (products.sum() + reg)
    np.testing.assert_allclose(np.asarray(basis(sets, a * DEG, v * DEG)), expected, rtol=1e-10)
    # far outside the sets the regularised basis goes to zero instead of NaN
    far = basis(sets, 5 * DEG, 300 * DEG)
    assert bool(jnp.all(jnp.isfinite(far))) and float(far.sum()) < 1e-6


def test_afsmc_step_weights_and_input_match_eq_18_20():
    """Two control samples of the controller against eq. 16-20 written with NumPy and the
    textbook basis: theta^T phi, mu, and theta_{k+1} = theta_k + T L s phi (the weights as the
    5 x 5 matrix of afsmc.weights)."""
    from tabjax.model.controllers import Measurement, afsmc
    from tabjax.model.plant import PlantParams, inverse_dynamics
    from tabjax.model._references import ReferenceSample

    gains, nominal, T = afsmc.AFSMCGains(), PlantParams(), 1e-3
    ref = ReferenceSample(*map(jnp.asarray, (20 * DEG, 0.0, 0.0)))
    samples = [Measurement(*map(jnp.asarray, values)) for values in
               ((0.0, 19.0 * DEG, 2.0 * DEG, 1.5), (T, 19.5 * DEG, -1.0 * DEG, -0.5))]
    state = afsmc.init(gains, nominal)
    theta, mu_prev = np.zeros((5, 5)), 0.0
    for meas in samples:
        state, mu, f_hat = afsmc.step(gains, nominal, state, meas, ref, T)
        phi = direct(float(meas.alpha) / DEG, float(meas.alpha_dot) / DEG)
        e, e_dot = float(ref.alpha - meas.alpha), float(ref.alpha_dot - meas.alpha_dot)
        s = e_dot + gains.c * e
        expected_f_hat = mu_prev - float(inverse_dynamics(nominal, meas.alpha, meas.alpha_dot, meas.alpha_ddot))
        expected_mu = (np.sum(theta * phi) + expected_f_hat + gains.a * s
                       + gains.b * np.clip(s / gains.boundary_layer, -1, 1))
        theta = theta + T * gains.L * s * phi
        mu_prev = expected_mu
        np.testing.assert_allclose(float(f_hat), expected_f_hat, rtol=1e-12)
        np.testing.assert_allclose(float(mu), expected_mu, rtol=1e-12)
        np.testing.assert_allclose(np.asarray(afsmc.weights(state)), theta, rtol=1e-12, atol=1e-300)
    assert np.abs(theta).max() > 0  # the second sample used non-zero weights


def test_basis_gradient_matches_finite_differences_with_regulariser():
    """d/d(alpha, alpha_dot, alpha_sigma) of a weighted sum of the basis, with the regulariser
    on (its factor S / (S + r) depends on the largest memberships), against central differences."""
    weights_ij = np.arange(25.0).reshape(5, 5) / 25.0

    def objective(x):
        sets = SETS._replace(alpha_sigma_deg=x[2], denominator_regulariser=1e-3)
        return jnp.sum(basis(sets, x[0] * DEG, x[1] * DEG) * weights_ij)

    for point in ([21.0, 1.5, 1.39], [17.0, -2.0, 1.2], [24.0, 0.3, 1.6]):
        x = jnp.asarray(point)
        grad = np.asarray(jax.grad(objective)(x))
        h = 1e-6
        fd = [(float(objective(x.at[i].add(h))) - float(objective(x.at[i].add(-h)))) / (2 * h) for i in range(3)]
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-9)
