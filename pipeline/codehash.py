"""The code part of a stage's cache key: a digest of the stage module and of every project module it
imports, transitively, so an edited algorithm module reruns exactly the stages that use it.

Imports are read from the source (`ast`), lazy ones inside functions included, without importing
anything. A module is hashed by its syntax tree, so comments and formatting leave keys alone while any
change of code or of a docstring does not. Modules of third-party packages are not followed: their
versions belong to the environment (run.json records them), not to the cache key.
"""
from __future__ import annotations

import ast
import hashlib
from functools import lru_cache
from pathlib import Path

PROJECT_PACKAGES = ("stages", "schemas")  # stages import only these (never pipeline/)
ROOT = Path(__file__).resolve().parents[1]


def module_file(name: str, root: Path = ROOT) -> Path | None:
    """The source file of a project module (a package's __init__.py), None when there is none."""
    base = root.joinpath(*name.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _imported_names(tree: ast.AST, module: str, is_package: bool) -> set[str]:
    """Dotted names of the modules an import statement may load, relative imports resolved."""
    package = module if is_package else module.rpartition(".")[0]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[: len(parts) - (node.level - 1)])
                base = f"{base}.{node.module}" if node.module else base
            else:
                base = node.module or ""
            names.add(base)
            # `from pkg import name` loads pkg.name when it is a submodule
            names.update(f"{base}.{alias.name}" for alias in node.names)
    return names


def _with_parents(name: str) -> list[str]:
    """Importing a.b.c runs a/__init__.py and a/b/__init__.py too."""
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


@lru_cache(maxsize=None)
def _module_info(name: str, root: Path) -> tuple[str, frozenset[str]] | None:
    """(digest of the module's syntax tree, the project modules it imports) or None when not a project file."""
    path = module_file(name, root)
    if path is None:
        return None
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    imported = set()
    for dotted in _imported_names(tree, name, path.name == "__init__.py"):
        if dotted.split(".")[0] in PROJECT_PACKAGES:
            imported.update(_with_parents(dotted))
    digest = hashlib.sha256(ast.dump(tree).encode()).hexdigest()
    return digest, frozenset(imported)


def module_closure(name: str, root: Path = ROOT) -> dict[str, str]:
    """Project module name -> digest, for `name` and everything it imports, transitively."""
    seen: dict[str, str] = {}
    todo = _with_parents(name)
    while todo:
        current = todo.pop()
        if current in seen:
            continue
        info = _module_info(current, root)
        if info is None:
            continue  # `from pkg import constant`: no module of that name
        seen[current], imported = info
        todo.extend(sorted(imported - seen.keys()))
    return seen


def code_digest(name: str, root: Path = ROOT) -> str:
    """One digest of the closure of `name`: changes when any module the stage can run changes."""
    closure = module_closure(name, root)
    text = "\n".join(f"{module} {digest}" for module, digest in sorted(closure.items()))
    return hashlib.sha256(text.encode()).hexdigest()
