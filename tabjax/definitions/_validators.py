"""The validator kit of definition files: typed key checks (allowed keys from dataclasses:
:func:`keys_of`), choices, numbers, integers, lists of names, the caps on sizes, and the small
tables every kind shares (``[spec]``, ``seed``, ``[quick]``, controller names). Errors locate the
key (``base.settings.afsmc.plant_step_s``, ``axis[1].logspace``)."""
from __future__ import annotations

import dataclasses
import difflib
import math
import typing
from typing import Optional

from tabjax.errors import DefinitionError
from tabjax.model import controllers


# caps on sizes: a definition that asks for more is refused when it is read, before anything is
# drawn, allocated or run (the runs it would start could not end, or would not fit in memory)
MAX_POINTS = 10**7          # points of one axis; draws of one random axis, set or search
MAX_ROLLOUTS = 10**8        # rollouts of one definition (a sweep over every part and controller)
MAX_ITERATIONS = 10**6      # optimizer steps, search steps
MAX_ROLLOUT_STEPS = 10**9   # samples x plant steps per sample of one rollout (int32 step counters)


# ----------------------------------------------------------------------------- typed keys

_TYPES = {float: (int, float), int: int, str: str, bool: bool, dict: dict, list: list}


def keys_of(cls, exclude=()) -> dict:
    """{field: allowed Python types} of a dataclass, from its annotations (Optional[X] is X;
    a float field also takes an integer)."""
    hints = typing.get_type_hints(cls)
    out = {}
    for field in dataclasses.fields(cls):
        if field.name in exclude:
            continue
        kind = hints[field.name]
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        if typing.get_origin(kind) is typing.Union:
            kind = args[0]
        kind = typing.get_origin(kind) or kind
        out[field.name] = _TYPES.get(kind, kind)
    return out


def check_keys(where: str, table: dict, allowed: dict) -> None:
    """DefinitionError for an unknown key (with the nearest allowed one) or a value of the wrong
    type; ``allowed`` maps key -> type or tuple of types (booleans are never numbers)."""
    if not isinstance(table, dict):
        raise DefinitionError(f"{where}: must be a table, got {type(table).__name__} {table!r}")
    for key, value in table.items():
        if key not in allowed:
            hint = difflib.get_close_matches(key, list(allowed), n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise DefinitionError(f"{where}: unknown key {key!r}{extra}; allowed: {', '.join(allowed)}")
        kinds = allowed[key]
        kinds = kinds if isinstance(kinds, tuple) else (kinds,)
        if isinstance(value, bool) and bool not in kinds:
            raise DefinitionError(f"{where}.{key}: must be {' or '.join(k.__name__ for k in kinds)}, got a boolean")
        if not isinstance(value, kinds):
            raise DefinitionError(f"{where}.{key}: must be {' or '.join(k.__name__ for k in kinds)}, "
                                  f"got {type(value).__name__} {value!r}")


def section(d: dict, name: str, allowed: dict) -> dict:
    """The table ``d[name]`` (empty if absent), its keys checked."""
    table = d.get(name, {})
    check_keys(name, table, allowed)
    return table


def choice(where: str, value, allowed) -> None:
    """DefinitionError unless ``value`` is one of ``allowed`` (with the nearest one as a hint)."""
    if value not in allowed:
        hint = difflib.get_close_matches(str(value), [str(a) for a in allowed], n=1)
        extra = f" (did you mean {hint[0]!r}?)" if hint else ""
        raise DefinitionError(f"{where}: must be one of {', '.join(map(str, allowed))}; got {value!r}{extra}")


def finite(value) -> bool:
    """True for a number (not a boolean) that is finite as a float: an integer too large for a
    float (TOML integers have any size) is not."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def shown(value) -> str:
    """``repr(value)`` for a one-line message, an integer too large for a float by its size."""
    if isinstance(value, int) and not isinstance(value, bool) and not finite(value):
        return f"{'-' if value < 0 else ''}an integer of {int(value.bit_length() * math.log10(2)) + 1} digits"
    return repr(value)


def cap(n: int) -> str:
    """A cap as a reader writes it: 10^7, not 10000000."""
    exponent = round(math.log10(n))
    return f"10^{exponent}" if 10**exponent == n else f"{n:,}"


def number(where: str, value, lo=None, hi=None, lo_open: bool = False) -> float:
    """A finite number, optionally >= lo (> lo when lo_open) and <= hi."""
    if not finite(value):
        raise DefinitionError(f"{where}: must be a finite number, got {shown(value)}")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise DefinitionError(f"{where}: must be {'>' if lo_open else '>='} {lo:g}, got {value:g}")
    if hi is not None and value > hi:
        raise DefinitionError(f"{where}: must be <= {hi:g}, got {value:g}")
    return float(value)


def positive(where: str, value) -> float:
    """A finite number > 0."""
    if not finite(value) or value <= 0:
        raise DefinitionError(f"{where}: must be a finite number > 0, got {shown(value)}")
    return float(value)


SPEC_METRICS = ("settling_time_s", "overshoot_deg", "final_error_deg", "itae", "iae", "max_error_after_3s_deg")


def spec_table(d: dict) -> dict:
    """The ``[spec]`` of a comparison or a sweep: metric -> upper bound, each metric one of
    SPEC_METRICS and each bound a finite number > 0 (a DefinitionError line naming
    ``spec.<key>`` otherwise). A rollout meets it when it is valid and within every bound
    (:func:`tabjax.report.stats.meets_spec`)."""
    table = d.get("spec", {})
    if not isinstance(table, dict):
        raise DefinitionError(f"spec: must be a table of metric = upper bound; metrics: {', '.join(SPEC_METRICS)}")
    out = {}
    for key, value in table.items():
        if key not in SPEC_METRICS:
            hint = difflib.get_close_matches(key, SPEC_METRICS, n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise DefinitionError(f"spec.{key}: unknown metric{extra}; allowed: {', '.join(SPEC_METRICS)}")
        if not finite(value) or value <= 0:
            raise DefinitionError(f"spec.{key}: must be a finite number > 0 (the metric's upper bound), "
                                  f"got {shown(value)}")
        out[key] = float(value)
    return out


def integer(where: str, value, lo: int = 1, hi: Optional[int] = None, what: str = "") -> int:
    """An integer >= lo (and <= hi: ``what`` says what the cap bounds)."""
    if not isinstance(value, int) or isinstance(value, bool) or value < lo:
        raise DefinitionError(f"{where}: must be an integer >= {lo}, got {shown(value)}")
    if hi is not None and value > hi:
        raise DefinitionError(f"{where}: must be at most {cap(hi)} ({what or 'the maximum'}), got {shown(value)}")
    return value


def seed_of(d: dict) -> int:
    """The top-level ``seed`` (default 0), an integer >= 0."""
    return integer("seed", d.get("seed", 0), 0)


def names_list(where: str, names, allowed, what: str) -> list:
    """A non-empty list of distinct names out of ``allowed``."""
    if not isinstance(names, list) or not names:
        raise DefinitionError(f"{where}: must name at least one {what}; allowed: {', '.join(map(str, allowed))}")
    for name in names:
        choice(where, name, list(allowed))
    for name in names:
        if names.count(name) > 1:
            raise DefinitionError(f"{where}: {name!r} is named twice")
    return names


def controller_ref(where: str, ref) -> str:
    """The registered name of one controller reference (a name, ``file.py:ATTR`` relative to the
    definition file, ``module:ATTR``): :mod:`tabjax._registry`."""
    if not isinstance(ref, str):
        raise DefinitionError(f"{where}: must be a controller name or a 'file.py:ATTR' / 'module:ATTR' reference, "
                              f"got {shown(ref)}")
    try:
        return controllers.resolve(ref)
    except ValueError as exc:
        raise DefinitionError(f"{where}: {exc}") from None


def controller_names(d: dict, key: str = "controllers", default=None) -> list:
    """The controllers a definition names (a non-empty list of distinct references), as their
    registered names."""
    names = d.get(key, list(default if default is not None else controllers.PAPER_ORDER))
    if not isinstance(names, list) or not names:
        raise DefinitionError(f"{key}: must name at least one controller; allowed: {', '.join(controllers.CONTROLLERS)} "
                              "or 'file.py:ATTR' / 'module:ATTR' references")
    resolved = [controller_ref(f"{key}[{i}]", ref) for i, ref in enumerate(names)]
    for name in resolved:
        if resolved.count(name) > 1:
            raise DefinitionError(f"{key}: {name!r} is named twice")
    return resolved


def quick_table(d: dict, defaults: dict, zero_allowed=()) -> dict:
    """The ``[quick]`` table over its defaults (its keys are the defaults' keys): integers >= 1
    and numbers > 0 (>= 0 for the keys in ``zero_allowed``)."""
    allowed = {k: ((int, float) if isinstance(v, float) else type(v)) for k, v in defaults.items()}
    table = section(d, "quick", allowed)
    for key, value in table.items():
        if isinstance(defaults[key], float):
            number(f"quick.{key}", value, 0, lo_open=key not in zero_allowed)
        elif isinstance(defaults[key], int):
            integer(f"quick.{key}", value, 0 if key in zero_allowed else 1)
    return {**defaults, **table}
