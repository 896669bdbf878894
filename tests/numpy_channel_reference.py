"""An independent float64 NumPy reference of the sampled AFSMC loop with the input channel
(docs/channel.md). It imports nothing of tabjax: the plant and the fuzzy basis are those of
tests/numpy_reference.py, the AFSMC loop follows its ``afsmc_rollout``, and the channel is written
from the specification.

The loop at sample k (t_k = k T), in the order the plant sees it:

1. **Sensing** (optional): the true (alpha, alpha_dot, alpha_ddot) of sample k is recorded, the
   plant's acceleration under the force it received over the last period. Every N_s samples
   (k mod N_s = 0) a new measurement is taken of the true state of sample k - l (before sample 0:
   alpha(0), alpha_dot(0) and an acceleration of 0, the tip at rest) and held until the next.
   The ``backward_difference`` acceleration is then (rate_m - previous held rate) / (N_s T), 0
   at k = 0. Without sensing the controller sees sample k itself.
2. The **controller** (eq. 6-20) gives mu_k; its friction estimate uses mu_{k-1}.
3. **Computation delay**: the command is mu_{k - d}, 0 for k < d.
4. **Actuator**: u is the exact solution of u_dot = clip((sat(mu_c) - u) / tau, -r, r) with the
   command held (sat = clip to +-u_max; tau = 0: u = sat(mu_c); u(0) = 0).
5. **Gain** k_a, then the **capstan** (optional): u_s = k_a u exp(-mu_s Theta(t) tanh(alpha_dot / v_eps) sign(u)).
6. **Play** (optional): mu_p = max(u_s - w, min(u_s + w, mu_p^-)), mu_p(0) = its first input.
7. The **plant**: ``substeps`` semi-implicit Euler steps of T / substeps. Each stage is evaluated
   at the start of each plant step (the state at the step start, the actuator's value there),
   and its memory is advanced at the end of the step with the state at the end (the actuator by
   its exact solution over the step, the play on the force it then passes on).

The force the plant received over the last period (the ``ideal`` acceleration's input) is the
channel's output at the end of that period.
"""
from __future__ import annotations

import math

import numpy as np

from numpy_reference import DEG, accel, afsmc_law  # the same plant and control law


def saturate(x, u_max):
    """clip(x, -u_max, u_max); x itself where u_max <= 0 (no limit)."""
    return min(u_max, max(-u_max, x)) if u_max > 0 else x


def lag_exact(u0, target, elapsed, tau, rate_limit):
    """u after ``elapsed`` from u0 under u_dot = clip((target - u) / tau, -r, r), target held.

    While |target - u| > r tau the limit binds and u ramps at r; it reaches |target - u| = r tau
    after t1 = |target - u0| / r - tau, then approaches the target as exp(-(t - t1) / tau)."""
    if tau <= 0:
        return target
    gap = target - u0
    if rate_limit > 0 and abs(gap) > rate_limit * tau:
        t1 = abs(gap) / rate_limit - tau
        s = math.copysign(1.0, gap)
        if elapsed <= t1:
            return u0 + s * rate_limit * elapsed
        return target - s * rate_limit * tau * math.exp(-(elapsed - t1) / tau)
    return target - gap * math.exp(-elapsed / tau)


def wrap_angle(t, wrap, change=0.0, start=0.0, duration=0.0):
    """Theta(t): ``wrap`` until ``start``, then a linear change by ``change`` over ``duration``
    (a step where duration = 0), then held."""
    if duration > 0:
        fraction = min(1.0, max(0.0, (t - start) / duration))
    else:
        fraction = 1.0 if t >= start else 0.0
    return wrap + change * fraction


def capstan(u, t, rate, mu_s, wrap, v_eps):
    sigma = math.tanh(rate / v_eps) * (1.0 if u > 0 else (-1.0 if u < 0 else 0.0))
    return u * math.exp(-mu_s * wrap_angle(t, wrap) * sigma)


def play(u, previous, w):
    return max(u - w, min(u + w, previous))


def afsmc_channel_rollout(tf=0.5, period=1e-5, substeps=1, delay_steps=0, tau=0.0, u_max=0.0, rate_limit=0.0,
                          actuator_gain=1.0, capstan_params=None, play_width=None, sensing=None,
                          accel_measurement="ideal", friction_offset=0.0, target_deg=20.0, alpha0_deg=5.0,
                          a=5.0, b=2.0, c=2.0, gain_l=2.0, delta=0.1):
    """Rollout of the proposed controller on the step experiment with F_f = sin t + ``friction_offset``
    [N] through the channel described in the module docstring. ``capstan_params``: None (no sheath stage) or
    (mu_s, Theta [rad], v_eps [rad/s]) with a constant wrap; ``play_width``: None (no play) or w [N];
    ``sensing``: None (no sensing stage) or (N_s, l). ``tau`` = 0 and ``u_max`` = 0 with
    ``rate_limit`` = 0 is an actuator that passes sat(mu_c) = mu_c: the same arithmetic as none.

    Returns a dict of arrays over the samples: t [s], alpha [rad], rate [rad/s] (the true state
    at the sample), mu (the controller's command) [N], f_hat [N], received (the channel's output
    at the end of the period that follows the sample) [N], u (the actuator's force then) [N]."""
    n = int(round(tf / period))
    h = period / substeps
    alpha0 = alpha0_deg * DEG
    alpha, rate = alpha0, 0.0
    target = target_deg * DEG
    theta = np.zeros((5, 5))
    mu_prev, received_prev = 0.0, 0.0
    commands = []
    u_act, mu_p = 0.0, 0.0
    truth = []
    held = (alpha0, 0.0, 0.0)
    rate_m_prev = 0.0
    out = {key: [] for key in ("t", "alpha", "rate", "mu", "f_hat", "received", "u")}

    def force_through(u, tt, rr, mem_play):
        """The force the plant receives for actuator force u at time tt, rate rr, play memory."""
        us = actuator_gain * u
        if capstan_params is not None:
            us = capstan(us, tt, rr, *capstan_params)
        if play_width is not None:
            us = play(us, mem_play, play_width)
        return us

    for k in range(n):
        t = k * period
        alpha_k, rate_k = alpha, rate
        friction = math.sin(t) + friction_offset
        true_acc = accel(alpha, rate, received_prev, friction)
        if sensing is not None:
            every, latency = sensing
            truth.append((alpha, rate, true_acc))
            j = k - latency
            seen = truth[j] if j >= 0 else (alpha0, 0.0, 0.0)
            if k % every == 0:
                if accel_measurement == "ideal":
                    acc_new = seen[2]
                else:
                    acc_new = (seen[1] - held[1]) / (every * period) if k > 0 else 0.0
                held = (seen[0], seen[1], acc_new)
            alpha_m, rate_m, acc_meas = held
        else:
            alpha_m, rate_m = alpha, rate
            if accel_measurement == "ideal":
                acc_meas = true_acc
            else:
                acc_meas = (rate_m - rate_m_prev) / period if k > 0 else 0.0
        mu, f_hat, theta = afsmc_law(theta, mu_prev, alpha_m, rate_m, acc_meas, target, period, a, b, c, gain_l, delta)
        commands.append(mu)
        command = commands[k - delay_steps] if k >= delay_steps else 0.0
        target_u = saturate(command, u_max)
        if k == 0:  # the channel's memory from the first command: u(0) = 0, mu_p(0) = its first input
            u_act = 0.0
            first = actuator_gain * lag_exact(u_act, target_u, 0.0, tau, rate_limit)
            if capstan_params is not None:
                first = capstan(first, t, rate, *capstan_params)
            mu_p = first
        for i in range(substeps):
            t_step = t + i * h
            u_start = lag_exact(u_act, target_u, 0.0, tau, rate_limit)
            force = force_through(u_start, t_step, rate, mu_p)
            rate = rate + h * accel(alpha, rate, force, math.sin(t_step) + friction_offset)
            alpha = alpha + h * rate
            # the memory at the step's end, with the state at the end
            u_act = lag_exact(u_act, target_u, h, tau, rate_limit)
            mu_p = force_through(u_act, t_step + h, rate, mu_p)
        received = force_through(lag_exact(u_act, target_u, 0.0, tau, rate_limit), t + period, rate, mu_p)
        for key, v in (("t", t), ("alpha", alpha_k), ("rate", rate_k), ("mu", mu), ("f_hat", f_hat),
                       ("received", received), ("u", u_act)):
            out[key].append(v)
        mu_prev, received_prev, rate_m_prev = mu, received, rate_m
    result = {key: np.array(v) for key, v in out.items()}
    return result
