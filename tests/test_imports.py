"""No import cycle in `cpig_jax` or `envs`, counting the imports inside functions as well as top-level ones.

The graph is read from the source (ast), not from an interpreter: every `import` / `from ... import` in a
module, at any depth, is an edge to the imported module and to each package above it (importing
`cpig_jax.algos.registry` runs `cpig_jax/algos/__init__.py`), except the packages that contain the
importing module (they are being imported already when it runs). Imports under `if TYPE_CHECKING:` never
run and are left out. `python tests/test_imports.py` prints the cycles, if any.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cpig_jax", "envs")


def modules(root: Path, packages: tuple[str, ...]) -> dict[str, Path]:
    """Dotted module name -> source file, for every .py file of `packages` under `root`."""
    found = {}
    for package in packages:
        for file in sorted((root / package).rglob("*.py")):
            parts = file.relative_to(root).with_suffix("").parts
            found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = file
    return found


def _type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(node: ast.AST) -> list[ast.Import | ast.ImportFrom]:
    """Every import statement under `node`, at any depth, except the bodies of `if TYPE_CHECKING:`."""
    found = []
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.If) and _type_checking(child):
            children = child.orelse
        else:
            children = [child]
        for c in children:
            if isinstance(c, ast.Import | ast.ImportFrom):
                found.append(c)
            found += _imports(c)
    return found


def import_graph(root: Path = ROOT, packages: tuple[str, ...] = PACKAGES) -> dict[str, set[str]]:
    """Module -> the modules of `packages` that importing it runs an import of (see the module docstring)."""
    files = modules(root, packages)
    graph = {}
    for name, file in files.items():
        package = name if file.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in _imports(ast.parse(file.read_text(), str(file))):
            if isinstance(node, ast.Import):
                imported = [alias.name for alias in node.names]
            else:
                base = node.module or ""
                if node.level:  # relative: from the importing module's package upwards
                    parts = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(parts + ([base] if base else []))
                imported = [base] + [f"{base}.{alias.name}" for alias in node.names]
            for dotted in imported:
                parts = dotted.split(".")
                for i in range(1, len(parts) + 1):
                    target = ".".join(parts[:i])
                    if target in files and not (name == target or name.startswith(target + ".")):
                        targets.add(target)
        graph[name] = targets
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle (a -> b -> ... -> a) through each group of mutually importing modules (none: [])."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.add(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(group)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return [_cycle_in(graph, group) for group in groups]


def _cycle_in(graph: dict[str, set[str]], group: set[str]) -> list[str]:
    """A shortest cycle through the alphabetically first module of `group` (breadth-first)."""
    start = min(group)
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & group):
                if w == start:
                    return paths[v] + [start]
                if w not in paths:
                    paths[w] = paths[v] + [w]
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"no cycle through {start}")  # a strongly connected group always has one


def test_cpig_jax_and_envs_have_no_import_cycle():
    found = cycles(import_graph())
    assert not found, "import cycles:\n" + "\n".join(" -> ".join(c) for c in found)


def test_the_graph_sees_the_config_registry_edge_and_no_way_back():
    graph = import_graph()
    assert "cpig_jax.algos.registry" in graph["cpig_jax.core.config"]
    assert "cpig_jax.algos" in graph["cpig_jax.core.config"]  # the package runs: its algorithms register
    assert graph["cpig_jax.core.settings"] == set()  # the leaf
    # the registry imports the settings module only (and its package cpig_jax.core, whose __init__ imports
    # nothing)
    assert graph["cpig_jax.algos.registry"] == {"cpig_jax.core", "cpig_jax.core.settings"}
    assert graph["cpig_jax.core"] == set()


def test_a_cycle_through_an_import_inside_a_function_is_found(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from pkg.sub import b\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "b.py").write_text("def f():\n    from .. import c\n")
    (pkg / "c.py").write_text("import typing\nif typing.TYPE_CHECKING:\n    import pkg.a\n")
    graph = import_graph(tmp_path, ("pkg",))
    assert cycles(graph) == []  # c -> a only under TYPE_CHECKING
    (pkg / "c.py").write_text("def g():\n    import pkg.a\n")
    assert cycles(import_graph(tmp_path, ("pkg",))) == [["pkg.a", "pkg.sub.b", "pkg.c", "pkg.a"]]


# The package's folders, lowest layer first: a module may import from its own layer and the ones before it.
# core and algos import each other by design (the trainer builds the registered algorithm; the algorithms
# read the settings, the optimiser and the batch types), so they share a layer.
LAYERS = (("nets", "rl"), ("core", "algos"), ("runs",), ("viz",), ("cli",))


def _folder(module: str) -> str:
    """The role folder of a cpig_jax module ("" for cpig_jax itself and its top-level run.py)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and parts[1] != "run") else ""


def test_every_module_sits_in_a_role_folder():
    top = sorted(p.name for p in (ROOT / "cpig_jax").glob("*.py"))
    assert top == ["__init__.py", "run.py"]  # run.py: `python -m cpig_jax.run`, a shim of cpig_jax.cli.run
    folders = {p.name for p in (ROOT / "cpig_jax").iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert folders == {name for layer in LAYERS for name in layer}
    for init in (ROOT / "cpig_jax").rglob("__init__.py"):
        if "viewer_js" not in init.parts:
            assert ast.get_docstring(ast.parse(init.read_text())), (
                f"{init}: no docstring saying what it holds"
            )


def test_no_module_imports_from_a_later_layer():
    rank = {name: i for i, layer in enumerate(LAYERS) for name in layer}
    nets_rl = {"nets", "rl"}
    for module, targets in import_graph().items():
        if not module.startswith("cpig_jax.") or not _folder(module):
            continue
        for target in targets:
            if target.startswith("cpig_jax.") and _folder(target):
                assert rank[_folder(target)] <= rank[_folder(module)], f"{module} imports {target}"
                if _folder(module) in nets_rl:  # the leaves: building blocks that know no trainer
                    assert _folder(target) in nets_rl, f"{module} imports {target}"


def test_console_scripts_and_the_run_shim_point_at_the_commands():
    import importlib
    import tomllib

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert set(scripts) == {"cpig-run", "cpig-render", "cpig-report"}
    for target in scripts.values():
        module, _, attr = target.partition(":")
        assert callable(getattr(importlib.import_module(module), attr)), target
    from cpig_jax import run
    from cpig_jax.cli import run as cli_run

    assert run.main is cli_run.main  # `python -m cpig_jax.run` runs the same command as cpig-run


if __name__ == "__main__":
    found = cycles(import_graph())
    print("\n".join(" -> ".join(c) for c in found) or "no import cycle")
    sys.exit(1 if found else 0)
