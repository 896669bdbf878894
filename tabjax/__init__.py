"""tabjax: a JAX batch simulator of a tendon-sheath actuated bending tip under adaptive fuzzy
sliding-mode control (Ren, Wang, Yu, Han, Front. Neurosci. 18:1330634, 2024) and comparators.

Importing tabjax changes no global state (no XLA flags, no 64-bit mode): see
:func:`configure_cpu` for the CPU options the command-line tools use. The layers, bottom up
(docs/architecture.md): ``errors`` -> ``util`` (the general helpers) -> ``registry`` (where
components come from) -> ``model`` (plant, sensors, references, fuzzy basis, frictions,
controllers, input-channel stages) -> ``sim`` (integrators, loop, metrics, batch runner,
experiments, validation) -> ``definitions`` (definition files) -> ``report`` (statistics, claims,
figures, reports) -> ``cli`` -> ``studies`` (what each command computes) -> ``bench``; the
``comparators`` use this module's public names only. Modules named ``_name`` are internal; each
package re-exports what of them is public.
"""
from tabjax.sim import (CHANNEL_PRESETS, EXPERIMENTS, PAPER_SETTINGS, STATUS_NAMES, ChannelPreset, Experiment,
                        LoopConfig, Params, RolloutResult, Settings, build, configure_cpu, get_leaf, rollout, set_leaf,
                        simulate, simulate_batch)
from tabjax.model import PlantParams, ReferenceSample, plant
from tabjax.model.channel import ChannelParams, ChannelStage, StageContext
# the extension API: the component types, what a controller sees, and the nominal model's terms
from tabjax.model.controllers import (Controller, Measurement, get as get_controller, identity_prepare,
                                      sampled_from_continuous, tracking_errors)
from tabjax.model.frictions import FrictionModel, no_rate, no_state
from tabjax.report.results import load as load_results

__version__ = "0.1.0"
__all__ = [
    "EXPERIMENTS", "PAPER_SETTINGS", "Experiment", "Settings", "build", "PlantParams", "LoopConfig",
    "Params", "RolloutResult", "configure_cpu", "get_leaf", "rollout", "set_leaf", "simulate", "simulate_batch",
    "ChannelParams", "ChannelStage", "StageContext", "ChannelPreset", "CHANNEL_PRESETS",
    "plant", "get_controller", "Controller", "Measurement", "identity_prepare", "sampled_from_continuous", "tracking_errors",
    "FrictionModel", "no_rate", "no_state", "ReferenceSample", "STATUS_NAMES", "load_results",
]
