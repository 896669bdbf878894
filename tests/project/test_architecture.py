"""The tree shows the architecture (docs/architecture.md): each layer imports only the layers below
it, no module imports a private name of another, importing tabjax changes no global state, and
the docs' table of layers is LAYERS."""
import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cli_helpers import ROOT  # noqa: E402  (the repository, one definition)
PACKAGE = ROOT / "tabjax"
# bottom up; a module may import its own layer and the ones before it. cli holds the flags the
# commands share (the studies' mains use them; it starts a study by name, never by import);
# "util" is the ground floor (the general helpers, each defined once); "registry" is where components come from (under the component packages of model); "entry" is
# the `python -m tabjax.<command>` modules; "comparators" are plugins built on the
# public API alone (see test_comparators_use_only_the_public_api)
LAYERS = ["errors", "util", "registry", "model", "sim", "definitions", "report", "cli", "studies", "bench", "comparators", "entry"]
COMMANDS = ("sweep", "paper", "tune", "worst", "margins", "compare", "identify", "rare")


def _layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "tabjax" or len(parts) < 2:
        return None
    head = parts[1]
    return "entry" if head in COMMANDS or head == "__main__" else head.lstrip("_")


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        name = ".".join(rel.parts).removesuffix(".__init__")
        yield name, ast.parse(path.read_text(), str(path))


def _imports(tree, module):
    """(imported module, imported names) of every import in a module, relative ones resolved."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, ()
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(module.split(".")[: -node.level] + ([base] if base else []))
            yield base, tuple(a.name for a in node.names)


def test_every_module_sits_in_a_known_layer():
    for name, _ in _modules():
        if name == "tabjax":
            continue
        assert _layer(name) in LAYERS, f"{name}: not in a layer ({', '.join(LAYERS)})"



def _layer_table(page: Path) -> dict[str, str]:
    """layer -> the rest of its row, in order, from the page's table whose first column is 'layer'."""
    rows, inside = {}, False
    for line in page.read_text(encoding="utf-8").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")] if line.startswith("|") else None
        if cells and cells[0] == "layer":
            inside = True
        elif inside and cells is None:
            break
        elif inside and not set(cells[0]) <= set("-: "):
            rows[cells[0].strip("`")] = " ".join(cells[1:])
    return rows


@pytest.mark.parametrize("page", ["docs/architecture.md", "README.md"])
def test_the_docs_layer_table_is_this_tests(page):
    """The layer table of docs/architecture.md and of the README names the layers of LAYERS,
    bottom up, and every top-level module and package of tabjax/ sits in a layer; the
    architecture page's row of each names it."""
    table = _layer_table(ROOT / page)
    assert list(table) == LAYERS, f"{page}: the layer table names {list(table)}, LAYERS is {LAYERS}"
    for path in sorted(PACKAGE.iterdir()):
        if path.name == "__init__.py" or not (path.suffix == ".py" or (path / "__init__.py").is_file()):
            continue   # the public API (no layer), caches, data
        layer = _layer(f"tabjax.{path.stem}")
        assert layer in LAYERS, f"tabjax/{path.name}: in no layer of LAYERS ({', '.join(LAYERS)})"
        name = path.name + ("" if path.suffix == ".py" else "/")
        if page == "docs/architecture.md":
            assert f"`{name}`" in table[layer], f"{page}: the row of {layer!r} does not name `{name}`"

def test_layers_import_only_the_layers_below():
    offences = []
    for name, tree in _modules():
        own = _layer(name)
        if own is None:
            continue
        for target, names in _imports(tree, name):
            targets = [target] if target != "tabjax" else [f"tabjax.{n}" for n in names]
            for t in targets:
                layer = _layer(t)
                if layer in LAYERS and LAYERS.index(layer) > LAYERS.index(own):
                    offences.append(f"{name} ({own}) imports {t} ({layer})")
    assert not offences, "\n".join(offences)


def test_comparators_use_only_the_public_api():
    """The literature's comparators come in through the door users' controllers do: ``import
    tabjax`` and its public names, nothing from inside the package."""
    import tabjax

    offences = []
    for name, tree in _modules():
        if _layer(name) != "comparators":
            continue
        for target, names in _imports(tree, name):
            if target == "tabjax":
                offences += [f"{name}: tabjax.{n} is not public" for n in names if n not in tabjax.__all__]
            elif target.startswith("tabjax"):
                offences.append(f"{name} imports {target}")
        for node in ast.walk(tree):  # attribute access: tabjax.X must be public too
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "tabjax":
                if node.attr not in tabjax.__all__:
                    offences.append(f"{name}: tabjax.{node.attr} is not public")
    assert not offences, "\n".join(offences)


def test_no_private_name_is_imported_across_modules():
    """A private module (``from tabjax.sim import _loop as loop``) is imported inside the package;
    a private name of a module (``_helper``) never leaves it."""
    modules = {name for name, _ in _modules()}
    offences = []
    for name, tree in _modules():
        for target, names in _imports(tree, name):
            if target.startswith("tabjax"):
                offences += [f"{name}: from {target} import {n}" for n in names
                             if n.startswith("_") and n != "__version__" and f"{target}.{n}" not in modules]
    assert not offences, "\n".join(offences)


# the modules and functions still over the limits (lines of ast.unparse: comments and blank lines
# aside), each at most as long as it is: the list only shrinks (issue 37: no module over 400
# lines, no function over 80)
MODULE_LINES, FUNCTION_LINES = 400, 80
LONG_MODULES = {}
LONG_FUNCTIONS = {}


def test_no_module_is_a_grab_bag():
    """No module over MODULE_LINES lines but the listed ones, and those no longer than listed."""
    sizes = {name: len(ast.unparse(tree).splitlines()) for name, tree in _modules()}
    over = {k: v for k, v in sizes.items() if v > min(LONG_MODULES.get(k, MODULE_LINES), 520)}
    assert not over, f"modules over {MODULE_LINES} lines (or longer than listed in LONG_MODULES): {over}"


def test_no_function_is_a_grab_bag():
    """No function over FUNCTION_LINES lines but the listed ones, and those no longer than listed."""
    over = {}
    for name, tree in _modules():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = len(ast.unparse(node).splitlines())
                key = f"{name}.{node.name}"
                if lines > LONG_FUNCTIONS.get(key, FUNCTION_LINES):
                    over[key] = lines
    assert not over, f"functions over {FUNCTION_LINES} lines (or longer than listed in LONG_FUNCTIONS): {over}"


SNAPSHOT = """
import json, os, jax
before = (jax.config.jax_enable_x64, os.environ.get("XLA_FLAGS"))
import tabjax, tabjax.sim._batch, tabjax.studies.sweep, tabjax.report.figures
after = (jax.config.jax_enable_x64, os.environ.get("XLA_FLAGS"))
print(json.dumps({"before": before, "after": after}))
"""


@pytest.mark.slow
@pytest.mark.parametrize("flags", [None, "--xla_cpu_use_thunk_runtime=true"])
def test_import_changes_no_global_state(flags):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if flags:
        env["XLA_FLAGS"] = flags
    proc = subprocess.run([sys.executable, "-c", SNAPSHOT], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    state = json.loads(proc.stdout)
    assert state["before"] == state["after"] == [False, flags]


@pytest.mark.slow
def test_configure_cpu_is_opt_in_and_keeps_the_users_flags():
    code = ("import os, tabjax; ok = tabjax.configure_cpu(3); import jax; "
            "print(ok, os.environ['XLA_FLAGS'], len(jax.devices()), tabjax.configure_cpu(), sep='|')")
    env = {**os.environ, "XLA_FLAGS": "--xla_cpu_use_thunk_runtime=true"}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    ok, flags, devices, again = proc.stdout.strip().split('|')
    assert ok == "True" and again == "False"  # the second call comes after the backend started
    assert flags.startswith("--xla_cpu_use_thunk_runtime=true") and "--xla_force_host_platform_device_count=3" in flags
    assert devices == "3"


def test_a_study_run_as_a_module_starts_as_its_command():
    """``python -m tabjax.studies.<x>`` (or tabjax.bench._run) configures the process as
    ``tabjax <x>`` does: its ``__main__`` block goes through cli.run_command, not straight to main."""
    for name, tree in _modules():
        for node in tree.body:
            if (isinstance(node, ast.If) and isinstance(node.test, ast.Compare)
                    and getattr(node.test.left, "id", None) == "__name__"):
                calls = {ast.unparse(n.func) for n in ast.walk(node) if isinstance(n, ast.Call)}
                assert "cli.run_command" in calls or "run_command" in calls, f"{name}: its __main__ block skips cli.run_command"


# import cycles left (issue 37: none); the list only shrinks
KNOWN_CYCLES: list = []


def _import_graph() -> dict:
    """module -> the tabjax modules it imports anywhere in its text (function-level imports too)."""
    modules = dict(_modules())
    graph = {}
    for name, tree in modules.items():
        deps = set()
        for module, names in _imports(tree, name):
            # "from tabjax.sim import _loop" runs the package's __init__ before it, but only a
            # name the __init__ defines (not a module of it) makes the module depend on the __init__
            submodules = [f"{module}.{n}" for n in names if f"{module}.{n}" in modules]
            whole = not names or len(submodules) < len(names)
            for target in ([module] if whole else []) + submodules:
                if target in modules and target != name:
                    deps.add(target)
        graph[name] = deps
    return graph


def _cycles(graph: dict) -> list:
    """The strongly connected components of more than one module (Tarjan's algorithm, iterative)."""
    index, low, on_stack, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                component = set()
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    component.add(w)
                    if w == v:
                        break
                if len(component) > 1:
                    out.append(component)
    return out


def test_the_cycle_finder_finds_a_cycle():
    """The check below on a graph with a known cycle (a -> b -> c -> a) and a tail (d -> a)."""
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycle():
    """No module imports, directly or through others, a module that imports it back (function-level
    imports included), but the cycles listed in KNOWN_CYCLES."""
    found = _cycles(_import_graph())
    new = [sorted(c) for c in found if c not in KNOWN_CYCLES]
    assert not new, f"import cycles: {new}"


# an import inside a function is for an optional extra (its command says which to install when
# it is missing), or one of these, each for the reason given; the list only shrinks
OPTIONAL_EXTRAS = {"diffrax", "evosax", "optimistix", "lineax", "pyarrow", "distributed", "dask", "cloudpickle"}
LAZY_IMPORTS = {
    # the console script answers --help and a usage error without starting JAX
    "tabjax.cli": {"jax", "tabjax.sim"},
    # configure_cpu runs before JAX is imported, and backend_started must not import it
    "tabjax.sim._runtime": {"jax", "jax._src", "sys", "importlib.metadata"},
}


def test_function_level_imports_are_for_optional_extras_only():
    """No module imports inside a function what it could import at its top: a core dependency,
    the standard library or a tabjax module with no cycle to break (LAZY_IMPORTS aside)."""
    found = {}
    for name, tree in _modules():
        for func in ast.walk(tree):
            if not isinstance(func, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(func):
                if isinstance(node, ast.Import):
                    modules = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0:
                    modules = [node.module]
                else:
                    continue
                for module in modules:
                    if module.split(".")[0] not in OPTIONAL_EXTRAS and module not in LAZY_IMPORTS.get(name, set()):
                        found.setdefault(name, set()).add(f"{func.name}: {module}")
    assert not found, f"function-level imports to move to their module's top: {found}"


def test_the_lazy_imports_listed_are_still_there():
    """LAZY_IMPORTS names only imports that exist (an entry outlives its import otherwise)."""
    present = {}
    for name, tree in _modules():
        for func in ast.walk(tree):
            if isinstance(func, (ast.FunctionDef, ast.AsyncFunctionDef)):
                for node in ast.walk(func):
                    if isinstance(node, ast.Import):
                        present.setdefault(name, set()).update(alias.name for alias in node.names)
                    elif isinstance(node, ast.ImportFrom) and node.level == 0:
                        present.setdefault(name, set()).add(node.module)
    stale = {name: modules - present.get(name, set()) for name, modules in LAZY_IMPORTS.items()
             if modules - present.get(name, set())}
    assert not stale, f"LAZY_IMPORTS entries with no such import: {stale}"


def test_public_functions_that_document_their_arguments_use_the_google_style():
    """A function of tabjax.__all__ whose docstring speaks of its arguments (names one as
    ``code``) documents every one under ``Args:``, the style mkdocs.yml declares."""
    import inspect
    import re

    import tabjax

    missing = {}
    for name in tabjax.__all__:
        obj = getattr(tabjax, name)
        if not inspect.isfunction(obj):
            continue
        doc = inspect.getdoc(obj) or ""
        params = [p for p in inspect.signature(obj).parameters if p not in ("self", "cls")]
        if not any(f"``{p}``" in doc for p in params) and "Args:" not in doc:
            continue   # short, the name says enough
        args = doc.split("Args:", 1)[1] if "Args:" in doc else ""
        args = re.split(r"\n(?:Returns|Raises|Yields|Examples?):", args)[0]
        absent = [p for p in params if not re.search(rf"^\s+{p}( \(.*\))?:", args, re.MULTILINE)]
        if absent:
            missing[name] = absent
    assert not missing, f"arguments not under Args: {missing}"


def test_the_tests_are_laid_out_like_the_package():
    """Every test file sits in a folder named after a layer it tests (or project/, for what spans
    them); tests/ itself holds only the shared helpers and references."""
    tests = ROOT / "tests"
    assert not sorted(p.name for p in tests.glob("test_*.py")), "test files directly under tests/"
    folders = {p.name for p in tests.iterdir() if p.is_dir() and any(p.glob("test_*.py"))}
    assert folders <= set(LAYERS) | {"project"}, folders - set(LAYERS) - {"project"}
    for folder in folders:
        assert not list((tests / folder).glob("*/test_*.py")), f"tests/{folder}: nested folders"


# the public modules beside the packages' __init__s (docs/architecture.md, "The public line"):
# each command's entry and study module, the exceptions, the nominal model's terms, the
# component packages' components, the comparators and the report modules users call; every
# other module is private (_name.py), its public names re-exported by its package's __init__
PUBLIC_REPORTS = {"tabjax.report.results", "tabjax.report.figures", "tabjax.report.claims", "tabjax.report.stats"}
# the components chosen per rollout among the others (a friction mixture, a switch between laws)
COMPOSITES = {"tabjax.model.frictions.mixture", "tabjax.model.controllers.switch"}
COMPONENT_ATTRIBUTES = {"tabjax.model.controllers": "CONTROLLER", "tabjax.model.frictions": "MODEL",
                        "tabjax.model.channel": "STAGE", "tabjax.comparators": "CONTROLLER"}


def _public_by_rule(name: str, tree) -> bool:
    package, _, leaf = name.rpartition(".")
    defined = {t.id for node in tree.body if isinstance(node, ast.Assign) for t in node.targets if isinstance(t, ast.Name)}
    return (name == "tabjax" or ((ROOT / Path(*name.split("."))).is_dir() and not leaf.startswith("_"))   # a package
            or _layer(name) == "entry" or name.endswith(".__main__")
            or name in {"tabjax.errors", "tabjax.model.plant"} | PUBLIC_REPORTS | COMPOSITES
            or (package == "tabjax.studies" and leaf in COMMANDS)
            or (package in COMPONENT_ATTRIBUTES and COMPONENT_ATTRIBUTES[package] in defined))


def test_internal_modules_are_private():
    """A module is named without an underscore only when users import or run it by name (the rule
    above); every other is private, and a private module defines no component."""
    wrong = []
    for name, tree in _modules():
        private = any(part.startswith("_") and not part.startswith("__") for part in name.split("."))
        if private == _public_by_rule(name, tree):
            wrong.append(f"{name}: {'private but public by rule' if private else 'public but internal: make it _' + name.rpartition('.')[2] + '.py'}")
    assert not wrong, "\n".join(wrong)


def test_each_package_says_what_it_exports():
    """Every package's __init__ has an __all__ naming only what it has or holds as a module."""
    import importlib

    for path in sorted(PACKAGE.rglob("__init__.py")):
        name = ".".join(path.parent.relative_to(ROOT).parts)
        if name == "tabjax.comparators":
            continue   # plugins, reached through their entry points
        module = importlib.import_module(name)
        assert hasattr(module, "__all__"), f"{name}: no __all__"
        for item in module.__all__:
            assert hasattr(module, item) or (path.parent / f"{item}.py").is_file(), f"{name}.__all__: {item} is not there"


# tabjax.sim._loop, or from tabjax.sim import _loop
PRIVATE_DOTTED = __import__("re").compile(r"tabjax(?:\.\w+)*\._[a-z]\w*|from tabjax(?:\.\w+)* import [\w, ]*\b_[a-z]\w*")


def test_users_are_shown_only_public_modules():
    """The README, the docs, the notebooks, the shipped definitions and the docstrings of the public
    API name no private module as something to import (``tabjax.sim._loop``); they point at its
    file (``tabjax/sim/_loop.py``) when they explain the inside. docs/architecture.md, the contributors' page, is the exception:
    a module added inside the package imports the private ones."""
    found = []
    docs = [p for p in sorted((ROOT / "docs").glob("*.md")) if p.name != "architecture.md"]
    for path in [ROOT / "README.md", *docs, *sorted((ROOT / "notebooks").glob("*.ipynb")),
                 *sorted((ROOT / "sweeps").glob("*.toml"))]:
        for match in PRIVATE_DOTTED.finditer(path.read_text(encoding="utf-8")):
            found.append(f"{path.relative_to(ROOT)}: {match.group(0)}")
    import inspect

    import tabjax

    for name in tabjax.__all__:   # the API page renders these docstrings
        for match in PRIVATE_DOTTED.finditer(inspect.getdoc(getattr(tabjax, name)) or ""):
            found.append(f"the docstring of tabjax.{name}: {match.group(0)}")
    assert not found, "\n".join(found)


def _embedded_code(tree):
    """The string constants of a module that are Python code importing tabjax (what a test or a
    command runs in a fresh process with ``python -c``), parsed."""
    for node in ast.walk(tree):
        if isinstance(node, ast.JoinedStr):   # an f-string: its values as a placeholder name
            text = "".join(v.value if isinstance(v, ast.Constant) else "_value" for v in node.values)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            text = node.value
        else:
            continue
        if "tabjax" in text and "import" in text:
            try:
                yield ast.parse(text)
            except SyntaxError:
                continue   # prose, or a part of an f-string


def test_code_run_in_fresh_processes_imports_what_exists():
    """Every ``from tabjax... import name`` inside a string of the package or the tests (code for
    ``python -c``) names a module or an attribute that exists: an import the AST of the file itself
    does not show."""
    import importlib

    missing = []
    files = sorted(PACKAGE.rglob("*.py")) + sorted((ROOT / "tests").rglob("*.py"))
    for path in files:
        for code in _embedded_code(ast.parse(path.read_text(), str(path))):
            for node in ast.walk(code):
                if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("tabjax") and not node.level:
                    module = importlib.import_module(node.module)
                    for alias in node.names:
                        if not hasattr(module, alias.name) and importlib.util.find_spec(f"{node.module}.{alias.name}") is None:
                            missing.append(f"{path.relative_to(ROOT)}: from {node.module} import {alias.name}")
                elif isinstance(node, ast.Import):
                    for alias in node.names:
                        if alias.name.startswith("tabjax") and importlib.util.find_spec(alias.name) is None:
                            missing.append(f"{path.relative_to(ROOT)}: import {alias.name}")
    assert not missing, "\n".join(missing)
