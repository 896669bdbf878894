"""The rollout metrics, accumulated online in the scan carry (memory O(1) per rollout).

Every sample k (time t_k = k T, k = 0 .. n-1, T the control period, or the integration step of
continuous loops) contributes with weight T (left rectangle rule; exact for the zero-order-held
input). Angles are reported in degrees and times in seconds:

- iae = int |e| dt [deg s], ise = int e^2 dt [deg^2 s], itae = int t |e| dt [deg s^2];
- overshoot_deg (step references): max(0, max_t (alpha - target) sign(target - alpha(0)));
- settling_time_s: the time after which |e| stays within the band (0.3 deg): the last sample
  outside plus T; 0 if never outside; tf if outside at the last sample;
- final_error_deg: mean |e| over the last 2 s; max_error_after_3s_deg: max |e| for t >= 3 s;
- disturbance_peak_deg: max |e| on [t_d, t_d + 5 s]; disturbance_recovery_s: from t_d until
  |e| stays below 0.1 deg (0 if it never exceeds it, tf - t_d if it never recovers);
- effort = int mu^2 dt [N^2 s], max_abs_u [N], tv_u = sum_k |mu_k - mu_{k-1}| [N];
- chattering_power = sum_k T (mu_k - mu_{k-1})^2 / sum_k T [N^2], over the samples the rollout
  ran (a failed one stops at its failure): the time-averaged power of the input's sample-to-sample increment, 4 A^2 for a +-A chatter at the sample rate and ~0 for an
  input that is smooth on the scale of T (TV(u) counts slow swings too; this does not);
- max_tde_error = max |F_f - F_hat| [N] (controllers that estimate friction);
- settling_time_smooth_s (only with LoopConfig.smooth_settling): a differentiable surrogate of
  settling_time_s for gradient search, (1/beta) log((1/tf) sum_k T exp(beta (t_k + T) g_k)) with
  the soft gate g_k = sigmoid((|e_k| - band) / w): a soft maximum of the times at which |e| is
  outside the band, 0 if it never is. It is below the settling time by about log(beta tf)/beta
  (0.04 s at beta = 200/s, tf = 20 s) and is only a search objective; reports give the true one.

A rollout whose status is not ok is frozen at its failure (tabjax.sim._loop), so it never reaches
the end of its horizon. The metrics that describe the response to the horizon (UNREACHED:
overshoot, settling time, final error, late error, disturbance peak and recovery, the settling
surrogate) are NaN for it, never a value that reads as a good response; the others (iae, ise,
itae, effort, max_abs_u, tv_u, max_tde_error, chattering_power) are accumulated up to the failure
and keep that value (a lower bound of what the full horizon would give).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from tabjax._util.units import DEG, RAD_TO_DEG


METRIC_NAMES = (
    "iae", "ise", "itae", "overshoot_deg", "settling_time_s", "final_error_deg",
    "max_error_after_3s_deg", "disturbance_peak_deg", "disturbance_recovery_s",
    "effort", "max_abs_u", "tv_u", "max_tde_error", "chattering_power",
)
# NaN for a rollout that failed before its horizon (see the module docstring)
UNREACHED = ("overshoot_deg", "settling_time_s", "final_error_deg", "max_error_after_3s_deg",
             "disturbance_peak_deg", "disturbance_recovery_s", "settling_time_smooth_s")
STATUS_NAMES = ("ok", "diverged", "left_model", "nonfinite")
METRIC_UNITS = {
    "iae": "deg s", "ise": "deg^2 s", "itae": "deg s^2", "overshoot_deg": "deg", "settling_time_s": "s",
    "final_error_deg": "deg", "max_error_after_3s_deg": "deg", "disturbance_peak_deg": "deg",
    "disturbance_recovery_s": "s", "effort": "N^2 s", "max_abs_u": "N", "tv_u": "N", "max_tde_error": "N",
    "chattering_power": "N^2", "settling_time_smooth_s": "s",
}


class MetricSettings(NamedTuple):
    """settling_band_rad (0.3 deg), final_window_s (2 s), late_error_after_s (3 s),
    disturbance_window_s (5 s), recovery_band_rad (0.1 deg); for the Lyapunov diagnostics the
    reaching rate eta [rad/s^2] of s s_dot <= -eta |s| and the time after which the fuzzy
    residual and estimate error are taken (theta has converged), lyapunov_after_s [s]; for the
    settling-time surrogate its time resolution beta [1/s] and the band's soft width w [rad]."""

    settling_band_rad: float = 0.3 * DEG
    final_window_s: float = 2.0
    late_error_after_s: float = 3.0
    disturbance_window_s: float = 5.0
    recovery_band_rad: float = 0.1 * DEG
    reaching_rate_eta: float = 0.01
    lyapunov_after_s: float = 1.0
    smooth_settling_rate_1_s: float = 200.0
    smooth_settling_width_rad: float = 0.01 * DEG


SUMS = ("iae", "ise", "itae", "final_abs_sum", "effort", "tv_u", "du_power", "time_active")
# The sums accumulate in float64 whatever the rollout's dtype: a float32 sum of 1e6 small terms
# would drift by up to ~1e-2 relative. A float64 sum also costs less than a compensated float32
# (Kahan) sum: six carried values fewer and no compensation arithmetic (docs/performance.md).
SUM_DTYPE = jnp.float64


class Accumulator(NamedTuple):
    """Running sums (in SUM_DTYPE) and extrema (in the rollout's dtype); SI units: rad, s, N."""

    iae: Any
    ise: Any
    itae: Any
    signed_peak: Any
    last_outside_end: Any
    outside_now: Any
    final_abs_sum: Any
    final_count: Any
    max_error_late: Any
    disturbance_peak: Any
    last_above_end: Any
    above_now: Any
    effort: Any
    max_abs_u: Any
    tv_u: Any
    mu_last: Any
    max_tde_error: Any
    max_abs_rate: Any
    du_power: Any = 0.0       # sum T (mu_k - mu_{k-1})^2
    time_active: Any = 0.0    # sum T over the samples accumulated
    soft_settling: Any = 0.0  # log sum T exp(beta (t + T) g), updated only when asked for


def init(dtype) -> Accumulator:
    """All zeros (signed_peak starts at -inf so that any sample replaces it), in the rollout's dtype."""
    z = jnp.zeros((), dtype)
    fields = {name: z for name in Accumulator._fields}
    fields["signed_peak"] = jnp.full((), -jnp.inf, dtype)
    fields["outside_now"] = jnp.zeros((), bool)
    fields["above_now"] = jnp.zeros((), bool)
    fields["soft_settling"] = jnp.full((), -1e30, dtype)  # log 0, finite so that gradients stay finite
    for name in SUMS:
        fields[name] = jnp.zeros((), SUM_DTYPE)
    return Accumulator(**fields)


def update(acc: Accumulator, s: MetricSettings, active, t, dt, tf, e, overshoot_sign, alpha, target,
           mu, friction_error, disturbance_start, alpha_dot=0.0, smooth_settling: bool = False) -> Accumulator:
    """Add sample (t, e [rad], alpha [rad], mu [N], F_f - F_hat [N], alpha_dot [rad/s]) if
    ``active``; weight dt [s]. Each term is computed in the rollout's dtype and added in SUM_DTYPE."""
    w = jnp.where(active, dt, 0.0)
    abs_e = jnp.abs(e)
    pick = lambda new, old: jnp.where(active, new, old)
    outside = abs_e > s.settling_band_rad
    in_final = t >= tf - s.final_window_s
    late = t >= s.late_error_after_s
    in_dist = (t >= disturbance_start) & (t <= disturbance_start + s.disturbance_window_s)
    above = (abs_e >= s.recovery_band_rad) & (t >= disturbance_start)
    first = acc.signed_peak == -jnp.inf  # first sample: no previous mu for tv_u
    terms = {
        "iae": w * abs_e,
        "ise": w * e**2,
        "itae": w * t * abs_e,
        "final_abs_sum": jnp.where(active & in_final, abs_e, 0.0),
        "effort": w * mu**2,
        "tv_u": jnp.where(active & ~first, jnp.abs(mu - acc.mu_last), 0.0),
        "du_power": jnp.where(active & ~first, w * (mu - acc.mu_last) ** 2, 0.0),
        "time_active": w,
    }
    sums = {name: getattr(acc, name) + term.astype(SUM_DTYPE) for name, term in terms.items()}
    soft = acc.soft_settling
    if smooth_settling:
        z = (abs_e - s.settling_band_rad) / s.smooth_settling_width_rad
        term = jnp.log(dt) + s.smooth_settling_rate_1_s * (t + dt) * jax.nn.sigmoid(z)
        soft = pick(jnp.logaddexp(acc.soft_settling, term), acc.soft_settling)
    return Accumulator(
        soft_settling=soft,
        signed_peak=pick(jnp.maximum(acc.signed_peak, (alpha - target) * overshoot_sign), acc.signed_peak),
        last_outside_end=pick(jnp.where(outside, t + dt, acc.last_outside_end), acc.last_outside_end),
        outside_now=pick(outside, acc.outside_now),
        final_count=acc.final_count + jnp.where(active & in_final, 1.0, 0.0),
        max_error_late=pick(jnp.where(late, jnp.maximum(acc.max_error_late, abs_e), acc.max_error_late), acc.max_error_late),
        disturbance_peak=pick(jnp.where(in_dist, jnp.maximum(acc.disturbance_peak, abs_e), acc.disturbance_peak), acc.disturbance_peak),
        last_above_end=pick(jnp.where(above, t + dt, acc.last_above_end), acc.last_above_end),
        above_now=pick(above, acc.above_now),
        max_abs_u=pick(jnp.maximum(acc.max_abs_u, jnp.abs(mu)), acc.max_abs_u),
        mu_last=pick(mu, acc.mu_last),
        max_tde_error=pick(jnp.maximum(acc.max_tde_error, jnp.abs(friction_error)), acc.max_tde_error),
        max_abs_rate=pick(jnp.maximum(acc.max_abs_rate, jnp.abs(alpha_dot)), acc.max_abs_rate),
        **sums,
    )


def finalize(acc: Accumulator, tf, disturbance_start, names, s: MetricSettings = MetricSettings(),
             status=None) -> dict:
    """The metrics in reporting units (deg, s, N), restricted to ``names``; with ``status`` (the
    rollout's code, 0 = ok), the UNREACHED metrics of a failed rollout are NaN."""
    acc = acc._replace(**{name: getattr(acc, name).astype(acc.max_abs_u.dtype) for name in SUMS})  # rollout dtype
    settling = jnp.where(acc.outside_now, tf, acc.last_outside_end)
    recovery_end = jnp.where(acc.above_now, tf, acc.last_above_end)
    out = {
        "iae": acc.iae * RAD_TO_DEG,
        "ise": acc.ise * RAD_TO_DEG**2,
        "itae": acc.itae * RAD_TO_DEG,
        "overshoot_deg": jnp.maximum(acc.signed_peak, 0.0) * RAD_TO_DEG,
        "settling_time_s": jnp.minimum(settling, tf),
        "final_error_deg": acc.final_abs_sum / jnp.maximum(acc.final_count, 1.0) * RAD_TO_DEG,
        "max_error_after_3s_deg": acc.max_error_late * RAD_TO_DEG,
        "disturbance_peak_deg": acc.disturbance_peak * RAD_TO_DEG,
        "disturbance_recovery_s": jnp.clip(recovery_end - disturbance_start, 0.0, None),
        "effort": acc.effort,
        "max_abs_u": acc.max_abs_u,
        "tv_u": acc.tv_u,
        "max_tde_error": acc.max_tde_error,
        "chattering_power": acc.du_power / jnp.maximum(acc.time_active, jnp.finfo(acc.max_abs_u.dtype).tiny),
    }
    if "settling_time_smooth_s" in names:
        out["settling_time_smooth_s"] = jnp.maximum(acc.soft_settling - jnp.log(tf), 0.0) / s.smooth_settling_rate_1_s
    if status is not None:
        # a select, not arithmetic: a valid rollout's value (and its derivative) is untouched
        valid = status == 0
        out = {k: jnp.where(valid, v, jnp.nan) if k in UNREACHED else v for k, v in out.items()}
    return {name: out[name] for name in names}
