"""Classical margins of the linear comparators on the plant linearised at rest.

At an angle alpha* with alpha_dot = 0 the plant from mu to alpha is P(s) = 1 / (M* s^2 + k_G)
(C alpha_dot is second order, G = k_G alpha). With e = alpha_d - alpha the controllers are

    PID:  C(s) = Kp + Ki / s + Kd s
    SMPI: C(s) = (Ksp + Ksi / s)(s + c)           (s_surface = e_dot + c e)
    LQR:  C(s) = K_e + K_e_dot s

and the loop L(s) = C(s) P(s) is closed with unit negative feedback. The plant's poles sit on
the imaginary axis (+-j sqrt(k_G / M*), 0.0026 rad/s at E = 500 Pa), where the phase of L jumps
by 180 deg, so the gain margins are not read off phase crossovers but from the closed loop
itself: the loop-gain factors k above and below 1 at which den + k num first has a root with
Re >= 0. Phase margin: the smallest 180 deg + arg L over the gain crossovers |L| = 1; delay
margin: the smallest phase margin [rad] / crossover frequency; symmetric disk margin
alpha = 1 / max_w |(1 - L) / (2 (1 + L))| (Seiler, Packard, Gahinet 2020), with the gain interval
[(1 - alpha/2) / (1 + alpha/2), (1 + alpha/2) / (1 - alpha/2)] and phase 2 atan(alpha / 2).
"""
from __future__ import annotations

import math

import numpy as np

from tabjax.model import plant
from tabjax.model.controllers.lqr import LQRGains, riccati_gain
from tabjax.model.plant import PlantParams

LINEAR_CONTROLLERS = ("pid", "smpi", "lqr")


def loop_polynomials(controller: str, gains, model: PlantParams, angle_rad: float):
    """(numerator, denominator) coefficients of L(s), highest power first."""
    m_star = float(plant.inertia(model, angle_rad))
    k_g = float(plant.elastic_stiffness(model))
    den_plant = np.array([m_star, 0.0, k_g])
    if controller == "pid":
        num = np.array([gains.kd, gains.kp, gains.ki])
        den = np.polymul(den_plant, [1.0, 0.0])
    elif controller == "smpi":
        num = np.polymul([gains.ksp, gains.ksi], [1.0, gains.c])
        den = np.polymul(den_plant, [1.0, 0.0])
    elif controller == "lqr":
        fb = riccati_gain(gains if isinstance(gains, LQRGains) else LQRGains(), model)
        num = np.array([float(fb.k_e_dot), float(fb.k_e)])
        den = den_plant
    else:
        raise ValueError(f"controller: linear margins exist for {', '.join(LINEAR_CONTROLLERS)}, not {controller!r}")
    return np.asarray(num, float), np.asarray(den, float)


def frequency_response(num, den, w):
    """L(j w)."""
    s = 1j * np.asarray(w, float)
    return np.polyval(num, s) / np.polyval(den, s)


def _refine(fun, lo, hi, iterations=200):
    """Bisection on a sign change of fun between lo and hi, in log scale."""
    a, b = math.log(lo), math.log(hi)
    fa = fun(math.exp(a))
    for _ in range(iterations):
        m = 0.5 * (a + b)
        fm = fun(math.exp(m))
        if (fm > 0) == (fa > 0):
            a, fa = m, fm
        else:
            b = m
    return math.exp(0.5 * (a + b))


def closed_loop_stable(num, den, k: float) -> bool:
    """All roots of den + k num in the open left half-plane."""
    char = np.polyadd(den, k * np.asarray(num))
    return bool(np.all(np.roots(char).real < 0))


def _gain_boundary(num, den, direction: float, limit: float = 1e12, points: int = 241):
    """The first loop-gain factor (from 1 towards ``limit`` or 1/``limit``) that destabilises the
    loop, refined by bisection; inf (up) or 0 (down) if none in range."""
    ks = np.geomspace(1.0, limit if direction > 0 else 1.0 / limit, points)[1:]
    previous = 1.0
    for k in ks:
        if not closed_loop_stable(num, den, k):
            return _refine(lambda x: 1.0 if closed_loop_stable(num, den, x) else -1.0, previous, k, 80)
        previous = k
    return math.inf if direction > 0 else 0.0


def margins(num, den, w_min=1e-5, w_max=1e9, points=60001) -> dict:
    """Margins of the loop num/den: gain margins up and down (the loop-gain factors at which the
    closed loop loses stability, from the characteristic polynomial den + k num: the loop is
    conditionally stable when the lower one is above 0), the phase margin [deg] and delay margin
    [s] over every gain crossover |L(jw)| = 1, and the symmetric disk margin."""
    out = {"nominal_stable": closed_loop_stable(num, den, 1.0)}
    out["gain_margin_upper"] = _gain_boundary(num, den, +1.0)
    out["gain_margin_lower"] = _gain_boundary(num, den, -1.0)
    w = np.geomspace(w_min, w_max, points)
    resp = frequency_response(num, den, w)
    mag = np.abs(resp)
    cross = np.nonzero(np.diff(np.sign(mag - 1.0)))[0]
    pms, wgs = [], []
    for i in cross:
        wc = _refine(lambda x: abs(frequency_response(num, den, x)) - 1.0, w[i], w[i + 1])
        ph = math.degrees(np.angle(frequency_response(num, den, wc)))
        pms.append((ph + 360.0) % 360.0 - 180.0)  # 180 + arg L, in (-180, 180]
        wgs.append(wc)
    if pms:
        k = int(np.argmin(pms))
        out["phase_margin_deg"], out["gain_crossover_rad_s"] = float(pms[k]), float(wgs[k])
        delays = [math.radians(p) / wc for p, wc in zip(pms, wgs) if p > 0]
        out["delay_margin_s"] = float(min(delays)) if len(delays) == len(pms) else 0.0
    else:
        out["phase_margin_deg"], out["gain_crossover_rad_s"], out["delay_margin_s"] = math.inf, None, math.inf
    peak = float(np.max(np.abs((1.0 - resp) / (2.0 * (1.0 + resp)))))
    alpha = 1.0 / peak
    out["disk_margin_alpha"] = alpha
    out["disk_gain_interval"] = ([(1 - alpha / 2) / (1 + alpha / 2), (1 + alpha / 2) / (1 - alpha / 2)]
                                 if alpha < 2.0 else [0.0, math.inf])
    out["disk_phase_margin_deg"] = float(math.degrees(2 * math.atan(alpha / 2)))
    return out


def comparator_margins(controller: str, gains, model: PlantParams, angles_deg=(5.0, 12.5, 20.0)) -> dict:
    """{angle: margins} of one comparator on the plant linearised at each angle."""
    out = {}
    for angle in angles_deg:
        num, den = loop_polynomials(controller, gains, model, math.radians(angle))
        out[f"{angle:g}"] = margins(num, den)
    return out
