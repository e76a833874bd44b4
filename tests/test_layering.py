"""The layers, read statically from the source: dependencies flow one way, without cycles or private reach-ins.

sim (the world, the vehicle, the SITL) <- policy (learning) <- bridge (the companion computer) <- lab (the
workstation's evaluation, replay and reports) <- snakefly (the command line that joins them). Every import of
a project module, at the top of a file or inside a function (not under `if TYPE_CHECKING:`), must point at its
own layer or one below; the project's modules import each other without a cycle; and no module takes a
private name (`_name`) of another. What the companion-computer install imports at run time (neither torch nor
JSBSim) is tests/test_bridge_noimport.py's.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LAYERS = ("sim", "policy", "bridge", "harness", "lab", "snakefly")


def _modules() -> dict[str, Path]:
    out = {}
    for package in LAYERS:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = path
    return out


MODULES = _modules()


def _project_module(name: str) -> str | None:
    """The project module a dotted import names (the longest prefix that is one), or None."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    """ids of the nodes inside `if TYPE_CHECKING:` blocks (imports there are for annotations only)."""
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            for child in node.body:
                skip.update(id(n) for n in ast.walk(child))
    return skip


def _imports(module: str) -> list[tuple[int, str, list[str]]]:
    """(line, imported project module, names taken from it) of every run-time import in `module`."""
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8"))
    skip = _type_checking_nodes(tree)
    out = []
    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for alias in node.names:
                target = _project_module(alias.name)
                if target is not None:
                    out.append((node.lineno, target, []))
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for alias in node.names:
                submodule = _project_module(f"{node.module}.{alias.name}")
                if submodule is not None and submodule != _project_module(node.module):
                    out.append((node.lineno, submodule, []))  # `from sim import render`: the module itself
                else:
                    target = _project_module(node.module)
                    if target is not None:
                        out.append((node.lineno, target, [alias.name]))
    return out


def _layer(module: str) -> int:
    return LAYERS.index(module.split(".")[0])


def test_every_layer_imports_only_its_own_and_lower_layers() -> None:
    upward = [f"{MODULES[m].relative_to(ROOT)}:{line}: {m} imports {target}"
              for m in MODULES for line, target, _ in _imports(m) if _layer(target) > _layer(m)]
    assert not upward, "imports against the layers (sim <- policy <- bridge <- lab <- snakefly):\n" + "\n".join(upward)


def test_no_import_cycles() -> None:
    graph: dict[str, set[str]] = defaultdict(set)
    for m in MODULES:
        graph[m].update(target for _, target, _ in _imports(m) if target != m)
    # Tarjan's strongly connected components, iteratively; a component of more than one module is a cycle.
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    counter = 0
    for root in MODULES:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    cycles.append(sorted(component))
    assert not cycles, "modules that import each other in a circle: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_no_private_name_is_taken_from_another_module() -> None:
    taken = []
    for m in MODULES:
        tree = ast.parse(MODULES[m].read_text(encoding="utf-8"))
        imported_as = {}  # local name -> project module, for `import x.y as z` / `from x import module`
        for line, target, names in _imports(m):
            taken += [f"{MODULES[m].relative_to(ROOT)}:{line}: {m} imports {target}.{n}" for n in names
                      if n.startswith("_") and not n.startswith("__") and target != m]
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                for alias in node.names:
                    sub = _project_module(f"{node.module}.{alias.name}")
                    if sub is not None and sub != _project_module(node.module):
                        imported_as[alias.asname or alias.name] = sub
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    if alias.asname and _project_module(alias.name) == alias.name:
                        imported_as[alias.asname] = alias.name
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                    and node.value.id in imported_as and node.attr.startswith("_") \
                    and not node.attr.startswith("__") and imported_as[node.value.id] != m:
                taken.append(f"{MODULES[m].relative_to(ROOT)}:{node.lineno}: {m} uses "
                             f"{imported_as[node.value.id]}.{node.attr}")
    assert not taken, "private names used across modules (make them public where they belong):\n" + "\n".join(taken)
