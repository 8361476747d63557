"""The house rules, kept by a test rather than by review (docs/architecture.md, "Rooms").

* every module of the package is at most ``MAX_MODULE_LINES`` lines;
* every function or method is at most ``MAX_FUNCTION_LINES`` lines (decorators to last line);
* no import circle between the package's modules, lazy imports inside functions included;
* no module takes another module's private name (``from x import _y`` or ``x._y``): a shared
  thing is public in its owner.

Run ``python test/test_house.py`` for the whole list of what breaks a rule today.
"""

from __future__ import annotations

import ast
import re
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parent.parent / "drift_observer"
MAX_MODULE_LINES = 700
MAX_FUNCTION_LINES = 60


def _sources() -> list[Path]:
    return sorted(PKG.rglob("*.py"))


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {_module_name(p): p for p in _sources()}


def _package_of(path: Path) -> str:
    mod = _module_name(path)
    return mod if path.name == "__init__.py" else mod.rpartition(".")[0]


def _resolve(path: Path, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = _package_of(path).split(".")
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imported_names(path: Path) -> Iterator[tuple[int, str, str | None]]:
    """(line, module, name) of every import: ``name`` is None for ``import module``."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name, None
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(path, node)
            for alias in node.names:
                yield node.lineno, target, alias.name


def _edges(path: Path) -> set[str]:
    """The package's modules that ``path`` imports (a ``from pkg import mod`` counts as mod)."""
    found: set[str] = set()
    for _line, module, name in _imported_names(path):
        if name is not None and f"{module}.{name}" in MODULES:
            found.add(f"{module}.{name}")
        elif module in MODULES:
            found.add(module)
    found.discard(_module_name(path))
    # a package's __init__ is imported with every submodule: not a dependency of its own
    return {m for m in found if not (MODULES[m].name == "__init__.py" and _is_parent(m, path))}


def _is_parent(module: str, path: Path) -> bool:
    return _module_name(path).startswith(module + ".")


def _functions(tree: ast.AST) -> Iterator[ast.FunctionDef | ast.AsyncFunctionDef]:
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield node


def long_modules() -> list[str]:
    out = []
    for path in _sources():
        n = len(path.read_text(encoding="utf-8").splitlines())
        if n > MAX_MODULE_LINES:
            out.append(f"{_module_name(path)}: {n} lines")
    return out


def long_functions() -> list[str]:
    out = []
    for path in _sources():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        for fn in _functions(tree):
            first = min([fn.lineno] + [d.lineno for d in fn.decorator_list])
            n = (fn.end_lineno or fn.lineno) - first + 1
            if n > MAX_FUNCTION_LINES:
                out.append(f"{_module_name(path)}:{fn.lineno} {fn.name}: {n} lines")
    return out


def circles() -> list[str]:
    graph = {m: _edges(p) for m, p in MODULES.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[str] = []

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
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(" <-> ".join(sorted(comp)))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10000))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def private_imports() -> list[str]:
    """``from drift_observer.x import _y`` and ``module._y`` on an imported package module."""
    out = []
    for path in _sources():
        me = _module_name(path)
        aliases: dict[str, str] = {}
        for line, module, name in _imported_names(path):
            if not module.startswith("drift_observer"):
                continue
            if name is None:
                aliases[module.split(".")[0]] = module
                continue
            full = f"{module}.{name}"
            if full in MODULES:
                aliases[name] = full
                if _private(name) and module != _package_of(path):
                    pass  # a private module of another package: see below
            if _private(name) and full not in MODULES and module != me:
                out.append(f"{me}:{line} takes {module}.{name}")
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and _private(node.attr)
                and isinstance(node.value, ast.Name)
                and node.value.id in aliases
                and aliases[node.value.id] != me
            ):
                out.append(f"{me}:{node.lineno} takes {aliases[node.value.id]}.{node.attr}")
    return out


def _own_private_attributes(cls: ast.ClassDef) -> set[str]:
    """The private attributes a class assigns on ``self`` or declares in its body."""
    names: set[str] = set()
    for node in ast.walk(cls):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            if node.value.id in ("self", "cls") and isinstance(node.ctx, ast.Store):
                names.add(node.attr)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            names.add(node.name)
    for stmt in cls.body:
        if isinstance(stmt, ast.Assign):
            names |= {t.id for t in stmt.targets if isinstance(t, ast.Name)}
        if isinstance(stmt, ast.Expr) and isinstance(stmt.value, ast.Constant):
            continue
    return names


def _foreign_private(node: ast.AST, own: set[str]) -> Iterator[ast.Attribute]:
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.ClassDef):
            yield from _foreign_private(child, _own_private_attributes(child))
            continue
        if (
            isinstance(child, ast.Attribute)
            and _private(child.attr)
            and not (isinstance(child.value, ast.Name) and child.value.id in ("self", "cls"))
            and child.attr not in own
        ):
            yield child
        yield from _foreign_private(child, own)


def private_attributes() -> list[str]:
    """``other._x`` on an object of another class (``self._x`` and a class's own kind are fine).

    Inside a class, ``other._x`` is allowed when that class itself has ``_x`` (a method that
    combines two objects of its own kind, or a ``from_dict`` that fills a new one).
    """
    out = []
    for path in _sources():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        me = _module_name(path)

        out += [f"{me}:{n.lineno} {ast.unparse(n)}" for n in _foreign_private(tree, set())]
    return out


RULES = {
    "module over 700 lines": long_modules,
    "function over 60 lines": long_functions,
    "import circle": circles,
    "private name across modules": private_imports,
    "private attribute of another class": private_attributes,
}


@pytest.mark.parametrize("rule", sorted(RULES))
def test_house_rule(rule: str) -> None:
    broken = RULES[rule]()
    assert not broken, f"{rule}:\n  " + "\n  ".join(broken)


if __name__ == "__main__":
    for rule, check in RULES.items():
        broken = check()
        print(f"== {rule}: {len(broken)}")
        for item in broken:
            print("  " + item)


def test_architecture_names_every_module() -> None:
    """docs/architecture.md's tree names every module of the package, in its folder, and no
    module that is not there."""
    doc = (PKG.parent / "docs" / "architecture.md").read_text(encoding="utf-8")
    tree = doc.split("```", 2)[1]
    named: set[str] = set()
    folder = ""
    package = tree.split("drift_observer/\n", 1)[1]
    package = package[: re.search(r"^\S", package, re.M).start()]  # type: ignore[union-attr]
    for line in package.splitlines():
        depth = len(line) - len(line.lstrip(" "))
        head = line.strip().split("  ")[0]
        if depth == 2:  # a top-level module or a folder of the package
            folder = head if head.endswith("/") else ""
        elif depth < 2:
            folder = ""
        for name in head.replace(",", " ").split():
            if name.endswith(".py") and depth >= 2:
                named.add((folder if depth > 2 else "") + name)
    actual = {str(p.relative_to(PKG)) for p in _sources() if p.name != "__init__.py"}
    assert sorted(actual - named) == [], "modules missing from docs/architecture.md"
    assert sorted(named - actual) == [], "docs/architecture.md names modules that are gone"
