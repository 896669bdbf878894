"""tabjax: a JAX batch simulator of a tendon-sheath actuated bending tip under adaptive fuzzy
sliding-mode control (Ren, Wang, Yu, Han, Front. Neurosci. 18:1330634, 2024) and comparators.

float64 is the reference precision, so importing tabjax enables JAX's 64-bit mode; every rollout
still runs in the dtype of its config (float32 or float64).

On the CPU, importing tabjax before JAX starts its backend also sets XLA flags measured to be
faster for this loop (see README, "Throughput"): one host device per core, so that sweeps
shard over all cores, and, for the jaxlib versions where they were measured, no XNNPACK/YNNPACK
fusions (2x slower here) and small while loops (the gradient programs) run as one function.
Flags already in XLA_FLAGS win; TABJAX_XLA_FLAGS=0 disables this.
"""
import os


# XLA's CPU backend runs a while loop whose buffers stay under this many bytes as one compiled
# function instead of one dispatched kernel per fusion. Its default hoists only the tiniest loops;
# 300 kB takes in the gradient programs of tuning (16 rollouts, 5 tangents: 8-10x -> 2.4x the
# forward time) and leaves the batch programs (1024-2048 rows per core) as they are, where the
# hoisted form measured slower for the comparators (LQR at 512 rows/core 9e7 -> 6e7 at 1 MB).
SMALL_LOOP_BYTES = 300_000


def _configure_xla() -> None:
    if os.environ.get("TABJAX_XLA_FLAGS", "1") == "0":
        return
    try:
        from importlib.metadata import version

        jaxlib_version = version("jaxlib")
    except Exception:  # noqa: BLE001 - metadata missing: add nothing version-specific
        jaxlib_version = ""
    flags = os.environ.get("XLA_FLAGS", "")
    extra = []
    if "xla_force_host_platform_device_count" not in flags:
        extra.append(f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")
    if jaxlib_version.startswith("0.10."):  # unknown flags abort XLA: only where measured
        for flag in ("--xla_cpu_experimental_ynn_fusion_type=", "--xla_cpu_use_xnnpack=false",
                     "--xla_cpu_experimental_xnn_fusion_type=",
                     f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={SMALL_LOOP_BYTES}"):
            if flag.split("=")[0] not in flags:
                extra.append(flag)
    if extra:
        os.environ["XLA_FLAGS"] = " ".join([flags, *extra]).strip()


_configure_xla()

import jax  # noqa: E402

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
