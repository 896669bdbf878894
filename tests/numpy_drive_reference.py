"""An independent float64 NumPy reference of the drive-aware time-delay estimates
(docs/comparators.md, "Drive-aware TDE"): the sampled proposed-controller loop of
tests/numpy_channel_reference.py (delay, actuator, gain, play, sensing) with eq. 16's
mu_c[k - 1] replaced by

- ``estimate="force"``: the drive's force (the actuator's output times its gain) at the end of
  the last period, recorded at every sample and measured like the tip (every N_s samples, of l
  samples ago; 0 before sample 0) or, with ``force_sensing = (N_f, l_f)``, by its own period
  and latency;
- ``estimate="model"``: a nominal drive run on the command history,
  u_hat[k] = beta_hat u_hat[k - 1] + (1 - beta_hat) sat_hat(mu_c[k - 1 - d_hat]),
  beta_hat = exp(-T / tau_hat) (tau_hat = 0: u_hat[k] = sat_hat(...)), u_hat = 0 and mu_c = 0
  before the first command;
- ``estimate="command"``: mu_c[k - 1], the proposed controller.

It imports nothing of tabjax: the plant and the law are those of tests/numpy_reference.py, the
channel that of tests/numpy_channel_reference.py, the estimates are written from the docs.
"""
from __future__ import annotations

import math

import numpy as np

from numpy_channel_reference import lag_exact, play, saturate
from numpy_reference import DEG, accel, afsmc_law


def drive_tde_rollout(estimate, tf=0.02, period=1e-5, substeps=1, delay_steps=0, tau=0.0, u_max=0.0,
                      actuator_gain=1.0, play_width=None, sensing=None, force_sensing=None, friction_amplitude=1.0,
                      friction_offset=0.0, tau_hat=0.0, d_hat=0, u_max_hat=0.0, target_deg=20.0, alpha0_deg=5.0,
                      a=5.0, b=2.0, c=2.0, gain_l=2.0, delta=1.0):
    """Rollout on the step experiment with F_f = friction_amplitude sin t + friction_offset [N]
    through a computation delay, the actuator (lag tau, limit u_max, no rate limit), the gain,
    an optional play of half-width ``play_width`` and optional tip sensing (N_s, l), ideal
    acceleration. Returns arrays over the samples: alpha [rad], mu, f_hat, friction [N]."""
    n = int(round(tf / period))
    h = period / substeps
    alpha0 = alpha0_deg * DEG
    alpha, rate = alpha0, 0.0
    target = target_deg * DEG
    theta = np.zeros((5, 5))
    mu_prev, received_prev, drive_prev = 0.0, 0.0, 0.0
    commands, truth, forces = [], [], []
    u_act, mu_p, model = 0.0, 0.0, 0.0
    held = (alpha0, 0.0, 0.0)
    held_force = 0.0
    out = {key: [] for key in ("alpha", "mu", "f_hat", "friction")}

    def friction_at(tt):
        return friction_amplitude * math.sin(tt) + friction_offset

    def force_through(u, mem_play):
        us = actuator_gain * u
        return play(us, mem_play, play_width) if play_width is not None else us

    for k in range(n):
        t = k * period
        friction = friction_at(t)
        true_acc = accel(alpha, rate, received_prev, friction)
        truth.append((alpha, rate, true_acc))
        forces.append(drive_prev)
        if sensing is not None:
            every, latency = sensing
            j = k - latency
            seen = truth[j] if j >= 0 else (alpha0, 0.0, 0.0)
            if k % every == 0:
                held = seen
            alpha_m, rate_m, acc_meas = held
        else:
            alpha_m, rate_m, acc_meas = alpha, rate, true_acc
        f_every, f_latency = force_sensing or sensing or (1, 0)
        if k % f_every == 0:
            held_force = forces[k - f_latency] if k - f_latency >= 0 else 0.0
        if estimate == "force":
            paired = held_force
        elif estimate == "model":
            caused = commands[k - 1 - d_hat] if k - 1 - d_hat >= 0 else 0.0
            goal = saturate(caused, u_max_hat)
            model = math.exp(-period / tau_hat) * model + (1 - math.exp(-period / tau_hat)) * goal if tau_hat > 0 else goal
            paired = model
        else:
            paired = mu_prev
        mu, f_hat, theta = afsmc_law(theta, paired, alpha_m, rate_m, acc_meas, target, period, a, b, c, gain_l, delta)
        commands.append(mu)
        command = commands[k - delay_steps] if k >= delay_steps else 0.0
        target_u = saturate(command, u_max)
        if k == 0:  # the channel's memory from the first command: u(0) = 0, mu_p(0) = its first input
            u_act = 0.0
            mu_p = actuator_gain * lag_exact(u_act, target_u, 0.0, tau, 0.0)
        for i in range(substeps):
            t_step = t + i * h
            force = force_through(lag_exact(u_act, target_u, 0.0, tau, 0.0), mu_p)
            rate = rate + h * accel(alpha, rate, force, friction_at(t_step))
            alpha = alpha + h * rate
            u_act = lag_exact(u_act, target_u, h, tau, 0.0)
            mu_p = force_through(u_act, mu_p)
        drive_prev = actuator_gain * lag_exact(u_act, target_u, 0.0, tau, 0.0)
        received_prev = force_through(lag_exact(u_act, target_u, 0.0, tau, 0.0), mu_p)
        for key, v in zip(out, (truth[k][0], mu, f_hat, friction)):
            out[key].append(v)
        mu_prev = mu
    return {key: np.array(v) for key, v in out.items()}
