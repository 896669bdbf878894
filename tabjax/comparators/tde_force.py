"""Force-measuring time-delay estimate: the proposed controller (paper eq. 6-20) whose friction
estimate pairs the measured acceleration with the drive force a load cell measured, at the same
sample, instead of the command mu_c[k - 1].

Written on tabjax's public extension API only (``import tabjax``): it wraps the proposed
controller, ``tabjax.get_controller("afsmc")``, and changes one input of its step.

Behind a drive with lag tau_a (and a computation delay d) the force that produced the
acceleration measured at sample k is not mu_c[k - 1] but the drive's output u(t_k), which the
loop measures (``Measurement.drive_force``: after the actuator stage, before the sheath, sampled
with the tip sensing's period and latency, or the force-sensing stage's own). This law uses

    F_hat = u_meas[k] - M_bar alpha_ddot - C_bar alpha_dot - G_bar

so with an exact sensor aligned with the tip's (the default), the ideal acceleration and the
nominal model, F_hat is the friction at the sample (plus whatever the sheath and the
transmission take, which the load cell does not see), whatever tau_a and d. Everything else is
the proposed controller's step (eq. 18-20). At tau_a = 0 and d = 0 the measured force is
mu_c[k - 1] itself and the law is the proposed controller operation for operation. It needs the
actuator stage (a sampled loop whose channel names it): without it there is nothing to measure,
and the validation refuses the rollout.

What remains: the sampled sliding loop through the drive (docs/comparators.md, "Drive-aware
TDE"): with the estimate exact, s[k + 1] = s[k] - (T / M) (gamma v[k] + (1 - gamma) w[k - d]),
v[k + 1] = beta v[k] + (1 - beta) w[k - d], w = (a + b / Delta) s, beta = exp(-T / tau_a),
gamma = tau_a (1 - beta) / T; its characteristic polynomial
(z - 1)(z - beta) z^d + g (gamma (1 - beta) + (1 - gamma)(z - beta)), g = (a + b / Delta) T / M,
is stable for all tau_a where g (d + 1/2) < 1 (roughly; the exact region is the polynomial's).

Default gains: those of the delay-aware TDE (the paper's a, b, c, L and fuzzy sets, Delta =
1.0 rad/s), for the same reason: g = 0.23 at 20 deg for T = 2e-5 s.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import tabjax

AFSMC = tabjax.get_controller("afsmc")
_PAPER = AFSMC.gains_type()


class ForceTDEGains(NamedTuple):
    """The proposed controller's gains: a [N s/rad], b [N], c [1/s], L, boundary_layer Delta
    [rad/s] (1.0 here, the delay-aware TDE's), fuzzy sets."""

    a: float = _PAPER.a
    b: float = _PAPER.b
    c: float = _PAPER.c
    L: float = _PAPER.L
    boundary_layer: float = 1.0
    fuzzy: Any = _PAPER.fuzzy


def afsmc_gains(gains: ForceTDEGains):
    """The proposed controller's gains within ``gains``."""
    return AFSMC.gains_type(**{f: getattr(gains, f) for f in AFSMC.gains_type._fields})


def init(gains: ForceTDEGains, nominal):
    """The proposed controller's own state (theta = 0, no previous input): its mu_prev is kept
    but unused, the measured force takes its place in the step."""
    return AFSMC.init(afsmc_gains(gains), nominal)


def step(gains: ForceTDEGains, nominal, state, meas, ref, period_s):
    """One control sample: the proposed controller's step with mu_prev replaced by the measured
    drive force. Returns (new state, mu [N], F_hat [N])."""
    return AFSMC.step(afsmc_gains(gains), nominal, state._replace(mu_prev=meas.drive_force), meas, ref, period_s)


def diagnostics(gains: ForceTDEGains, nominal, state, meas, ref) -> dict:
    """The proposed controller's Lyapunov quantities (they do not depend on the estimate's pairing)."""
    return AFSMC.diagnostics(afsmc_gains(gains), nominal, state, meas, ref)


CONTROLLER = tabjax.Controller(
    name="tde_force",
    description="the proposed controller with eq. 16 paired with the drive force a load cell measures",
    gains_type=ForceTDEGains,
    prepare=tabjax.identity_prepare,
    init=init,
    step=step,
    estimates_friction=True,
    diagnostics=diagnostics,
    settings=dict(control_period_s=1e-5, plant_step_s=1e-5),  # the proposed controller's converged period
    requires=("actuator",),
)
