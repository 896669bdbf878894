"""Definition files on disk: the shipped ones in ``sweeps/``, a name or a path resolved to a
file, reading TOML (stdlib ``tomllib``), ``--set KEY=VALUE`` overrides, and the digest that
identifies a resolved definition in manifests and resumable state.

Every problem is a one-line :class:`~tabjax.errors.DefinitionError` naming the file and the key.
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import hashlib
import json
import tomllib
import warnings
from pathlib import Path
from typing import Any, Callable

from tabjax.errors import DefinitionError
from tabjax._util.text import one_line  # noqa: F401  (reading.one_line: the message helper of the readers)
import tabjax._registry as registry
from tabjax.model import controllers

DEFINITIONS_DIR = Path(__file__).resolve().parents[2] / "sweeps"

# sweeps/ holds every file kind: tune_*.toml (tuning problems), worst_*.toml (uncertainty sets),
# compare_*.toml (equal comparisons), rare_*.toml (rare-event studies),
# margins.toml, and the sweeps (every other file)
KIND_PREFIXES = {"tune": "tune_", "worst": "worst_", "compare": "compare_", "rare": "rare_"}
NOT_SWEEPS = ("margins",)


def shipped(kind: str = "sweep") -> dict[str, Path]:
    """Shipped definitions of one kind (sweep, tune, worst) -> files, by name (the file stem
    without the kind's prefix)."""
    if kind in KIND_PREFIXES:
        prefix = KIND_PREFIXES[kind]
        return {p.stem.removeprefix(prefix): p for p in sorted(DEFINITIONS_DIR.glob(f"{prefix}*.toml"))}
    prefixes = tuple(KIND_PREFIXES.values())
    return {p.stem: p for p in sorted(DEFINITIONS_DIR.glob("*.toml"))
            if p.stem not in NOT_SWEEPS and not p.stem.startswith(prefixes)}


def locate(name_or_path: str, kind: str = "sweep", label: str | None = None) -> tuple[str, Path]:
    """(name, file) for a shipped name of ``kind`` or the path of a TOML file (named by its stem
    without the kind's prefix); a DefinitionError with the shipped names otherwise."""
    label = label or kind
    table = shipped(kind)
    if name_or_path in table:
        return name_or_path, table[name_or_path]
    path = Path(name_or_path)
    try:
        exists, is_file = path.exists(), path.is_file()
    except (OSError, ValueError) as exc:  # a name too long, a NUL byte
        raise DefinitionError(f"{one_line(repr(name_or_path))}: not a usable path ({exc})") from None
    if path.suffix == ".toml" or exists:
        if not is_file:
            raise DefinitionError(f"{one_line(name_or_path)}: no such {label} file")
        return path.stem.removeprefix(KIND_PREFIXES.get(kind, "")), path
    hint = difflib.get_close_matches(name_or_path, list(table), n=1)
    extra = f" (did you mean {hint[0]!r}?)" if hint else ""
    raise DefinitionError(f"unknown {label} {name_or_path!r}{extra}; shipped: {', '.join(table) or 'none'}; "
                          "or give a .toml path")


MAX_DEPTH = 32  # tables and lists nested deeper than this are not a definition (and would exhaust the stack)


def too_deep(value) -> bool:
    """True if ``value`` nests tables or lists more than MAX_DEPTH deep (checked without recursion)."""
    stack = [(value, 0)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, (dict, list)):
            if depth > MAX_DEPTH:
                return True
            stack += [(child, depth + 1) for child in (node.values() if isinstance(node, dict) else node)]
    return False


def describe(path: Path) -> str:
    """The one-line description of a definition file (or why it cannot be read)."""
    try:
        return one_line(tomllib.loads(Path(path).read_text(encoding="utf-8")).get("description", ""))
    except (OSError, ValueError) as exc:  # (TOMLDecodeError and UnicodeDecodeError are ValueErrors)
        return one_line(f"(unreadable: {exc})")


def listing(kind: str = "sweep") -> str:
    """--list: one line per shipped definition of ``kind``, its name and description."""
    table = shipped(kind)
    width = max(map(len, table)) if table else 0
    return "\n".join(f"{name:<{width}}  {describe(path)}" for name, path in table.items())


def parse_set(items: list[str]) -> list[tuple[str, Any]]:
    """``key=value`` strings -> (key, value); values are read as TOML values, else as strings."""
    out = []
    for item in items or []:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key or not raw.strip():
            raise DefinitionError(f"--set: expected key=value, got {item!r}")
        try:
            parsed = tomllib.loads(f"v = {raw.strip()}")
        except tomllib.TOMLDecodeError:
            parsed = {"v": raw.strip()}
        except ValueError as exc:  # an integer of more than 4300 digits
            raise DefinitionError(f"--set {one_line(key)}: cannot read the value: {str(exc).split(';')[0]}") from None
        except RecursionError:  # nested too deeply for the parser
            parsed = None
        if parsed is None or too_deep(parsed):
            raise DefinitionError(f"--set {one_line(key)}: the value nests lists or tables more than {MAX_DEPTH} deep")
        if list(parsed) != ["v"]:
            raise DefinitionError(f"--set {one_line(key)}: the value must be one TOML value, got {raw.strip()!r}")
        out.append((key, parsed["v"]))
    return out


def axis_tables(definition: dict, sections=("axis",)):
    """Every axis table of a definition with its location ``(where, table)``: top-level ``axis``
    lists, those of ``part`` tables, and those of the named sections (tune's train.axis)."""
    for name in sections:
        node = definition
        for key in name.split(".")[:-1]:
            node = node.get(key, {}) if isinstance(node, dict) else {}
        tables = node.get(name.split(".")[-1], []) if isinstance(node, dict) else []
        for i, ax in enumerate(tables if isinstance(tables, list) else []):
            yield f"{name}[{i}]", ax
    for j, part in enumerate(definition.get("part", []) if isinstance(definition.get("part"), list) else []):
        if isinstance(part, dict):
            for i, ax in enumerate(part.get("axis", []) if isinstance(part.get("axis"), list) else []):
                yield f"part[{j}].axis[{i}]", ax


def axis_ids(ax) -> list[str]:
    """The names an axis table answers to in ``--set axis.<id>.<field>``: its name and leaves."""
    if not isinstance(ax, dict):
        return []
    leaves = ax.get("leaf")
    names = [ax["name"]] if isinstance(ax.get("name"), str) else []
    if isinstance(leaves, str):
        names.append(leaves)
    elif isinstance(leaves, list):
        names += [x for x in leaves if isinstance(x, str)]
    return names


def apply_set(definition: dict, overrides: list[tuple[str, Any]], source: str) -> dict:
    """A copy of the definition with --set overrides. Keys are dotted paths into the file
    (``seed``, ``base.final_time_s``, ``base.settings.afsmc.control_period_s``); an axis is
    addressed by its leaf or name: ``axis.friction.amplitude.linspace``."""
    d = copy.deepcopy(definition)
    for key, value in overrides:
        parts = key.split(".")
        if parts[0] == "axis":
            rest = ".".join(parts[1:])
            target = field = None
            for _, ax in axis_tables(d):
                for ident in axis_ids(ax):
                    if rest.startswith(ident + "."):
                        target, field = ax, rest[len(ident) + 1:]
            if target is None:
                raise DefinitionError(f"--set {one_line(key)}: no axis with that leaf or name in {source}")
            target[field] = value
            continue
        node = d
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise DefinitionError(f"--set {one_line(key)}: {p!r} is not a table in {source}")
        node[parts[-1]] = value
    return d


def read(path: Path, overrides=()) -> tuple[str, dict]:
    """(source, definition) of a TOML definition file with ``--set`` overrides applied; a file
    that cannot be read or parsed is a one-line DefinitionError naming it."""
    source = one_line(str(path))
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise DefinitionError(f"{source}: cannot read: {exc.strerror or exc}") from None
    except ValueError as exc:  # a NUL byte in the path
        raise DefinitionError(f"{source}: cannot read: {exc}") from None
    try:
        raw = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError as exc:  # TOML is UTF-8 text
        raise DefinitionError(f"{source}: not valid TOML: not UTF-8 text (byte {data[exc.start]:#04x} at "
                              f"offset {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise DefinitionError(f"{source}: not valid TOML: {one_line(exc)}") from None
    except ValueError as exc:  # an integer of more than 4300 digits
        raise DefinitionError(f"{source}: not valid TOML: {str(exc).split(';')[0]}") from None
    except RecursionError:  # nested too deeply for the parser
        raw = None
    if raw is None or too_deep(raw):
        raise DefinitionError(f"{source}: not a definition: lists or tables nested more than {MAX_DEPTH} deep")
    definition = with_includes(apply_set(raw, list(overrides), source), Path(path).parent, source)
    if too_deep(definition):
        raise DefinitionError(f"--set: the overrides nest tables more than {MAX_DEPTH} deep in {source}")
    _know_dropped(source, raw, definition)
    return source, definition


def with_includes(definition: dict, directory: Path, source: str) -> dict:
    """The definition with the model fragments its ``include`` names (a path or a list of paths,
    relative to the definition's directory, else to the working directory; also ``--set
    include="..."``) applied: each
    fragment's ``[base.set]`` leaves are set in the definition's ``[base.set]`` (the fragment's
    value wins: it is the model to run around), and an axis of the definition over a leaf the
    fragment fixes is dropped. A fragment is what ``tabjax identify`` writes (identified.toml);
    its ``[[axis]]`` ranges are not taken (copy them to sweep what the log left uncertain)."""
    if "include" not in definition:
        return definition
    d = copy.deepcopy(definition)
    names = d.pop("include")
    for name in [names] if isinstance(names, str) else names if isinstance(names, list) else [None]:
        if not isinstance(name, str):
            raise DefinitionError(f"{source}: include: must be a path or a list of paths, got {names!r}")
        path = Path(name)
        if not path.is_absolute() and (directory / name).exists():
            path = directory / name     # relative to the definition's directory, else to the working one
        try:
            fragment = tomllib.loads(path.read_text())
        except OSError as exc:
            raise DefinitionError(f"{source}: include {name!r}: cannot read {path}: {exc.strerror or exc}") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise DefinitionError(f"{source}: include {name!r}: not valid TOML: {one_line(exc)}") from None
        fixed = fragment.get("base", {}).get("set", {}) if isinstance(fragment.get("base"), dict) else {}
        if not isinstance(fixed, dict) or not fixed:
            raise DefinitionError(f"{source}: include {name!r}: no [base.set] table to include")
        base = d.setdefault("base", {})
        base["set"] = {**base.get("set", {}), **fixed}
        if isinstance(d.get("axis"), list):
            d["axis"] = [ax for ax in d["axis"] if not (isinstance(ax, dict) and ax.get("leaf") in fixed)]
    return d


def _know_dropped(source: str, raw: dict, definition: dict) -> None:
    """Register the controllers that ``--set controllers=[...]`` dropped from the file's list, so
    that their per-controller tables (``[base.settings.NAME]``, ``[base.set.NAME]``, ``spec``,
    ...) are known names, ignored like those of any controller the run does not use; a
    reference that no longer loads is left alone (its tables then read as unknown names)."""
    before, after = raw.get("controllers"), definition.get("controllers")
    if not isinstance(before, list) or before == after:
        return
    kept = set(after) if isinstance(after, list) else set()
    with registry.relative_to(Path(source).parent):
        for ref in before:
            if isinstance(ref, str) and ref not in kept:
                try:
                    controllers.resolve(ref)
                except Exception:  # noqa: BLE001 - not the run's controller: its errors are not the run's
                    pass


def in_source(source: str, resolve_fn: Callable, *args):
    """``resolve_fn(*args)`` with every DefinitionError or ValueError prefixed by the file name,
    as one line; component references (``file.py:ATTR``) inside are relative to the file's directory. Numerical warnings are not printed: the resolvers report bad values themselves
    (a warning on stderr would add lines to the one-line error)."""
    try:
        with warnings.catch_warnings(), registry.relative_to(Path(source).parent):
            warnings.simplefilter("ignore", RuntimeWarning)
            return resolve_fn(*args)
    except DefinitionError as exc:
        message = one_line(exc)
        raise DefinitionError(message if message.startswith(source) else f"{source}: {message}") from None
    except ValueError as exc:
        raise DefinitionError(f"{source}: {one_line(exc)}") from None


def digest(definition: dict, quick: bool) -> str:
    """The 16-hex-digit identity of a resolved definition (its content and the quick flag)."""
    canonical = json.dumps({"definition": definition, "quick": quick}, sort_keys=True, default=str)
    return hashlib.sha256(canonical.encode()).hexdigest()[:16]


@dataclasses.dataclass
class Resolved:
    """What every resolved definition carries: its name, its file, the definition as read (with
    the overrides applied), its :func:`digest` and its seed."""

    name: str
    source: str
    definition: dict
    digest: str
    seed: int
