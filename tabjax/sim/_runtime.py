"""How a process runs tabjax: the CPU's XLA options and JAX's 64-bit mode, both opt-in.

Importing tabjax changes no global state. The command-line tools call :func:`configure_cpu`
and enable 64-bit mode before JAX starts its backend; a library user who wants the same
makes one call, ``tabjax.configure_cpu()``, before the first JAX computation.

float64 rollouts need JAX's 64-bit mode. :func:`float64_scope` turns it on for one call
(``simulate``, ``simulate_batch`` and the batch runner use it), so they work without the user
touching global configuration; the jitted ``rollout`` itself refuses a float64 config in
32-bit mode with a one-line message (inside a caller's trace it cannot switch modes).
"""
from __future__ import annotations

import contextlib
import os

# XLA's CPU backend runs a while loop whose buffers stay under this many bytes as one compiled
# function instead of one dispatched kernel per fusion: the tuning gradient's small loops
# qualify, the batch programs (thousands of rows) do not (results/bench holds the measurements).
SMALL_LOOP_BYTES = 300_000
FLOAT64_HINT = ("JAX's 64-bit mode is off: call jax.config.update('jax_enable_x64', True) first, "
                "or use tabjax.simulate / tabjax.simulate_batch, which enable it for the call")


def cpu_flags(device_count: int | None = None, jaxlib_version: str | None = None) -> list[str]:
    """The XLA flags :func:`configure_cpu` adds: ``device_count`` host devices (default: one per
    core) so that batches shard over every core, and, on the jaxlib series where they were
    measured (0.10), XNNPACK/YNNPACK fusions off and small while loops run as one function."""
    if jaxlib_version is None:
        try:
            from importlib.metadata import version

            jaxlib_version = version("jaxlib")
        except Exception:  # noqa: BLE001 - metadata missing: add nothing version-specific
            jaxlib_version = ""
    flags = [f"--xla_force_host_platform_device_count={device_count or os.cpu_count() or 1}"]
    if jaxlib_version.startswith("0.10."):  # unknown flags abort XLA: only where measured
        flags += ["--xla_cpu_experimental_ynn_fusion_type=", "--xla_cpu_use_xnnpack=false",
                  "--xla_cpu_experimental_xnn_fusion_type=",
                  f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={SMALL_LOOP_BYTES}"]
    return flags


def backend_started() -> bool:
    """True once JAX has created its backends (XLA_FLAGS are read then, and only then)."""
    import sys

    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge
    except ImportError:  # pragma: no cover - layout of another jax version
        return False
    return bool(getattr(xla_bridge, "_backends", {}))


def configure_cpu(device_count: int | None = None) -> bool:
    """Add :func:`cpu_flags` to ``XLA_FLAGS`` (flags already there win). Must run before JAX's
    first computation. Only XLA's CPU backend reads these flags.

    Args:
        device_count: host devices to start (default: one per core).

    Returns:
        False (and nothing changed) if the backend has already started or ``TABJAX_XLA_FLAGS=0``;
        True otherwise.
    """
    if os.environ.get("TABJAX_XLA_FLAGS", "1") == "0" or backend_started():
        return False
    current = os.environ.get("XLA_FLAGS", "")
    extra = [f for f in cpu_flags(device_count) if f.split("=")[0] not in current]
    if extra:
        os.environ["XLA_FLAGS"] = " ".join([current, *extra]).strip()
    return True


def float64_enabled() -> bool:
    """True when JAX's 64-bit mode is on (globally or in a scope)."""
    import jax

    return bool(jax.config.jax_enable_x64)


def float64_scope(dtype: str):
    """A context in which a rollout of ``dtype`` runs as asked: 64-bit mode on for float64
    (restored on exit), nothing for float32."""
    import jax

    if dtype == "float64" and not float64_enabled():
        return jax.enable_x64(True)
    return contextlib.nullcontext()


def require_float64(dtype: str) -> None:
    """ValueError (one line) when a float64 rollout is asked for in 32-bit mode."""
    if dtype == "float64" and not float64_enabled():
        raise ValueError(f"dtype float64: {FLOAT64_HINT}")
