"""docs/ARCHITECTURE.md's layering holds for the code: every module is in its table, imports
(``import x`` and ``from x import y``, at any depth: inside functions too) go only downwards
between layers and, within one, to a module listed before, and there is no import cycle; the
rooms stay small; a family is looked up by name only where a name is read from input."""

from __future__ import annotations

import ast
import os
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
NAME_READERS = {"cli/common.py", "cli/main.py", "cli/pearl.py", "ghp_pyro/config.py",
                "ghp_pyro/adaptation.py", "ghp_pyro/run_dir.py",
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
    assert {"cli/main.py", "ghp_pyro/config.py"} <= callers  # the scan sees the calls it checks


def _private_uses(path: Path, root: Path = ROOT) -> list[str]:
    """Each private name of the package ``path`` reaches, ``file:line: what`` in line order:
    one imported (``from ghp_pyro.x import _y``, ``import ghp_pyro._x``) or read as an
    attribute of what it imported from the package (``claims._y``, ``ghp_pyro.claims._y``,
    ``RunDir._y``)."""
    tree, found, bound = ast.parse(path.read_text()), [], set()

    def private(name: str) -> bool:
        return name.startswith("_") and not name.startswith("__")

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "ghp_pyro":
                    bound.add(a.asname or "ghp_pyro")
                    if any(private(part) for part in a.name.split(".")):
                        found.append(f"{path.relative_to(root)}:{node.lineno}: import {a.name}")
        elif (isinstance(node, ast.ImportFrom) and node.level == 0
              and (node.module or "").split(".")[0] == "ghp_pyro"):
            for a in node.names:
                bound.add(a.asname or a.name)
                if private(a.name) or any(private(p) for p in node.module.split(".")):
                    found.append(f"{path.relative_to(root)}:{node.lineno}: from {node.module} "
                                 f"import {a.name}")
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and private(node.attr):
            base = node.value
            while isinstance(base, ast.Attribute):
                base = base.value
            if isinstance(base, ast.Name) and base.id in bound:
                found.append(f"{path.relative_to(root)}:{node.lineno}: {ast.unparse(node)}")
    return sorted(found, key=lambda f: int(f.split(":")[1]))


#: The one study that reaches a private name: the SVI step's A/B swaps the optimizer's
#: choice of Adam kernel, which is what it times.
TIMES_A_PRIVATE_CHOICE = "docs/results/svi/svi_ab.py"


def test_the_scripts_use_only_the_packages_public_names():
    """``scripts/`` (the scripts the tests run) and the studies' scripts in ``docs/results/``
    reach the package through its public names."""
    scripts = sorted([*(ROOT / "scripts").glob("*.py"), *(ROOT / "docs" / "results").rglob("*.py")])
    assert len(scripts) >= 20
    found = [f for path in scripts for f in _private_uses(path)
             if not (f.startswith(TIMES_A_PRIVATE_CHOICE) and f.endswith("._has_fused_adam"))]
    assert not found, "private names of the package used by scripts:\n" + "\n".join(found)


def test_the_private_name_scan_sees_each_way_of_reaching_one(tmp_path):
    source = tmp_path / "bad.py"
    source.write_text("from ghp_pyro.claims import _holm, seed_of\nimport ghp_pyro._x\n"
                      "from ghp_pyro import claims as c\nimport ghp_pyro.palette\n"
                      "c._y(1)\nghp_pyro.palette._z\nseed_of._w\nother._v\nc.__doc__\n"
                      "def _mine(): pass\n_mine()\n")
    found = _private_uses(source, tmp_path)
    assert [f.split(":")[1] for f in found] == ["1", "2", "5", "6", "7"], found


#: Words that tell of the project's history (a session, an issue by number) rather than of it.
HISTORY = re.compile(r"\bsessions? \d+\b|\bissues? #?\d+\b|(?<![\w&/#])#\d{1,3}\b(?![0-9A-Fa-f])",
                     re.IGNORECASE)
TEXT_SUFFIXES = {".py", ".md", ".sh", ".yaml", ".yml", ".toml", ".txt", ".cfg"}


def _history_mentions(paths: list[Path], root: Path) -> list[str]:
    found = []
    for path in paths:
        for number, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
            if HISTORY.search(line):
                found.append(f"{path.relative_to(root)}:{number}: {line.strip()}")
    return found


def test_the_files_speak_of_the_project_not_its_history():
    """Code, docs, configs and scripts name no session and no issue number: history lives in
    git."""
    paths = []
    for folder, subfolders, files in os.walk(ROOT):
        subfolders[:] = [d for d in subfolders if not d.startswith(".") and d not in
                         ("build", "runs", "__pycache__") and not d.endswith(".egg-info")]
        paths += [Path(folder) / f for f in files if Path(f).suffix in TEXT_SUFFIXES]
    assert len(paths) > 50
    found = _history_mentions([p for p in paths if p != Path(__file__)], ROOT)
    assert not found, "history in the project's files:\n" + "\n".join(found)


def test_the_history_scan_sees_sessions_and_issue_numbers(tmp_path):
    source = tmp_path / "notes.md"
    source.write_text("Run in session 26.\nSee issue #29.\n(#27) the pilot\nIssues 3 and 4\n"
                      "colour #0072B2\nhttps://github.com/x/y/pull/12#issuecomment-1\n"
                      "the session's seed\nstep #1a\n")
    found = _history_mentions([source], tmp_path)
    assert [f.split(":")[1] for f in found] == ["1", "2", "3", "4"], found
