"""Small definition files for the tests, built from dicts: a test changes a key
(:func:`edit`) instead of editing TOML text, and :func:`write` writes the TOML (read back
equal: :func:`toml_document` checks it). Tables are written inline, so that any nesting is one
line; a file that must be invalid TOML is written as text."""
import copy
import datetime
import json
import math
import tomllib
from pathlib import Path

DROP = object()   # edit(definition, {"seed": DROP}): the key goes

# the sliding loop's sampling in most small sweeps and tuning problems: 2e-5 s
AFSMC_SETTINGS = {"afsmc": {"control_period_s": 2e-5, "plant_step_s": 2e-5}}


def tiny_base(final_time_s: float, dtype: str = "float64", **more) -> dict:
    """The [base] most small definitions share: a tracking step of ``final_time_s`` in ``dtype``,
    then ``more`` keys (``settings``, ``channel``, ``set``...)."""
    return {"experiment": "tracking_step", "final_time_s": final_time_s, "dtype": dtype, **copy.deepcopy(more)}

_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}


def toml_string(text: str) -> str:
    """A TOML basic string (control characters escaped)."""
    out = []
    for ch in text:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def toml_value(value) -> str:
    """A TOML value (tables inline, so that any nesting is one line)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return toml_string(value)
    if isinstance(value, (datetime.date, datetime.time)):
        return value.isoformat()
    if isinstance(value, list):
        return "[" + ", ".join(map(toml_value, value)) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{toml_string(k)} = {toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"no TOML form for {value!r}")


def toml_document(definition: dict) -> str:
    """A TOML document holding ``definition`` exactly (checked by reading it back)."""
    text = "\n".join(f"{toml_string(k)} = {toml_value(v)}" for k, v in definition.items()) + "\n"
    canon = lambda x: json.dumps(x, default=str, sort_keys=True)  # noqa: E731  (NaN compares equal here)
    try:
        assert canon(tomllib.loads(text)) == canon(definition)
    except RecursionError:  # nested deeper than the parser goes: the resolvers must say so
        pass
    return text


def edit(definition: dict, changes: dict) -> dict:
    """A deep copy of ``definition`` with each dotted key of ``changes`` set (a list's item by its
    index: ``"axis.1.logspace"``; a missing table is created) or, for the value DROP, removed."""
    out = copy.deepcopy(definition)
    for path, value in changes.items():
        *parents, last = path.split(".")
        node = out
        for key in parents:
            node = node[int(key)] if isinstance(node, list) else node.setdefault(key, {})
        if isinstance(node, list):
            node[int(last)] = value
        elif value is DROP:
            node.pop(last, None)
        else:
            node[last] = copy.deepcopy(value)
    return out


def write(directory, definition, name: str = "definition.toml") -> Path:
    """``definition`` (a dict, or the file's text as it is) written to ``directory/name``."""
    path = Path(directory) / name
    path.write_text(definition if isinstance(definition, str) else toml_document(definition))
    return path
