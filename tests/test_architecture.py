"""docs/ARCHITECTURE.md's layering holds for the code: every module is in its table, imports
(``import x`` and ``from x import y``, at any depth: inside functions too) go only downwards
between layers and, within one, to a module listed before, and there is no import cycle; the
rooms stay small; a family is looked up by name only where a name is read from input."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: (importer, imported): the upward imports the document names as its exceptions.
NAMED_EXCEPTIONS: set[tuple[str, str]] = set()
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 80
#: Where a function may be longer: the click commands and the benchmarks' scripts.
LONG_FUNCTIONS_ALLOWED = ("cli/", "ghp_pyro/benchmarks/")
#: The modules that read a family's name from input (flags, a config file, a run directory's
#: config.yaml, a Ray task's config) and so call ``get_family``.
NAME_READERS = {"cli/main.py", "cli/pearl.py", "ghp_pyro/config.py", "ghp_pyro/adaptation.py",
                "ghp_pyro/sweep.py", "ghp_pyro/baselines/pearl/config.py",
                "ghp_pyro/baselines/pearl/pearl_run.py", "ghp_pyro/benchmarks/fit.py",
                "ghp_pyro/benchmarks/svi.py", "ghp_pyro/benchmarks/storage.py",
                "ghp_pyro/envs/families.py"}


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


def _imports(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` of every ghp_pyro module ``path`` imports, at any depth; ``from
    ghp_pyro.x import y`` counts as ``ghp_pyro.x.y`` where that is a module."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
            found += [(node.lineno, f"{node.module}.{a.name}") for a in node.names
                      if _is_module(f"{node.module}.{a.name}")]
    return [(line, m) for line, m in found if m == "ghp_pyro" or m.startswith("ghp_pyro.")]


def _path_of(module: str) -> Path | None:
    parts = module.split(".")[1:]
    roots = {"models": "models", "cli": "cli"}
    if parts and parts[0] in roots:
        base, parts = ROOT / roots[parts[0]], parts[1:]
    else:
        base = ROOT / "ghp_pyro"
    for candidate in (base.joinpath(*parts).with_suffix(".py") if parts else None,
                      base.joinpath(*parts, "__init__.py")):
        if candidate is not None and candidate.exists():
            return candidate
    return None


def _is_module(module: str) -> bool:
    return _path_of(module) is not None


def test_imports_follow_the_layers():
    order = _table_order()
    wrong = []
    for path in _sources():
        importer = _owner(_module(str(path.relative_to(ROOT))), order)
        for lineno, module in _imports(path):
            imported = _owner(module, order)
            if imported in (None, importer) or (importer, imported) in NAMED_EXCEPTIONS:
                continue
            (imported_layer, imported_place), (layer, place) = order[imported], order[importer]
            if imported_layer < layer or (imported_layer == layer and imported_place > place):
                where = "a layer above" if imported_layer < layer else "listed after it"
                wrong.append(f"{path.relative_to(ROOT)}:{lineno} imports {module} ({where})")
    assert not wrong, "\n".join(wrong)


def test_no_module_of_the_package_imports_itself_round_a_circle():
    """Modules (a package's ``__init__`` is its own node) never reach themselves again by
    following their imports, inside functions included."""
    graph = {}
    for path in [p for top in ("ghp_pyro", "models", "cli") for p in (ROOT / top).rglob("*.py")]:
        name = _module(str(path.relative_to(ROOT))).removesuffix(".__init__")
        graph[name] = {m for _, m in _imports(path) if _is_module(m) and m != name}
    cycles, state = [], {}

    def visit(node: str, stack: list[str]) -> None:
        state[node] = "open"
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                cycles.append(" -> ".join(stack[stack.index(nxt):] + [node, nxt]))
            elif nxt not in state:
                visit(nxt, stack + [node])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            visit(node, [])
    # a package's __init__ re-exporting its modules, which import each other, is no circle
    cycles = [c for c in cycles if not _through_own_init(c)]
    assert not cycles, "\n".join(cycles)


def _through_own_init(cycle: str) -> bool:
    """A cycle through a package and its own submodule (``pkg -> pkg.mod -> pkg``): the
    ``__init__`` importing what it re-exports, which Python resolves without a circle."""
    nodes = cycle.split(" -> ")
    return any(b.startswith(a + ".") or a.startswith(b + ".") for a, b in zip(nodes, nodes[1:]))


def test_the_rooms_stay_small():
    too_long = []
    for path in [p for top in ("ghp_pyro", "models") for p in sorted((ROOT / top).rglob("*.py"))]:
        name, text = str(path.relative_to(ROOT)), path.read_text()
        if len(text.splitlines()) > MAX_MODULE_LINES:
            too_long.append(f"{name}: {len(text.splitlines())} lines")
        if name.startswith(LONG_FUNCTIONS_ALLOWED):
            continue
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    too_long.append(f"{name}:{node.lineno} {node.name}: {lines} lines")
    assert not too_long, "\n".join(too_long)


def test_a_family_is_looked_up_by_name_only_where_a_name_is_read():
    callers = set()
    for path in [p for top in ("ghp_pyro", "models", "cli") for p in (ROOT / top).rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                    and node.func.id == "get_family"):
                callers.add(str(path.relative_to(ROOT)))
    assert callers <= NAME_READERS, sorted(callers - NAME_READERS)
