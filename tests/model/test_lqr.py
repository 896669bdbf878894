"""LQR gain from the closed-form Riccati solution against SciPy's CARE solver."""
import math

import numpy as np
import pytest
from scipy.linalg import solve_continuous_are

from tabjax.model import plant
from tabjax.model.controllers.lqr import LQRGains, linearized_plant, riccati_gain
from tabjax.model.plant import PlantParams

DEG = math.pi / 180


@pytest.mark.parametrize("angle_deg,q_e,q_e_dot,r,modulus", [
    (20, 1, 20, 0.01, 500.0), (15, 1, 20, 0.01, 500.0), (17.5, 1, 20, 0.01, 500.0),
    (10, 3, 0.5, 1.0, 1e9), (40, 100, 1, 1e-4, 1e7),
])
def test_gain_matches_scipy_care(angle_deg, q_e, q_e_dot, r, modulus):
    nominal = PlantParams(E=modulus)
    gains = LQRGains(q_e=q_e, q_e_dot=q_e_dot, r=r, linearization_angle_rad=angle_deg * DEG)
    a0, b0 = (float(x) for x in linearized_plant(gains, nominal))
    m_star = float(plant.inertia(nominal, angle_deg * DEG))
    assert math.isclose(b0, -1 / m_star, rel_tol=1e-12)
    A = np.array([[0.0, 1.0], [a0, 0.0]])
    B = np.array([[0.0], [b0]])
    P = solve_continuous_are(A, B, np.diag([q_e, q_e_dot]), np.array([[r]]))
    k_scipy = -(np.linalg.solve(np.array([[r]]), B.T @ P)).ravel()  # mu = -K_lqr x = k x
    fb = riccati_gain(gains, nominal)
    np.testing.assert_allclose([float(fb.k_e), float(fb.k_e_dot)], k_scipy, rtol=1e-6)
    closed = A + B @ np.array([[float(fb.k_e), float(fb.k_e_dot)]])
    assert np.all(np.linalg.eigvals(closed).real < 0)


def test_paper_gain_values():
    fb = riccati_gain(LQRGains(), PlantParams())
    # nearly sqrt(q/r) because the elastic term is negligible at E = 500 Pa
    assert math.isclose(float(fb.k_e), 10.0, rel_tol=1e-3)
    assert math.isclose(float(fb.k_e_dot), math.sqrt(20 / 0.01), rel_tol=1e-3)
