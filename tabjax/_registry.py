"""Where components come from: the package's own, a user's file or module, an installed plugin.

The machinery under the component packages (:mod:`tabjax.model.controllers`, ``frictions``,
``channel``), none of it specific to one: :func:`discover` finds a package's own components, a
:class:`Registry` holds them with the others, and the small checks (:func:`functions`,
:func:`named_tuple_class`, :func:`fields_of`, :func:`defaults`, :func:`same_structure`,
:func:`scalar`) are what each package's ``check`` is made of.

A controller, a friction family or an input-channel stage is named by a *reference*:

- a name: a shipped component (a module of :mod:`tabjax.model.controllers`, ``frictions`` or
  ``channel``), an installed plugin (the entry-point groups ``tabjax.controllers``,
  ``tabjax.frictions``, ``tabjax.transmissions``), or one registered earlier in this process;
- ``path/to/file.py:ATTR``: an attribute of a Python file, the path relative to the definition
  file that names it (or to the working directory);
- ``package.module:ATTR``: an attribute of an importable module;
- in Python, the component object itself.

Each is checked once, outside jit, when first resolved: its type, its name (a word of letters,
digits and underscores that no other component of its kind already has) and the structure of what
its functions return, by one traced call (``jax.eval_shape``) with its default parameters. A bad
reference raises one ValueError line naming the reference, what was looked for and where. A
resolved component is registered under its own name, which is what configurations, manifests
and result files carry; :func:`Registry.origin` says where it came from.
"""
from __future__ import annotations

import contextlib
import contextvars
import difflib
import hashlib
import importlib
import importlib.metadata
import importlib.util
import pkgutil
import re
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Callable, Optional

import jax

from tabjax._util.text import one_line

NAME_PATTERN = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_BASE_DIR: contextvars.ContextVar = contextvars.ContextVar("tabjax_reference_base_dir", default=None)

USER_MODULE_PREFIX = "tabjax_user_"   # the module names of components loaded from files


@contextlib.contextmanager
def relative_to(directory):
    """File references resolved inside this block are taken relative to ``directory`` (the
    directory of the definition file being read)."""
    token = _BASE_DIR.set(Path(directory))
    try:
        yield
    finally:
        _BASE_DIR.reset(token)


def _load_file(ref: str, file_part: str) -> Any:
    base = _BASE_DIR.get()
    path = Path(file_part).expanduser()
    if not path.is_absolute():
        path = (base if base is not None else Path.cwd()) / path
    path = path.resolve()
    relative = base is not None and not Path(file_part).is_absolute()
    where = f"{path}" + (f" (relative to the definition's directory {base.resolve()})" if relative else "")
    if not path.is_file():
        raise ValueError(f"no such file: {where}")
    module_name = USER_MODULE_PREFIX + hashlib.sha256(str(path).encode()).hexdigest()[:12]
    module = sys.modules.get(module_name)
    stamp = path.stat().st_mtime_ns
    if module is None or getattr(module, "__tabjax_mtime__", None) != stamp:
        spec = importlib.util.spec_from_file_location(module_name, path)
        module = importlib.util.module_from_spec(spec)
        module.__tabjax_mtime__ = stamp
        sys.modules[module_name] = module
        try:
            spec.loader.exec_module(module)
        except Exception as exc:  # the user's file failed to run: say so on one line
            del sys.modules[module_name]
            raise ValueError(f"{path} failed to import: {type(exc).__name__}: {one_line(exc)}") from None
    return module, str(path)


def _load_module(module_part: str):
    try:
        return importlib.import_module(module_part)
    except ModuleNotFoundError as exc:
        raise ValueError(f"no module named {exc.name!r} (on sys.path)") from None
    except Exception as exc:
        raise ValueError(f"module {module_part!r} failed to import: {type(exc).__name__}: {one_line(exc)}") from None


def _attribute(module, attr: str, where: str):
    obj = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"no attribute {attr!r} in {where}")
        obj = getattr(obj, part)
    return obj


def discover(package: str, attribute: str, type_: type, skip: tuple = ()) -> dict:
    """The components of type ``type_`` that the modules of ``package`` (a package's name) define
    as ``attribute``, by name in sorted order; the modules named in ``skip`` are not imported."""
    found = {}
    for info in pkgutil.iter_modules(importlib.import_module(package).__path__):
        if info.name in skip:
            continue
        component = getattr(importlib.import_module(f"{package}.{info.name}"), attribute, None)
        if isinstance(component, type_):
            found[component.name] = component
    return dict(sorted(found.items()))


REGISTRIES: list = []  # every Registry, for provenance()


def of_kind(what: str) -> Registry:
    """The Registry of the components of one kind (``"controller"``, ``"friction"``, ``"channel"``)."""
    for registry in REGISTRIES:
        if registry.what == what:
            return registry
    raise KeyError(what)


def provenance() -> dict:
    """Where every component registered in this process that tabjax does not ship came from, by
    kind and name (for manifests): {"controller": {"pd_tde": "file /abs/my_laws.py:PD_TDE (sha256
    ...)"}, ...}; kinds with none are left out."""
    out = {}
    for registry in REGISTRIES:
        own = {name: registry.origin(name) for name in registry._registered}
        if own:
            out[registry.what] = own
    return out


def registered() -> dict:
    """The components registered in this process that tabjax neither ships nor finds as installed
    plugins (from files, modules or objects), by kind: {"controller": [Controller, ...], ...};
    what another process with the same installation needs, with :func:`adopt`, to run this
    process's definitions."""
    out = {}
    for registry in REGISTRIES:
        own = [obj for name, obj in registry._registered.items() if not registry.origin(name).startswith("plugin")]
        if own:
            out[registry.what] = own
    return out


def adopt(found: dict) -> None:
    """Register the components of :func:`registered` (of another process) in this one."""
    for registry in REGISTRIES:
        for obj in found.get(registry.what, ()):
            registry.resolve(obj)


class Registry(Mapping):
    """The components of one kind, by name: the shipped ones, then the installed plugins (loaded
    on first use), then those registered in this process. A Mapping, so ``name in registry``,
    ``list(registry)`` and ``registry[name]`` work; :meth:`resolve` takes any reference."""

    def __init__(self, what: str, group: str, type_: type, shipped: dict, check: Optional[Callable] = None,
                 noun: Optional[str] = None):
        self.what, self.group, self.type, self.noun = what, group, type_, noun or what
        self._shipped = dict(shipped)
        self._registered: dict[str, Any] = {}
        self._origins: dict[str, str] = {name: "shipped" for name in shipped}
        self._check = check
        self._plugins: Optional[dict] = None
        REGISTRIES.append(self)

    # -- the Mapping
    def _plugin_points(self) -> dict:
        if self._plugins is None:
            try:
                points = importlib.metadata.entry_points(group=self.group)
            except Exception:  # a broken installation's metadata: no plugins rather than no tabjax
                points = ()
            self._plugins = {ep.name: ep for ep in points}
        return self._plugins

    def _names(self) -> list:
        names = list(self._shipped)
        names += sorted(n for n in self._plugin_points() if n not in self._shipped)
        names += [n for n in self._registered if n not in names]
        return names

    def __iter__(self):
        return iter(self._names())

    def __len__(self):
        return len(self._names())

    def __contains__(self, name) -> bool:
        return isinstance(name, str) and name in self._names()

    def __getitem__(self, name):
        if name in self._shipped:
            return self._shipped[name]
        if name in self._registered:
            return self._registered[name]
        if isinstance(name, str) and name in self._plugin_points():
            return self._load_plugin(name)
        raise KeyError(name)

    def shipped(self) -> dict:
        """The package's own components, by name."""
        return dict(self._shipped)

    def origin(self, name: str) -> str:
        """Where the component ``name`` came from: ``shipped``, ``plugin module:attr (dist
        version)``, ``file PATH:ATTR sha256 ...`` or ``module M:ATTR``."""
        if name not in self._origins and name in self._plugin_points():
            self._load_plugin(name)
        return self._origins.get(name, "unknown")

    # -- references
    def _load_plugin(self, name: str):
        ep = self._plugin_points()[name]
        where = f"entry point {name!r} of group {self.group!r} ({ep.value})"
        try:
            obj = ep.load()
        except Exception as exc:
            raise ValueError(f"{self.what}: {where} failed to load: {type(exc).__name__}: {one_line(exc)}") from None
        dist = getattr(ep, "dist", None)
        origin = f"plugin {ep.value}" + (f" ({dist.name} {dist.version})" if dist is not None else "")
        self._admit(obj, where, origin, expected_name=name)
        return obj

    def resolve(self, ref) -> str:
        """The registered name of ``ref`` (a name, ``file.py:ATTR``, ``module:ATTR`` or a component
        object), checking and registering it on first use; one-line ValueError otherwise."""
        if isinstance(ref, self.type):
            return self._admit(ref, f"the {self.noun} object {getattr(ref, 'name', '?')!r}", "object")
        if not isinstance(ref, str):
            raise ValueError(f"{self.what}: {ref!r} is neither a name, a 'file.py:ATTR' or 'module:ATTR' "
                             f"reference, nor a {self.type.__name__}")
        if ":" not in ref:
            if ref in self:
                self[ref]  # a plugin is loaded and checked here
                return ref

            hint = difflib.get_close_matches(ref, list(self), n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise ValueError(f"{self.what}: unknown {self.noun} {ref!r}{extra}; known: {', '.join(self)} "
                             f"(or 'file.py:ATTR', 'module:ATTR', or an installed '{self.group}' plugin)")
        module_part, _, attr = ref.rpartition(":")
        if not module_part or not attr:
            raise ValueError(f"{self.what}: {ref!r} must be 'file.py:ATTR' or 'module:ATTR'")
        try:
            if module_part.endswith(".py") or "/" in module_part or "\\" in module_part:
                module, path = _load_file(ref, module_part)
                obj = _attribute(module, attr, path)
                digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]
                origin = f"file {path}:{attr} (sha256 {digest})"
            else:
                module = _load_module(module_part)
                obj = _attribute(module, attr, f"module {module_part!r}")
                origin = f"module {module_part}:{attr}"
        except ValueError as exc:
            raise ValueError(f"{self.what} {ref!r}: {exc}") from None
        return self._admit(obj, f"{self.what} {ref!r}", origin)

    def get(self, ref):
        """The component ``ref`` names (see :meth:`resolve`)."""
        return self[self.resolve(ref)]

    def _admit(self, obj, where: str, origin: str, expected_name: Optional[str] = None) -> str:
        if not isinstance(obj, self.type):
            raise ValueError(f"{where}: is a {type(obj).__name__}, not a tabjax.{self.type.__name__}")
        name = getattr(obj, "name", None)
        if not isinstance(name, str) or not NAME_PATTERN.match(name):
            raise ValueError(f"{where}: its name {name!r} must be a word of letters, digits and underscores "
                             "starting with a letter")
        if expected_name is not None and name != expected_name:
            raise ValueError(f"{where}: gives a {self.noun} named {name!r}; the entry point's name must be its name")
        known = self._shipped.get(name, self._registered.get(name))
        replaces = False
        if known is not None:
            if known is obj:
                return name
            if name in self._registered and _source_file(known) is not None and _source_file(known) == _source_file(obj):
                # the same file's component again (imported as a module after being named by
                # path, or changed and reloaded): the newer one replaces it
                replaces = True
                if origin == "object":
                    origin = self._origins[name]
            else:
                kind = "shipped" if name in self._shipped else "already registered"
                known_origin = "" if name in self._shipped else f" ({self._origins.get(name)})"
                raise ValueError(f"{where}: its name {name!r} clashes with the {kind} {self.noun} {name!r}"
                                 f"{known_origin}; give it another name")
        elif expected_name is None and name in self._plugin_points():
            if self._load_plugin(name) is obj:  # the plugin's own object, passed in before its name
                return name
            raise ValueError(f"{where}: its name {name!r} clashes with the installed plugin "
                             f"{self._plugin_points()[name].value!r}; give it another name")
        if self._check is not None:
            try:
                self._check(obj)
            except ValueError as exc:
                raise ValueError(f"{where}: {one_line(exc)}") from None
            except Exception as exc:  # a function that fails when traced once
                raise ValueError(f"{where}: failed when traced once with its default parameters: "
                                 f"{type(exc).__name__}: {one_line(exc)}") from None
        self._registered[name] = obj
        self._origins[name] = origin
        if replaces:  # compiled programs are keyed by the name: drop those traced with the old one

            jax.clear_caches()
        return name


def _source_file(obj) -> Optional[str]:
    """The file that defines a component's functions (None when it cannot be told)."""
    for field in ("step", "force", "output", "advance", "init"):
        code = getattr(getattr(obj, field, None), "__code__", None)
        if code is not None:
            return str(Path(code.co_filename).resolve())
    return None


def describe_tree(tree) -> str:
    """A short description of a pytree of shapes (for messages)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    shapes = ", ".join(f"{tuple(getattr(x, 'shape', ()))}" for x in leaves[:6])
    return f"{treedef} with leaf shapes [{shapes}{', ...' if len(leaves) > 6 else ''}]"


def same_structure(what: str, got, expected) -> None:
    """ValueError unless ``got`` has the tree structure and leaf shapes of ``expected``."""
    g_leaves, g_def = jax.tree_util.tree_flatten(got)
    e_leaves, e_def = jax.tree_util.tree_flatten(expected)
    if g_def != e_def:
        raise ValueError(f"{what} must have the structure of {describe_tree(expected)}, got {describe_tree(got)}")
    for g, e in zip(g_leaves, e_leaves):
        if tuple(getattr(g, "shape", ())) != tuple(getattr(e, "shape", ())):
            raise ValueError(f"{what} must have the leaf shapes of {describe_tree(expected)}, got {describe_tree(got)}")


def scalar(what: str, value) -> None:
    """ValueError unless ``value`` is one scalar (a traced shape ())."""
    leaves = jax.tree_util.tree_leaves(value)
    if len(leaves) != 1 or tuple(getattr(leaves[0], "shape", ())) != ():
        raise ValueError(f"{what} must be one scalar [N], got {describe_tree(value)}")


def functions(component, fields) -> None:
    """ValueError unless each of the ``fields`` of ``component`` holds a function."""
    for field in fields:
        if not callable(getattr(component, field)):
            raise ValueError(f"{field} must be a function, got {type(getattr(component, field)).__name__}")


def named_tuple_class(component, field: str) -> None:
    """ValueError unless ``component``'s ``field`` (``params_type``, ``gains_type``) is a NamedTuple class."""
    value = getattr(component, field)
    if not isinstance(value, type) or not hasattr(value, "_fields"):
        raise ValueError(f"{field} must be a NamedTuple class, got {value!r}")


def fields_of(names, params_type: type, what: str) -> None:
    """ValueError unless every one of ``names`` is a field of ``params_type``; ``what`` starts the
    message (``"positive names"``)."""
    missing = [f for f in names if f not in params_type._fields]
    if missing:
        raise ValueError(f"{what} {', '.join(missing)}, not fields of {params_type.__name__}")


def defaults(component, field: str, what: str):
    """``component``'s ``field`` called with no argument: its default ``what`` (``"parameters"``,
    ``"gains"``); ValueError when a field of it has no default."""
    try:
        return getattr(component, field)()
    except TypeError as exc:
        raise ValueError(f"{field}() must build the default {what} (every field with a default): {exc}") from None
