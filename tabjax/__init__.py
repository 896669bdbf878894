"""tabjax: a JAX batch simulator of a tendon-sheath actuated bending tip under adaptive fuzzy
sliding-mode control (Ren, Wang, Yu, Han, Front. Neurosci. 18:1330634, 2024) and comparators.

float64 is the reference precision, so importing tabjax enables JAX's 64-bit mode; every rollout
still runs in the dtype of its config (float32 or float64).
"""
import jax

jax.config.update("jax_enable_x64", True)

from tabjax.experiments import EXPERIMENTS, PAPER_SETTINGS, Experiment, Settings, build  # noqa: E402
from tabjax.plant import PlantParams  # noqa: E402
from tabjax.loop import (  # noqa: E402
    LoopConfig, Params, RolloutResult, get_leaf, rollout, set_leaf, simulate, simulate_batch,
)

__version__ = "0.1.0"
__all__ = [
    "EXPERIMENTS", "PAPER_SETTINGS", "Experiment", "Settings", "build", "PlantParams", "LoopConfig",
    "Params", "RolloutResult", "get_leaf", "rollout", "set_leaf", "simulate", "simulate_batch",
]
