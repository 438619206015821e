"""The packages' layering, read from their source: private names stay in their module, imports run down.

A name starting with ``_`` is its module's own. A helper several modules use lives in a
private module (``calibration/_arrays.py``, ``_validate.py``, ``_errors.py``) under a plain
name; importing from such a module is how it is shared. The numeric core knows nothing of
Prefect nor of the test city (``twincity``), and nothing in it or in the tasks imports the flows.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("calibration", "tasks", "flows", "twincity")


def _sources() -> list[Path]:
    return sorted(p for package in PACKAGES for p in (ROOT / package).rglob("*.py"))


def _module_name(source: Path) -> str:
    parts = source.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_module(dotted: str) -> bool:
    """Return whether ``dotted`` names a module or package of this repository."""
    path = ROOT.joinpath(*dotted.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def private_imports(tree: ast.Module, module: str) -> list[str]:
    """Return the private names ``module`` takes from another module: ``from x import _y`` and ``x._y``.

    A name taken from a private module (its own name starts with ``_``) is allowed, and so
    is importing a private module itself (``from flows import _lifetime``).
    """
    found = []
    aliases: dict[str, str] = {}  # local name -> the repository module it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in PACKAGES:
                    aliases[alias.asname or alias.name] = alias.name
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                dotted = f"{node.module}.{alias.name}"
                if _is_module(dotted):
                    aliases[alias.asname or alias.name] = dotted
                elif (alias.name.startswith("_") and not node.module.split(".")[-1].startswith("_")
                      and node.module != module):
                    found.append(f"line {node.lineno}: from {node.module} import {alias.name}")
    for node in ast.walk(tree):
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                and node.attr.startswith("_") and not node.attr.startswith("__")):
            target = aliases[node.value.id]
            if not target.split(".")[-1].startswith("_") and not _is_module(f"{target}.{node.attr}"):
                found.append(f"line {node.lineno}: {node.value.id}.{node.attr} ({target})")
    return found


def imported_modules(tree: ast.Module) -> set[str]:
    """Return the top-level packages a module imports."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_the_checker_finds_private_imports():
    tree = ast.parse("from calibration.cleaning import _first_per_trip, clean_trips\n"
                     "from calibration._arrays import route_codes\n"
                     "from flows import _lifetime\n"
                     "from calibration import io\n"
                     "io._private_thing\nio.UMASK\n_lifetime._hidden\n")
    assert private_imports(tree, "tasks.example") == [
        "line 1: from calibration.cleaning import _first_per_trip", "line 5: io._private_thing (calibration.io)"]


def test_no_module_takes_another_modules_private_names():
    found = {str(source.relative_to(ROOT)): hits for source in _sources()
             if (hits := private_imports(ast.parse(source.read_text(), str(source)), _module_name(source)))}
    assert not found, (f"modules use another module's private names: {found}. Move a helper that "
                       "several modules share into a private module (calibration/_arrays.py, "
                       "_validate.py) under a plain name.")


def test_the_core_knows_nothing_of_prefect_or_the_twin_and_nothing_imports_the_flows():
    for source in _sources():
        package = source.relative_to(ROOT).parts[0]
        imported = imported_modules(ast.parse(source.read_text(), str(source)))
        if package == "calibration":
            assert not imported & {"prefect", "tasks", "flows", "twincity"}, \
                f"{source.relative_to(ROOT)} imports {imported}"
        if package == "tasks":
            assert "flows" not in imported, f"{source.relative_to(ROOT)} imports the flows"
