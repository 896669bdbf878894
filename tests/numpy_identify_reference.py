"""Robot logs made outside tabjax: a closed loop in plain NumPy that imports nothing of tabjax.

Written from docs/model.md and docs/channel.md alone. A PID at 1 kHz tracks a sum of two sines
from the noisy measured angle; its command passes a computation delay of ``delay`` samples (0
before the first command), a drive with first-order lag tau (advanced by its exact exponential
over each plant step, at rest before the first command), optionally the sheath's capstan gain
exp(-mu_s Theta tanh(a' / v_eps) sign(u)) (mu_s = 0 by default: none) and play of half-width w
(the play operator, its memory the last output, 0 at the start), into the Euler-Lagrange plant

    M(a) a'' + C(a, a') a' + G(a) = mu_p - F_f,   M = m L^2 / (3 a^2),  C = -m L^2 a' / (3 a^3),
    G = 5 pi E D^4 a / (64 L),
    F_f = (F_c + (F_s - F_c) exp(-(v / v_s)^2)) tanh(v / v_eps) + sigma2 v,

integrated by semi-implicit Euler (velocity first, then the angle with the new velocity) in
``substeps`` steps per period, the channel evaluated from its memory at each step's start and
its memory advanced at the step's end. Every array is over seeds: one call makes many logs.
"""
from __future__ import annotations

import math

import numpy as np

DEG = math.pi / 180.0
TRUTH = {"m": 0.012, "L": 0.15, "E": 500.0, "D": 0.003, "tau": 4e-3, "w": 0.02, "delay": 2,
         "coulomb": 0.05, "static": 0.08, "v_s": 0.2, "v_eps": 0.05, "viscous": 0.01,
         "mu_s": 0.0, "wrap": math.pi, "v_eps_s": 0.05}
GAINS = {"kp": 4.0, "ki": 20.0, "kd": 0.05}


def reference_deg(t, reversals: bool = True):
    """The tracked angle [deg]: 20 + 5 sin(pi t) + 2 sin(3.4 pi t), or without motion reversal
    a slow monotone ramp 14 + 1.2 t."""
    if not reversals:
        return 14.0 + 1.2 * t
    return 20.0 + 5.0 * np.sin(math.pi * t) + 2.0 * np.sin(3.4 * math.pi * t)


def sheath(truth, u, v):
    """The capstan: u exp(-mu_s Theta tanh(v / v_eps_s) sign(u)) (mu_s = 0: no sheath)."""
    return u * np.exp(-truth["mu_s"] * truth["wrap"] * np.tanh(v / truth["v_eps_s"]) * np.sign(u))


def friction(truth, v):
    g = truth["coulomb"] + (truth["static"] - truth["coulomb"]) * np.exp(-((v / truth["v_s"]) ** 2))
    return g * np.tanh(v / truth["v_eps"]) + truth["viscous"] * v


def accel(truth, a, v, u):
    ml = truth["m"] * truth["L"] ** 2
    k_g = 5 * math.pi * truth["E"] * truth["D"] ** 4 / (64 * truth["L"])
    return (u - friction(truth, v) + ml * v * v / (3 * a**3) - k_g * a) / (ml / (3 * a**2))


def closed_loop_logs(seeds, duration_s: float = 10.0, period_s: float = 1e-3, substeps: int = 10,
                     noise_deg: float = 0.02, truth: dict | None = None, reversals: bool = True) -> dict:
    """{t_s, command_N (seeds, n), angle_deg (seeds, n) measured, true_angle_deg}: one log per seed."""
    truth = {**TRUTH, **(truth or {})}
    seeds = list(seeds)
    s = len(seeds)
    n = int(round(duration_s / period_s))
    rngs = [np.random.default_rng(seed) for seed in seeds]
    noise = np.stack([r.standard_normal(n) for r in rngs]) * noise_deg
    t = np.arange(n) * period_s
    ref = reference_deg(t, reversals) * DEG
    h = period_s / substeps
    a = np.full(s, ref[0])
    v = np.zeros(s)
    u_drive = np.zeros(s)
    mu_p = np.zeros(s)
    integral = np.zeros(s)
    prev_meas = None
    delay = int(truth["delay"])
    commands = np.zeros((s, n))
    measured = np.zeros((s, n))
    true = np.zeros((s, n))
    decay = math.exp(-h / truth["tau"])
    for k in range(n):
        meas = a + noise[:, k] * DEG
        e = ref[k] - meas
        rate = np.zeros(s) if prev_meas is None else (meas - prev_meas) / period_s
        ref_rate = 0.0 if k == 0 else (ref[k] - ref[k - 1]) / period_s
        integral = integral + e * period_s
        mu = GAINS["kp"] * e + GAINS["ki"] * integral + GAINS["kd"] * (ref_rate - rate)
        prev_meas = meas
        commands[:, k], measured[:, k], true[:, k] = mu, meas / DEG, a / DEG
        cmd = commands[:, k - delay] if k >= delay else np.zeros(s)
        for _ in range(substeps):
            pulled = sheath(truth, u_drive, v)
            force = np.maximum(pulled - truth["w"], np.minimum(pulled + truth["w"], mu_p))
            v = v + h * accel(truth, a, v, force)
            a = a + h * v
            u_drive = cmd + (u_drive - cmd) * decay
            pulled = sheath(truth, u_drive, v)
            mu_p = np.maximum(pulled - truth["w"], np.minimum(pulled + truth["w"], mu_p))
    return {"t_s": t, "command_N": commands, "angle_deg": measured, "true_angle_deg": true}


def write_csv(path, log: dict, row: int = 0) -> None:
    """One seed's log as a CSV file with the columns t_s, command_N, angle_deg."""
    data = np.stack([log["t_s"], log["command_N"][row], log["angle_deg"][row]], axis=1)
    np.savetxt(path, data, delimiter=",", header="t_s,command_N,angle_deg", comments="", fmt="%.12g")
