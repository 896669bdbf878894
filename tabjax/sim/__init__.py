"""The simulation layer: integrators, the closed loop under ``lax.scan``, online metrics, the batch
runner, the paper's experiments and parameter validation.

Its modules are private (``_loop.py``, ``_batch.py``, ...); what a user calls is re-exported here
and, the most used of it, from :mod:`tabjax` itself."""
from tabjax.sim._batch import simulate_batch
from tabjax.sim._channel_presets import HARDWARE, IDEAL, PRESETS as CHANNEL_PRESETS, ChannelPreset
from tabjax.sim._experiments import DEFAULT_SETTINGS, EXPERIMENTS, PAPER_SETTINGS, Experiment, Settings, build
from tabjax.sim._loop import RolloutResult, rollout, simulate
from tabjax.sim._metrics import METRIC_NAMES, METRIC_UNITS, STATUS_NAMES, UNREACHED
from tabjax.sim._params import InitialState, LoopConfig, Params, get_leaf, set_leaf
from tabjax.sim._runtime import configure_cpu

__all__ = [
    "simulate_batch", "HARDWARE", "IDEAL", "CHANNEL_PRESETS", "ChannelPreset", "DEFAULT_SETTINGS", "EXPERIMENTS",
    "PAPER_SETTINGS", "Experiment", "Settings", "build", "RolloutResult", "rollout", "simulate", "METRIC_NAMES",
    "METRIC_UNITS", "STATUS_NAMES", "UNREACHED", "InitialState", "LoopConfig", "Params", "get_leaf", "set_leaf", "configure_cpu",
]
