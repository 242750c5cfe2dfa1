"""docs/ARCHITECTURE.md's layering holds for the code: every module is in its table, and
imports go only downwards between layers and, within one, to a module listed before."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: (importer, imported): the upward imports the document names as its exceptions.
NAMED_EXCEPTIONS = {("ghp_pyro.evaluation", "ghp_pyro.plots")}


def _module(path: str) -> str:
    """``cli/main.py`` -> ``ghp_pyro.cli.main`` (setuptools' package-dir), ``planning/`` ->
    ``ghp_pyro.planning``."""
    path = path.rstrip("/")
    if path.startswith(("models/", "cli/")):
        path = "ghp_pyro/" + path
    return path.removesuffix(".py").replace("/", ".")


def _table_order() -> dict[str, tuple[int, int]]:
    """Each module named in the table's 'where' column -> (its layer, its place)."""
    order, layers, layer = {}, [], None
    for line in (ROOT / "docs" / "ARCHITECTURE.md").read_text().splitlines():
        cells = line.split("|")
        if not line.startswith("| ") or len(cells) < 4 or "`" not in cells[2]:
            continue
        if cells[1].strip():
            layer = cells[1].strip()
            layers.append(layer)
        for path in re.findall(r"`([^`]+)`", cells[2]):
            order[_module(path)] = (len(layers) - 1, len(order))
    return order


def _owner(module: str, order: dict) -> str | None:
    """The table's entry a module belongs to (a package's entry covers its modules)."""
    owners = [m for m in order if module == m or module.startswith(m + ".")]
    return max(owners, key=len) if owners else None


def _sources() -> list[Path]:
    return [p for top in ("ghp_pyro", "models", "cli") for p in sorted((ROOT / top).rglob("*.py"))
            if p.name != "__init__.py"]


def test_every_module_is_in_the_table():
    order = _table_order()
    unlisted = [str(p.relative_to(ROOT)) for p in _sources()
                if _owner(_module(str(p.relative_to(ROOT))), order) is None]
    assert not unlisted, f"modules docs/ARCHITECTURE.md does not place: {unlisted}"


def test_imports_follow_the_layers():
    order = _table_order()
    wrong = []
    for path in _sources():
        importer = _owner(_module(str(path.relative_to(ROOT))), order)
        for node in ast.walk(ast.parse(path.read_text())):
            if not (isinstance(node, ast.ImportFrom) and node.module
                    and node.module.startswith("ghp_pyro")):
                continue
            imported = _owner(node.module, order)
            if imported in (None, importer) or (importer, imported) in NAMED_EXCEPTIONS:
                continue
            (imported_layer, imported_place), (layer, place) = order[imported], order[importer]
            if imported_layer < layer or (imported_layer == layer and imported_place > place):
                where = "a layer above" if imported_layer < layer else "listed after it"
                wrong.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {node.module} "
                             f"({where})")
    assert not wrong, "\n".join(wrong)
