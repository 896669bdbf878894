"""The input channel's stages (docs/channel.md, tabjax.model.channel) against independent references:
closed forms, and float64 NumPy loops written here (the ``_np_*`` helpers use nothing of tabjax),
and the closed loop with the channel against tests/numpy_channel_reference.py.

Tolerances are relative to each quantity's own scale (the force or hysteresis bound of the test,
the angle's range); each states why it is what it is.
"""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tabjax as tj
from tabjax.model import channel as channel_models
from tabjax.model.channel import StageContext, actuator, backlash_like, bouc_wen, capstan, play
from tabjax.model.channel.sensing import SensingParams
from tabjax.model.frictions.sinusoid import SinusoidParams
from tabjax.sim._channel_presets import ChannelPreset
from tabjax.sim._experiments import Settings

import numpy_channel_reference as ncr

DEG = math.pi / 180.0
EPS = np.finfo(float).eps
_CTX = StageContext(0.0, 10.0 * DEG, 0.0, 0.0)


def _ctx(t=0.0, alpha=10.0 * DEG, alpha_dot=0.0, elapsed=0.0):
    return StageContext(t, alpha, alpha_dot, elapsed)


def _run_stage(stage, params, inputs, ctx=_CTX):
    """The stage driven sample by sample through ``inputs``: init at the first input, then at each
    input its output, then its memory advanced to that input. Returns (outputs, final state)."""

    @jax.jit
    def run(us):
        def body(state, u):
            return stage.advance(params, state, u, ctx), stage.output(params, state, u, ctx)

        return jax.lax.scan(body, stage.init(params, us[0]), us)

    state, ys = run(jnp.asarray(inputs, jnp.float64))
    return np.asarray(ys), state


# ---------------------------------------------------------------------------------------------
# 1. play operator


def _np_play(u, w):
    """max(u - w, min(u + w, prev)) with prev(0) = u(0), float64 NumPy loop."""
    out = np.empty_like(u)
    prev = u[0]
    for k, x in enumerate(u):
        prev = max(x - w, min(x + w, prev))
        out[k] = prev
    return out


def _triangle(n_samples, period, amplitude):
    """A triangle from 0 rising, exact at its corners: amplitude * m / (period / 4) with m integer."""
    quarter = period // 4
    k = np.arange(n_samples) % period
    m = np.where(k < quarter, k, np.where(k < 3 * quarter, 2 * quarter - k, k - 4 * quarter))
    return amplitude * m / quarter


def test_play_traces_its_loop_on_a_triangle():
    amplitude, w, period = 1.0, 0.15, 400
    n = 3 * period + period // 2  # 3.5 periods
    u = _triangle(n, period, amplitude)
    mu_p, _ = _run_stage(play.STAGE, play.PlayParams(half_width_N=w), u)
    # max/min of the same sums in both: bit-identical up to one rounding of u +- w
    tol = 4 * EPS * amplitude
    np.testing.assert_allclose(mu_p, _np_play(u, w), rtol=0, atol=tol)

    # the loop from the triangle's geometry alone: after each corner the output holds until the
    # input has moved 2 w (w from the initial state mu_p(0) = u(0) = 0), then follows u -+ w
    du = np.diff(u, prepend=u[0])
    rising = du > 0
    falling = du < 0
    quarter = period // 4
    k = np.arange(n)
    corner = np.where(k < quarter, 0.0, np.nan)  # the input at the last corner (first segment: start)
    for c in range(quarter, n, 2 * quarter):
        corner[c:] = u[c]
    taken_up = np.where(k < quarter, np.abs(u - corner) >= w, np.abs(u - corner) >= 2 * w)
    assert rising[taken_up].any() and falling[taken_up].any()
    np.testing.assert_allclose(mu_p[rising & taken_up], (u - w)[rising & taken_up], rtol=0, atol=tol)
    np.testing.assert_allclose(mu_p[falling & taken_up], (u + w)[falling & taken_up], rtol=0, atol=tol)
    inside = ~taken_up & (k >= quarter)  # in the band after a corner: held at the corner's value
    held = np.where(corner > 0, corner - w, corner + w)  # after a peak: its u - w; after a trough: u + w
    assert inside.sum() > 100
    np.testing.assert_allclose(mu_p[inside], held[inside], rtol=0, atol=tol)

    # the loop's width over each full cycle after the first quarter: (u - mu_p) spans [-w, w]
    for start in range(quarter, n - period + 1, period):
        gap = (u - mu_p)[start:start + period]
        assert abs((gap.max() - gap.min()) - 2 * w) <= tol, (start, gap.max() - gap.min())

    # and a random bounded non-monotone input, against the NumPy loop
    rng = np.random.default_rng(7)
    v = np.clip(np.cumsum(rng.normal(0.0, 0.05, 3000)), -1.0, 1.0)
    np.testing.assert_allclose(_run_stage(play.STAGE, play.PlayParams(w), v)[0], _np_play(v, w), rtol=0, atol=tol)


# ---------------------------------------------------------------------------------------------
# 2. backlash-like hysteresis (Su et al. 2000)


def _np_backlash_like_time_rk4(a, c, b, mu0, u_of_t, u_dot_of_t, t_end, steps):
    """RK4 in time of mu_dot = a |u_dot| (c u - mu) + b u_dot; returns (t, mu) at every step."""
    h = t_end / steps

    def f(t, mu):
        ud = u_dot_of_t(t)
        return a * abs(ud) * (c * u_of_t(t) - mu) + b * ud

    ts, mus = [0.0], [mu0]
    mu = mu0
    for i in range(steps):
        t = i * h
        k1 = f(t, mu)
        k2 = f(t + h / 2, mu + h / 2 * k1)
        k3 = f(t + h / 2, mu + h / 2 * k2)
        k4 = f(t + h, mu + h * k3)
        mu = mu + h * (k1 + 2 * k2 + 2 * k3 + k4) / 6
        ts.append(t + h), mus.append(mu)
    return np.array(ts), np.array(mus)


@pytest.mark.parametrize("a_h, c_h, b_h", [(10.0, 1.0, 0.5), (3.0, 2.0, 0.7)])
@pytest.mark.parametrize("u0, u1", [(-0.4, 1.6), (1.6, -0.4)])
def test_backlash_like_closed_form_matches_rk4_in_time(a_h, c_h, b_h, u0, u1):
    p = backlash_like.BacklashLikeParams(a_h=a_h, c_h=c_h, b_h=b_h)
    mu0 = c_h * u0 + 0.3  # off the centre line, so both the decay and the drift terms matter
    # a monotone input at a non-uniform speed: the model is rate-independent, so only the path counts
    u_of_t = lambda t: u0 + (u1 - u0) * (1.0 - math.cos(math.pi * t)) / 2.0
    u_dot_of_t = lambda t: (u1 - u0) * math.pi * math.sin(math.pi * t) / 2.0
    t, mu_ref = _np_backlash_like_time_rk4(a_h, c_h, b_h, mu0, u_of_t, u_dot_of_t, 1.0, 20000)
    u = np.array([u_of_t(x) for x in t])
    pick = slice(0, None, 500)
    closed = np.asarray(backlash_like.monotone_solution(p, mu0, u0, jnp.asarray(u[pick])))
    state = backlash_like.BacklashLikeState(jnp.asarray(mu0), jnp.asarray(u0))
    staged = np.array([float(backlash_like.STAGE.output(p, state, x, _CTX)) for x in u[pick][::4]])
    # RK4 at a |u_dot| dt <= 10 * 2.8 * 5e-5 = 1.4e-3 has a global error ~1e-13 of the force
    # scale (measured 3e-15); 1e-8 of it leaves room and still sees any wrong term (each is
    # >= 1e-2 of it)
    scale = max(np.abs(mu_ref).max(), abs(c_h) * np.abs(u).max())
    np.testing.assert_allclose(closed, mu_ref[pick], rtol=0, atol=1e-8 * scale)
    np.testing.assert_allclose(staged, mu_ref[pick][::4], rtol=0, atol=1e-8 * scale)
    # the reference itself has left the start: the comparison is not of two constants
    assert abs(mu_ref[-1] - mu0) > 0.3 * scale


def test_backlash_like_small_steps_compose_to_one_step_and_the_loop_width():
    p = backlash_like.BacklashLikeParams(a_h=10.0, c_h=1.0, b_h=0.5)
    u0, u1, mu0 = -0.5, 2.0, -0.2
    path = np.linspace(u0, u1, 1001)
    _, state = _run_stage(backlash_like.STAGE, p, path)
    state0 = backlash_like.BacklashLikeState(jnp.asarray(mu0), jnp.asarray(u0))
    one = float(backlash_like.STAGE.output(p, state0, u1, _CTX))
    # the same path from mu0 (init puts the stage on the centre line; start it at mu0 instead)
    many = state0
    step = jax.jit(lambda s, x: backlash_like.STAGE.advance(p, s, x, _CTX))
    for x in path[1:]:
        many = step(many, x)
    # the closed form is a semigroup on a monotone path: 1000 compositions only add round-off
    # (~1000 eps of the force scale 2 N); 1e-11 of it is far below any real difference (>1e-4)
    np.testing.assert_allclose(float(many.mu_p), one, rtol=0, atol=1e-11 * 2.0)
    assert float(many.u) == u1
    # on a long monotone path mu_p approaches c u -+ (c - b) / a: the loop's half width
    up = float(backlash_like.monotone_solution(p, mu0, u0, 5.0))
    down = float(backlash_like.monotone_solution(p, up, 5.0, -5.0))
    np.testing.assert_allclose(up - 5.0, -(1.0 - 0.5) / 10.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(down + 5.0, (1.0 - 0.5) / 10.0, rtol=0, atol=1e-12)
    # and from the centre line (init) the stage's own stepping agrees with the closed form
    np.testing.assert_allclose(float(state.mu_p), float(backlash_like.monotone_solution(p, p.c_h * u0, u0, u1)),
                               rtol=0, atol=1e-11 * 2.0)


# ---------------------------------------------------------------------------------------------
# 3. Bouc-Wen

_BOUC_WEN = [  # (n, A, beta, gamma): beta + gamma > 0, beta >= gamma and beta < gamma, gamma = 0
    (1.0, 1.0, 2.5, 2.5),
    (2.0, 1.0, 0.5, 1.5),
    (2.0, 1.0, 0.2, 1.0),
    (3.5, 2.0, 1.0, 0.0),
    (3.5, 1.0, 4.0, 0.5),
]


def _bw_bound(A, beta, gamma, n):
    return (A / (beta + gamma)) ** (1.0 / n)


def _np_bw_slope(z, d, A, beta, gamma, n):
    """dz/du = A - d beta |z|^(n-1) z - gamma |z|^n (|z|^0 = 1)."""
    return A - d * beta * abs(z) ** (n - 1.0) * z - gamma * abs(z) ** n


def _np_bw_path(z0, u0, u1, A, beta, gamma, n, steps):
    """z along u0 -> u1 (monotone) by ``steps`` RK4 steps in u; returns (u, z) at every step."""
    d = math.copysign(1.0, u1 - u0)
    h = (u1 - u0) / steps
    z, zs = z0, [z0]
    for _ in range(steps):
        k1 = _np_bw_slope(z, d, A, beta, gamma, n)
        k2 = _np_bw_slope(z + h / 2 * k1, d, A, beta, gamma, n)
        k3 = _np_bw_slope(z + h / 2 * k2, d, A, beta, gamma, n)
        k4 = _np_bw_slope(z + h * k3, d, A, beta, gamma, n)
        z = z + h * (k1 + 2 * k2 + 2 * k3 + k4) / 6
        zs.append(z)
    return np.linspace(u0, u1, steps + 1), np.array(zs)


def _bw_z(p, inputs):
    """z after each input of ``inputs`` (from z = 0 at the first), the stage advanced step by step."""

    @jax.jit
    def run(us):
        def body(state, u):
            state = bouc_wen.STAGE.advance(p, state, u, _CTX)
            return state, state.z

        return jax.lax.scan(body, bouc_wen.STAGE.init(p, us[0]), us[1:])[1]

    return np.asarray(run(jnp.asarray(inputs, jnp.float64)))


@pytest.mark.parametrize("n, A, beta, gamma", _BOUC_WEN)
def test_bouc_wen_stays_within_its_bound_on_random_inputs(n, A, beta, gamma):
    p = bouc_wen.BoucWenParams(alpha_bw=0.5, A=A, beta=beta, gamma=gamma, n=n)
    bound = _bw_bound(A, beta, gamma, n)
    rng = np.random.default_rng(int(10 * n + beta))
    # a bounded (+-10 bound) non-monotone walk with steps up to 0.8 bound per advance: large enough
    # to drive z onto its bound many times, in the range where 8 RK4 steps per advance are accurate
    # (larger single steps: see test_bouc_wen_one_large_step_stays_within_its_bound)
    walk = np.cumsum(rng.uniform(-0.8, 0.8, 6000) * bound)
    u = 10 * bound * np.sin(walk / (10 * bound))
    z = _bw_z(p, u)
    assert np.all(np.isfinite(z))
    # the bound is an invariant of the exact flow and of RK4 below its stability limit (no
    # overshoot of the equilibrium z = +-bound): only round-off may cross it, a few eps of it
    assert np.abs(z).max() <= bound * (1 + 1e-12), np.abs(z).max() / bound
    assert np.abs(z).max() >= 0.99 * bound  # the walk did reach the bound: the test can fail
    # and the output is alpha_bw u + (1 - alpha_bw) z, checked at the last sample
    state = bouc_wen.BoucWenState(jnp.asarray(z[-2]), jnp.asarray(u[-2]))
    y = float(bouc_wen.STAGE.output(p, state, u[-1], _CTX))
    np.testing.assert_allclose(y, 0.5 * u[-1] + 0.5 * z[-1], rtol=0, atol=1e-14 * 10 * bound)


@pytest.mark.parametrize("n, A, beta, gamma", _BOUC_WEN)
@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_bouc_wen_path_matches_fine_rk4(n, A, beta, gamma, direction):
    p = bouc_wen.BoucWenParams(alpha_bw=0.5, A=A, beta=beta, gamma=gamma, n=n)
    bound = _bw_bound(A, beta, gamma, n)
    # a monotone segment of 3 bounds starting from z = -0.8 d bound: z crosses 0 and nears +d bound
    u0, u1, z0 = -1.5 * direction * bound, 1.5 * direction * bound, -0.8 * direction * bound
    u_ref, z_ref = _np_bw_path(z0, u0, u1, A, beta, gamma, n, 60000)
    # the stage advanced in 300 steps (each 8 RK4 steps: h = bound / 800 in u)
    state = bouc_wen.BoucWenState(jnp.asarray(z0), jnp.asarray(u0))
    step = jax.jit(lambda s, x: bouc_wen.STAGE.advance(p, s, x, _CTX))
    zs = []
    for x in u_ref[200::200]:
        state = step(state, x)
        zs.append(float(state.z))
    # RK4 at h = bound / 800 (stiffness lambda = n A / bound <= 7 / bound): global error
    # ~(lambda h)^4 ~ 1e-11 of the bound; the non-smooth |z| terms at z = 0 cost one step a lower
    # order but stay below that here (measured <= 6e-12 of the bound). 1e-9 of the bound leaves a
    # factor 100, and is far below what a wrong slope term would make (>= 1e-3 of the bound)
    np.testing.assert_allclose(zs, z_ref[200::200], rtol=0, atol=1e-9 * bound)
    assert abs(z_ref[-1] - z0) > 0.5 * bound


@pytest.mark.parametrize("n, A, beta, gamma", [(2.0, 1.0, 0.5, 1.5), (3.5, 2.0, 1.0, 0.0)])
def test_bouc_wen_path_solution_converges_at_fourth_order(n, A, beta, gamma):
    """path_solution is RK4 with PATH_STEPS steps: splitting a smooth segment (z > 0 throughout)
    into 2 and 4 advances must cut the error by about 2^4 each time."""
    p = bouc_wen.BoucWenParams(alpha_bw=0.5, A=A, beta=beta, gamma=gamma, n=n)
    bound = _bw_bound(A, beta, gamma, n)
    u0, u1, z0 = 0.0, 1.0 * bound, 0.1 * bound
    z_exact = _np_bw_path(z0, u0, u1, A, beta, gamma, n, 20000)[1][-1]
    errors = []
    for pieces in (1, 2, 4):
        z = jnp.asarray(z0)
        for x0, x1 in zip(np.linspace(u0, u1, pieces + 1)[:-1], np.linspace(u0, u1, pieces + 1)[1:]):
            z = bouc_wen.path_solution(p, z, x0, x1)
        errors.append(abs(float(z) - z_exact))
    # ratios of 16 in the limit; > 10 allows the pre-asymptotic range, < 10 would be third order
    assert errors[0] / errors[1] > 10 and errors[1] / errors[2] > 10, errors
    assert errors[0] < 1e-3 * bound  # and accurate at all for one advance over a bound


# a large input jump (5 N on the default parameters: h lambda = 0.625 x 5, beyond RK4's stability
# limit of 2.78) must stay within the bound, without a change of sign or an overflow
@pytest.mark.parametrize("n, A, beta, gamma, du", [(1.0, 1.0, 2.5, 2.5, 5.0), (3.5, 2.0, 1.0, 0.0, 10.0)])
def test_bouc_wen_one_large_step_stays_within_its_bound(n, A, beta, gamma, du):
    p = bouc_wen.BoucWenParams(alpha_bw=0.5, A=A, beta=beta, gamma=gamma, n=n)
    bound = _bw_bound(A, beta, gamma, n)
    z = float(bouc_wen.path_solution(p, 0.0, 0.0, du))
    # the exact path from z = 0 over du >> bound ends within round-off of the bound
    z_exact = _np_bw_path(0.0, 0.0, du, A, beta, gamma, n, 200000)[1][-1]
    assert abs(z_exact - bound) < 1e-6 * bound
    assert np.isfinite(z) and abs(z - z_exact) < 1e-3 * bound, (z, z_exact)


# ---------------------------------------------------------------------------------------------
# 4. capstan


def _np_wrap(t, wrap, change, start, duration):
    if t < start:
        return wrap
    if duration > 0 and t < start + duration:
        return wrap + change * (t - start) / duration
    return wrap + change


def test_capstan_ratio_each_way_and_its_smoothing():
    mu_s, wrap = 0.2, 1.5 * math.pi
    p = capstan.CapstanParams(friction_coefficient=mu_s, wrap_rad=wrap, smoothing_rate_rad_s=1e-3)
    loss, gain = math.exp(-mu_s * wrap), math.exp(mu_s * wrap)
    for u in (2.5, 0.01, -0.7, -3.0):
        for rate in (0.3, 5.0, -0.3, -5.0):  # |alpha_dot| >= 300 v_eps: tanh = +-1 to round-off
            y = float(capstan.STAGE.output(p, (), u, _ctx(t=0.1, alpha_dot=rate)))
            expected = loss if u * rate > 0 else gain  # pulling the way the tip moves loses tension
            # one exp and one product: a few eps relative
            np.testing.assert_allclose(y / u, expected, rtol=1e-14)
        # at rest sigma = 0 (no direction), and within v_eps the tanh blend
        np.testing.assert_allclose(float(capstan.STAGE.output(p, (), u, _ctx(alpha_dot=0.0))), u, rtol=1e-15)
        y = float(capstan.STAGE.output(p, (), u, _ctx(alpha_dot=0.4e-3)))
        np.testing.assert_allclose(y, u * math.exp(-mu_s * wrap * math.tanh(0.4) * math.copysign(1.0, u)), rtol=1e-14)
    assert float(capstan.STAGE.output(p, (), 0.0, _ctx(alpha_dot=1.0))) == 0.0
    assert capstan.STAGE.advance(p, (), 1.0, _CTX) == () and capstan.STAGE.init(p, 1.0) == ()


@pytest.mark.parametrize("change, start, duration", [(0.0, 0.0, 0.0), (math.pi, 0.2, 0.3), (-math.pi / 2, 0.2, 0.0)],
                         ids=["constant", "ramp", "step"])
def test_capstan_wrap_schedule(change, start, duration):
    mu_s, wrap = 0.1, math.pi
    p = capstan.CapstanParams(friction_coefficient=mu_s, wrap_rad=wrap, wrap_change_rad=change,
                              change_start_s=start, change_duration_s=duration)
    times = [0.0, 0.1, start - 1e-9, start + 1e-9, 0.3, 0.35, 0.499, 0.5 + 1e-9, 0.8, 2.0]
    for t in times:
        theta = _np_wrap(t, wrap, change, start, duration)
        # affine in t: a few eps of Theta (~3 rad)
        np.testing.assert_allclose(float(capstan.wrap_angle(p, t)), theta, rtol=0, atol=8 * EPS * 2 * math.pi)
        y = float(capstan.STAGE.output(p, (), 1.5, _ctx(t=t, alpha_dot=-1.0)))  # moving back: exp(+mu Theta)
        np.testing.assert_allclose(y, 1.5 * math.exp(mu_s * theta), rtol=1e-14)
    if change:  # the schedule did change Theta: the test can tell a schedule from a constant
        assert abs(float(capstan.wrap_angle(p, 2.0)) - wrap) == pytest.approx(abs(change))


def _np_received_forces(t, alpha, rate, h, friction):
    """The force the plant received over each step, from its semi-implicit Euler update
    rate_{k+1} = rate_k + h (F_k - friction_k - C rate_k - G) / M (one plant step per sample)."""
    m, big_l, e, d = 0.01, 0.15, 500.0, 0.003
    k_g = 5 * math.pi * e * d**4 / (64 * big_l)
    a, r = alpha[:-1], rate[:-1]
    inertia = m * big_l**2 / (3 * a**2)
    coriolis = -m * big_l**2 * r / (3 * a**3)
    return inertia * (rate[1:] - r) / h + coriolis * r + k_g * a + friction(t[:-1])


def test_capstan_ratio_in_a_rollout_each_way():
    mu_s, wrap, v_eps = 0.1, math.pi, 1e-3
    params = channel_models.default_params()._replace(
        sheath=capstan.CapstanParams(friction_coefficient=mu_s, wrap_rad=wrap, smoothing_rate_rad_s=v_eps))
    preset = ChannelPreset("capstan", "capstan only", ("capstan",), params)
    cfg, p = tj.build("tracking_step", "afsmc", Settings(1e-5, 1e-5), final_time_s=0.02, record_every=1, channel=preset)
    res = tj.simulate(cfg, p)
    assert int(res.status) == 0
    tr = res.trajectory
    t, alpha, rate, mu = (np.asarray(x) for x in (tr.t, tr.alpha, tr.alpha_dot, tr.mu))
    received = _np_received_forces(t, alpha, rate, 1e-5, np.sin)
    # the plant received gain * mu_k (gain 1) through the capstan at the step's start state
    ratio = received / mu[:-1]
    r0, m0 = rate[:-1], mu[:-1]
    steady = (np.abs(r0) > 50 * v_eps) & (np.abs(m0) > 5e-3)  # tanh(50) = 1 in float64
    pulls = steady & (m0 * r0 > 0)
    back = steady & (m0 * r0 < 0)
    assert pulls.sum() > 100 and back.sum() > 100, (pulls.sum(), back.sum())
    # the force is recovered from a difference of rates: round-off eps |rate| M / h ~ 1e-13 N
    # over forces >= 5e-3 N, i.e. ~1e-10 relative; 1e-8 is well below the 37 % the capstan makes
    np.testing.assert_allclose(ratio[pulls], math.exp(-mu_s * wrap), rtol=1e-8)
    np.testing.assert_allclose(ratio[back], math.exp(mu_s * wrap), rtol=1e-8)


# ---------------------------------------------------------------------------------------------
# 5. actuator


def _np_rate_limited_lag(u0, target, t, tau, r):
    """The exact solution of u_dot = clip((target - u) / tau, -r, r), written out: a ramp at r
    until |target - u| = r tau, then the exponential."""
    gap = target - u0
    s = math.copysign(1.0, gap)
    t1 = max(abs(gap) / r - tau, 0.0) if r > 0 else 0.0
    if t <= t1:
        return u0 + s * r * t
    start = target - s * r * tau if t1 > 0 else u0
    return target + (start - target) * math.exp(-(t - t1) / tau)


def _np_integrate_rate(rate_fn, u0, command, t_end, steps):
    """u(t) by classical RK4 on u_dot = rate_fn(u, command) with ``steps`` steps; every step's u."""
    h = t_end / steps
    u, us = u0, [u0]
    for _ in range(steps):
        k1 = rate_fn(u, command)
        k2 = rate_fn(u + h / 2 * k1, command)
        k3 = rate_fn(u + h / 2 * k2, command)
        k4 = rate_fn(u + h * k3, command)
        u = u + h * (k1 + 2 * k2 + 2 * k3 + k4) / 6
        us.append(u)
    return np.array(us)


def _stage_rate(p):
    """actuator.rate as a float function of (u, command)."""
    fn = jax.jit(lambda u, c: actuator.STAGE.rate(p, actuator.ActuatorState(u), c, _CTX).u)
    return lambda u, c: float(fn(u, c))


def test_actuator_lag_step_response_and_saturation():
    tau = 2e-3
    times = np.linspace(0.0, 10 * tau, 41)
    p = actuator.ActuatorParams(time_constant_s=tau)
    u = np.asarray(actuator.lagged(p, 0.0, 2.0, jnp.asarray(times)))
    # exp and one product: a few eps of the 2 N target
    np.testing.assert_allclose(u, 2.0 * (1 - np.exp(-times / tau)), rtol=0, atol=8 * EPS * 2.0)
    state0 = actuator.STAGE.init(p, 2.0)
    assert float(state0.u) == 0.0  # at rest before the first command
    y = float(actuator.STAGE.output(p, state0, 2.0, _ctx(elapsed=tau)))
    np.testing.assert_allclose(y, 2.0 * (1 - math.exp(-1.0)), rtol=1e-15)

    # a command above the limit: the drive approaches u_max and never passes it
    sat = actuator.ActuatorParams(time_constant_s=tau, force_limit_N=3.0)
    for command in (5.0, -5.0):
        u = np.asarray(actuator.lagged(sat, 0.0, float(actuator.saturate(sat, command)), jnp.asarray(times)))
        np.testing.assert_allclose(u, math.copysign(3.0, command) * (1 - np.exp(-times / tau)), rtol=0,
                                   atol=8 * EPS * 3.0)
        # held command over many advances (the loop's use): the state composes exactly and is bounded
        state = actuator.ActuatorState(jnp.asarray(0.0))
        step = jax.jit(lambda s, c: actuator.STAGE.advance(sat, s, c, _ctx(elapsed=tau / 20)))
        path = []
        for _ in range(400):
            state = step(state, command)
            path.append(float(state.u))
        path = np.array(path)
        assert np.all(np.abs(path) <= 3.0)
        assert abs(path[-1]) > 3.0 * (1 - 1e-8)  # it did reach the limit (20 tau)
        # 400 compositions of the exact solution: ~400 eps of 3 N of round-off
        np.testing.assert_allclose(path, math.copysign(3.0, command) * (1 - np.exp(-np.arange(1, 401) * tau / 20 / tau)),
                                   rtol=0, atol=1e-12 * 3.0)
    # no lag: u = sat(command) at once; no limit: the command
    assert float(actuator.STAGE.output(actuator.ActuatorParams(force_limit_N=3.0), state0, 5.0, _ctx(elapsed=0.0))) == 3.0
    assert float(actuator.STAGE.output(actuator.ActuatorParams(), state0, 5.0, _ctx(elapsed=0.0))) == 5.0


@pytest.mark.parametrize("u0, target", [(0.0, 2.0), (1.0, -1.5), (0.0, 0.3)])
def test_actuator_rate_limited_ramp_then_exponential(u0, target):
    tau, r = 1e-3, 500.0  # r tau = 0.5 N: the first two cases ramp first, the third never does
    p = actuator.ActuatorParams(time_constant_s=tau, rate_limit_N_s=r)
    t_end = abs(target - u0) / r + 8 * tau
    times = np.linspace(0.0, t_end, 201)
    u = np.asarray(actuator.lagged(p, u0, target, jnp.asarray(times)))
    ref = np.array([_np_rate_limited_lag(u0, target, x, tau, r) for x in times])
    # a ramp (one product) and an exponential: a few eps of the force scale
    scale = max(abs(u0), abs(target))
    np.testing.assert_allclose(u, ref, rtol=0, atol=16 * EPS * scale)
    # the slope is r exactly while |gap| > r tau
    ramp = np.abs(target - ref) > r * tau + 1e-9
    if abs(target - u0) > r * tau:
        assert ramp.sum() > 20
        slopes = np.diff(u)[ramp[1:] & ramp[:-1]] / np.diff(times)[0]
        np.testing.assert_allclose(np.abs(slopes), r, rtol=1e-9)  # differences of ~1e-3 N: 1e-12 N round-off
    else:
        assert not ramp.any()

    # the rate law the continuous loops integrate, by fine RK4 in NumPy, agrees with the exact lag
    steps = 4000
    us = _np_integrate_rate(_stage_rate(p), u0, target, t_end, steps)
    exact = np.array([_np_rate_limited_lag(u0, target, i * t_end / steps, tau, r) for i in range(steps + 1)])
    # RK4 at h <= tau / 300 is ~1e-13 accurate on the smooth parts; the step that straddles the
    # switch from ramp to exponential (a kink in u_dot) is only second order there, O(h^2 r / tau)
    # at most (measured 4e-8 of the force scale). 1e-6 of the scale is above that and far below
    # what a wrong ramp or time constant would make (>= 1e-2)
    np.testing.assert_allclose(us, exact, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(np.asarray(actuator.lagged(p, u0, target, jnp.asarray(t_end))), exact[-1],
                               rtol=0, atol=1e-6 * scale)


def test_actuator_rate_law_saturates_and_matches_the_lag():
    tau, u_max = 1e-3, 3.0
    p = actuator.ActuatorParams(time_constant_s=tau, force_limit_N=u_max)
    us = _np_integrate_rate(_stage_rate(p), 0.0, 7.0, 10 * tau, 1000)  # h = tau / 100
    assert np.all(np.abs(us) <= u_max)
    exact = u_max * (1 - np.exp(-np.linspace(0.0, 10 * tau, 1001) / tau))
    # RK4 on a smooth linear ODE at h = tau / 100: (h / tau)^4 / 120 per tau ~ 1e-10 of u_max
    np.testing.assert_allclose(us, exact, rtol=0, atol=1e-9 * u_max)
    assert float(actuator.STAGE.rate(actuator.ActuatorParams(), actuator.ActuatorState(1.0), 5.0, _CTX).u) == 0.0


# ---------------------------------------------------------------------------------------------
# 6. sensing: which sample the controller sees


_SENSING_TF = 5e-4  # 50 samples: the TDE loop with latency goes unstable soon after (a property
# of the loop, z^(l+1) - z^l + 1: the friction estimate subtracts a delayed acceleration)


def _sensing_build(accel="ideal", longest=3):
    preset = ChannelPreset("sensing", "sensing only", ("sensing",),
                           channel_models.default_params()._replace(sensing=SensingParams(1, longest)))
    return tj.build("tracking_step", "afsmc", Settings(1e-5, 1e-5, accel_measurement=accel),
                    final_time_s=_SENSING_TF, record_every=1, channel=preset)


@pytest.mark.parametrize("period, latency", [(1, 0), (1, 3), (2, 0), (3, 1), (3, 2), (4, 1), (2, 3)])
def test_sensing_sample_and_latency_alignment(period, latency):
    """With the ``ideal`` acceleration the friction estimate is an exact record of which sample the
    controller saw: F_hat_k = mu_{k-1} - (M a + C a_dot + G)(sample j) with a the plant's
    acceleration at j under the force received over the period before j (gain mu_{j-1}), so
    F_hat_k = mu_{k-1} - mu_{j-1} + F_f(t_j); before sample 0 the sensor reads the tip at rest at
    alpha(0): F_hat_k = mu_{k-1} - G(alpha(0)). The claim: j = k - (k mod N_s) - l."""
    cfg, p = _sensing_build()
    assert cfg.max_latency_steps == 3
    p = p._replace(channel=p.channel._replace(sensing=SensingParams(period, latency)))
    res = tj.simulate(cfg, p)
    assert int(res.status) == 0
    tr = res.trajectory
    t, mu, f_hat = np.asarray(tr.t), np.asarray(tr.mu), np.asarray(tr.friction_estimate)
    n = len(t)
    k_g_alpha0 = 5 * math.pi * 500.0 * 0.003**4 / (64 * 0.15) * 5.0 * DEG
    mu_before = np.concatenate([[0.0], mu[:-1]])  # mu_{k-1}, 0 before the first

    def predicted(j_of_k):
        """F_hat_k if the controller saw sample j_of_k(k) (NaN where that is in the future)."""
        out = np.full(n, np.nan)
        for k in range(n):
            j = j_of_k(k)
            if j <= k:
                out[k] = mu_before[k] - (mu_before[j] - math.sin(t[j]) if j >= 0 else k_g_alpha0)
        return out

    claim = predicted(lambda k: k - k % period - latency)
    # the identity cancels M a against forces of up to ~|mu| + 1 N: a few eps of that
    scale = 1.0 + np.abs(mu).max()
    np.testing.assert_allclose(f_hat, claim, rtol=0, atol=1e-13 * scale)
    # and it tells neighbouring hypotheses apart (the test can fail): one sample later, or no hold
    for wrong in (lambda k: k - k % period - latency + 1, lambda k: k - k % period - latency - 1):
        miss = np.abs(f_hat - predicted(wrong))
        if np.isfinite(miss).any():  # (no latency: one sample later is the future, never seen)
            assert np.nanmax(miss) > 1e-6
    if period > 1:
        assert np.nanmax(np.abs(f_hat - predicted(lambda k: k - latency))) > 1e-6


@pytest.mark.parametrize("period, latency, accel", [(2, 1, "ideal"), (1, 1, "ideal"), (3, 0, "backward_difference"),
                                                    (1, 1, "backward_difference")])
def test_sensing_loop_matches_numpy(period, latency, accel):
    cfg, p = _sensing_build(accel)
    p = p._replace(channel=p.channel._replace(sensing=SensingParams(period, latency)))
    res = tj.simulate(cfg, p)
    assert int(res.status) == 0
    tr = res.trajectory
    ref = ncr.afsmc_channel_rollout(tf=_SENSING_TF, sensing=(period, latency), accel_measurement=accel)
    # same algorithm and discretisation: round-off only over 50 samples (the loop is still stable
    # there: a 1-ulp change of alpha(0) moves the reference by < 1e-13)
    np.testing.assert_allclose(np.asarray(tr.t), ref["t"], rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(tr.alpha) / DEG, ref["alpha"] / DEG, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(tr.mu), ref["mu"], rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(tr.friction_estimate), ref["f_hat"], rtol=0, atol=1e-7)
    # without the sensing stage the reference differs: the stage matters over this horizon
    plain = ncr.afsmc_channel_rollout(tf=_SENSING_TF, accel_measurement=accel)
    assert np.abs(plain["mu"] - ref["mu"]).max() > 1e-4


# ---------------------------------------------------------------------------------------------
# 7. the proposed controller through delay, actuator lag, saturation, (capstan,) play


_LOOP_CASES = {
    # 0.5 s; the delay line is in the program (max_delay_steps = 1) at delay 0: with the TDE a
    # one-sample delay makes the loop chatter on the saturation after ~0.1 s, where round-off
    # is amplified (a 1-ulp change of alpha(0) moves the NumPy loop by 1e-4 deg)
    "lag_saturation_play": dict(tf=0.5, delay=0, capstan=False),
    # 0.05 s with one sample of delay and the sheath
    "delay_lag_saturation_capstan_play": dict(tf=0.05, delay=1, capstan=True),
}


@pytest.mark.parametrize("case", list(_LOOP_CASES))
def test_afsmc_through_the_channel_matches_numpy(case):
    spec = _LOOP_CASES[case]
    tau, u_max, w, offset = 2e-5, 4.0, 0.02, 1.0
    mu_s, wrap, v_eps = 0.1, math.pi, 1e-3
    # The values: the step asks ~5.6 N at once (4.6 N with F_f = sin t, + 1 N of offset), so the
    # 4 N limit binds for the first ~200 samples; tau = 2 T; the play's 0.04 N band is crossed in
    # the transient. The 1 N friction offset keeps the force away from 0 afterwards: at F_f = sin t
    # the command hovers in the play's band, a limit cycle of the TDE loop in which round-off
    # grows by e every ~20 samples (checked on the NumPy loop alone), so no two implementations
    # could agree there.
    stages = ("actuator", "capstan", "play") if spec["capstan"] else ("actuator", "play")
    params = channel_models.default_params()._replace(
        actuator=actuator.ActuatorParams(time_constant_s=tau, force_limit_N=u_max),
        sheath=capstan.CapstanParams(friction_coefficient=mu_s, wrap_rad=wrap, smoothing_rate_rad_s=v_eps),
        transmission=play.PlayParams(half_width_N=w))
    preset = ChannelPreset(case, case, stages, params, delay_steps=1)
    cfg, p = tj.build("tracking_step", "afsmc", Settings(1e-5, 1e-5), final_time_s=spec["tf"], record_every=1,
                      channel=preset, friction_params=SinusoidParams(offset=offset))
    assert cfg.max_delay_steps == 1
    p = p._replace(actuator=p.actuator._replace(delay_steps=spec["delay"]))
    res = tj.simulate(cfg, p)
    assert int(res.status) == 0
    tr = res.trajectory
    ref = ncr.afsmc_channel_rollout(tf=spec["tf"], delay_steps=spec["delay"], tau=tau, u_max=u_max, play_width=w,
                                    capstan_params=(mu_s, wrap, v_eps) if spec["capstan"] else None,
                                    friction_offset=offset)
    # the stages matter: the limit binds, the play crosses its band both ways
    assert np.sum(np.abs(ref["mu"]) > u_max) > 50
    if not spec["capstan"]:
        slack = ref["received"] - ref["u"]
        assert slack.min() < -0.99 * w and slack.max() > 0.99 * w
    # Same algorithm and discretisation in both: round-off only. Stated: 1e-9 deg on alpha (range
    # 15 deg) and 1e-7 N on mu (which winds up to ~100-400 N behind the limit: 1e-9 relative);
    # measured ~1e-15 deg and ~1e-11 N.
    np.testing.assert_allclose(np.asarray(tr.t), ref["t"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(tr.alpha) / DEG, ref["alpha"] / DEG, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(tr.alpha_dot), ref["rate"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(tr.mu), ref["mu"], rtol=0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(tr.friction_estimate), ref["f_hat"], rtol=0, atol=1e-7)
