"""The specification as a tuning objective (``[objective] kind = "success"``).

"Success" is a valid rollout within every bound of ``[spec]`` (metric <= bound). Its indicator
has no useful derivative and ties every member that fails it, so the tuner minimises a smooth
surrogate of the failure indicator per rollout i instead:

    S_i = sum_j tau * softplus(r_ij / tau),   r_ij = (m_ij - b_j) / b_j   each bound scaled by itself
    L_i = 1 - exp(-S_i)                                                   in [0, 1)
          + w_invalid * (max|alpha_dot|_i / max_rate)^4                   the rate barrier of every kind

with tau = ``objective.temperature``. Far inside every bound S_i ~ 0 (L_i ~ 0, a draw that
meets the spec, and a little reward for a wider margin); a draw just outside one bound counts its
relative excess (10 % beyond: L_i ~ 0.1); a draw far outside counts ~1, like the failure it is,
so that the mean over draws tracks the rate of draws that miss the spec rather than how far the
worst ones miss it. A rollout that failed outright counts as a constant above every valid one
(tabjax.studies.tune.robust_loss: 2 x the worst valid loss + the invalid weight), and the loss
over the draws is their mean, plus ``cvar_weight`` times the CVaR of the worst (1 - cvar_level)
fraction when asked for.
"""
from __future__ import annotations



def spec_terms(spec: dict, temperature: float, m: dict):
    """The surrogate 1 - exp(-S_i) of a batch's metrics (an array over rollouts)."""
    import jax
    import jax.numpy as jnp

    total = 0.0
    for name, bound in spec.items():
        margin = (m[name] - bound) / (bound * temperature)
        total = total + temperature * jax.nn.softplus(margin)
    return 1.0 - jnp.exp(-jnp.asarray(total))

