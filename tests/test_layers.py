"""The package is a stack of layers (docs/design.md §10): every import inside safe_shield and
safe_shield_envs, at module level, inside functions and under ``if TYPE_CHECKING:``, goes down
the layers or stays within one, the imports form a directed acyclic graph of modules, and no
function imports one of our own modules.

An import inside a function or under ``TYPE_CHECKING`` does not run at import time, so it can
hide a cycle that Python never trips over: two modules that need each other. The rules count
them all, so that a module's dependencies are what its imports say, in one direction."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"safe_shield": ROOT / "safe_shield",
            "safe_shield_envs": ROOT / "envs" / "safe_shield_envs"}


def _modules() -> dict[str, Path]:
    """Dotted module name -> file, for every module of the packages."""
    found = {}
    for name, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            parts = [name, *path.relative_to(folder).with_suffix("").parts]
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def _imports(tree: ast.Module) -> list[ast.Import | ast.ImportFrom]:
    """Every import statement of a module, at any depth."""
    return [node for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))]


def _function_imports(tree: ast.Module) -> list[ast.Import | ast.ImportFrom]:
    """Import statements inside a function (or method) of a module."""
    return [node for function in ast.walk(tree)
            if isinstance(function, (ast.FunctionDef, ast.AsyncFunctionDef))
            for node in ast.walk(function) if isinstance(node, (ast.Import, ast.ImportFrom))]


def _is_own(node: ast.Import | ast.ImportFrom) -> bool:
    """Whether ``node`` imports one of our own modules."""
    if isinstance(node, ast.ImportFrom):
        if node.level:  # relative: within the package
            return True
        names = [node.module or ""]
    else:
        names = [alias.name for alias in node.names]
    return any(name.split(".")[0] in PACKAGES for name in names)


def _chain(module: str) -> list[str]:
    """``module`` and the packages above it: a.b.c -> [a.b.c, a.b, a]."""
    parts = module.split(".")
    return [".".join(parts[:i]) for i in range(len(parts), 0, -1)]


def import_graph() -> dict[str, set[str]]:
    """Module -> the modules of the packages it imports, at any depth.

    Importing ``a.b.c`` runs ``a``, ``a.b`` and ``a.b.c``; the packages above the importing
    module are already running and count only when a name is read from them
    (``from .. import SafeWrapper``), not for importing one of their submodules
    (``from . import report``).
    """
    modules = _modules()
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        is_package = path.name == "__init__.py"
        package = module if is_package else module.rpartition(".")[0]
        running = set(_chain(module)[1:])
        edges = graph[module]
        for node in _imports(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    edges |= set(_chain(alias.name)) - running
                continue
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            edges |= set(_chain(base)) - running
            for alias in node.names:
                if f"{base}.{alias.name}" in modules:
                    edges.add(f"{base}.{alias.name}")
                else:  # a name defined by `base` itself
                    edges.add(base)
        graph[module] = {t for t in edges if t in modules and t != module}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as a list of modules (first repeated last), or None."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for child in sorted(graph[node]):
            if state.get(child) == 1:
                return path[path.index(child):] + [child]
            if child not in state and (cycle := visit(child)) is not None:
                return cycle
        state[node] = 2
        path.pop()
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)) is not None:
            return cycle
    return None


def test_the_finder_sees_a_cycle() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_the_graph_holds_known_edges() -> None:
    graph = import_graph()
    assert "safe_shield.experiments.configurations" in graph["safe_shield.experiments.compare"]
    assert "safe_shield.cmdp" in graph["safe_shield_envs.base"]
    # Registration imports no env module. (Its env classes, like the SB3-bound names of
    # integrations.sb3, are a lazy facade: importlib on first access, from a package to its
    # own submodules, which the graph does not see.)
    assert graph["safe_shield_envs"] == set()


@pytest.mark.parametrize("package", list(PACKAGES))
def test_no_import_cycles(package: str) -> None:
    graph = import_graph()
    assert any(m.startswith(package) for m in graph)
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph) or [])


def test_the_graph_sees_hidden_imports(tmp_path: Path) -> None:
    source = ("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from . import a\n"
              "def f():\n    from .b import g\n    import numpy\n")
    tree = ast.parse(source)
    assert len(_imports(tree)) == 4  # typing, a, b.g, numpy
    assert [_is_own(node) for node in _function_imports(tree)] == [True, False]


def test_no_function_imports_our_own_modules() -> None:
    """Lazy imports are for optional third-party dependencies (matplotlib, ray, torch, ...);
    one of our modules needed inside a function is a dependency to state at the top."""
    found = [f"{path.relative_to(ROOT)}:{node.lineno}: {ast.unparse(node)}"
             for path in _modules().values()
             for node in _function_imports(ast.parse(path.read_text(), str(path)))
             if _is_own(node)]
    assert found == [], "\n".join(found)


#: The architecture, bottom to top: a module may import modules of its own layer or of layers
#: below it, never above. Each entry lists module names relative to ``safe_shield`` (a name
#: covers its submodules); ``safe_shield_envs`` names are absolute.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("foundations", ("errors", "tolerances", "config", "schedule", "_io", "_validation",
                     "safe_shield_envs:package")),
    ("models", ("cmdp", "policy", "bounds", "evaluation", "abstraction")),
    ("interval store", ("intervals",)),
    ("confidence sets", ("confidence", "counts", "factored", "starts", "_state")),
    ("programs", ("lp", "dp")),
    ("certification", ("certify",)),
    ("planning", ("planning", "policies")),
    ("monitor", ("monitor",)),
    ("shield", ("shield",)),
    ("public names", ("safe_shield:package",)),
    ("environments", ("safe_shield_envs",)),
    ("agents", ("agents",)),
    ("integrations", ("integrations",)),
    ("experiments", ("experiments",)),
    ("command line", ("cli", "__main__")),
)


def layer_of(module: str) -> int:
    """Index in :data:`LAYERS` of ``module``'s layer (the longest matching name)."""
    best, length = -1, -1
    for index, (_, names) in enumerate(LAYERS):
        for name in names:
            if name.endswith(":package"):  # the package's own __init__, not its submodules
                if module == name.removesuffix(":package"):
                    return index
                continue
            full = name if name.startswith("safe_shield_envs") else f"safe_shield.{name}"
            if (module == full or module.startswith(full + ".")) and len(full) > length:
                best, length = index, len(full)
    if best < 0:
        raise KeyError(f"{module} has no layer in LAYERS: place it")
    return best


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """The edges of ``graph`` that import from a higher layer, as readable lines."""
    return [f"{module} ({LAYERS[layer_of(module)][0]}) imports {target} "
            f"({LAYERS[layer_of(target)][0]})"
            for module, targets in sorted(graph.items()) for target in sorted(targets)
            if layer_of(target) > layer_of(module)]


def test_the_layer_check_sees_an_upward_import() -> None:
    assert layer_of("safe_shield") > layer_of("safe_shield.shield.wrapper")
    assert layer_of("safe_shield_envs") < layer_of("safe_shield_envs.simple")
    graph = {"safe_shield.certify": {"safe_shield.shield.wrapper"},
             "safe_shield.shield.wrapper": {"safe_shield.certify"}}
    assert upward_imports(graph) == [
        "safe_shield.certify (certification) imports safe_shield.shield.wrapper (shield)"]


def test_every_module_has_a_layer() -> None:
    for module in import_graph():
        layer_of(module)


def test_imports_go_down_the_layers() -> None:
    found = upward_imports(import_graph())
    assert found == [], "\n".join(found)
