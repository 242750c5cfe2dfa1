"""The documents name only files a clone has: every result file or folder and every script
that README.md and docs/*.md point to is committed (a study's run files under an ignore rule
such as ``runs/`` would be on its author's disk only)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
#: A path into the results or the scripts, up to the first character no path of ours holds.
PATH = re.compile(r"(?:docs/results|scripts)/[A-Za-z0-9_./@=,+-]*[A-Za-z0-9_/]")
#: What follows a pattern or a template rather than a path (``runs/pets_*/s*``, ``s{N}``).
PATTERN_NEXT = tuple("*{<[")
#: A placeholder the reader fills in (``RUN_DIR``, ``s20N_r30``, ``seedN``).
PLACEHOLDER = re.compile(r"[A-Z]{2,}|\d[A-Z](?![A-Za-z])|[a-z]N\b")
#: Superseded studies' folders, named with the commit that last held them.
REMOVED = {"docs/results/switching"}


def _committed() -> set[str]:
    """Every committed file and each folder above one (a clean checkout's files where git
    cannot be asked)."""
    try:
        listed = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                                check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        listed = [str(p.relative_to(ROOT)) for p in ROOT.rglob("*") if p.is_file()]
    paths = set(listed)
    for path in listed:
        paths.update(str(parent) for parent in Path(path).parents)
    return paths


def _named_paths(text: str) -> list[str]:
    named = []
    for match in PATH.finditer(text):
        if text[match.end():match.end() + 1] in PATTERN_NEXT:
            continue
        named.append(match.group(0).rstrip("/."))
    return named


def test_the_documents_name_only_committed_files():
    committed = _committed() | REMOVED
    missing = [f"{doc.relative_to(ROOT)}: {path}" for doc in DOCUMENTS
               for path in _named_paths(doc.read_text())
               if path not in committed and not PLACEHOLDER.search(path)]
    assert len(committed) > 100
    assert not missing, "named in the documents but not committed:\n" + "\n".join(missing)


def test_the_path_scan_reads_paths_and_passes_over_patterns():
    text = ("see `docs/results/pets/runs/pets_*/s*` and docs/results/pets/run.sh. Also "
            "(docs/results/a/b_c-2@50-goal_x=0.5/) and `scripts/x.py RUN_DIR`, s{N}: "
            "docs/results/y/s{N}")
    assert all(PLACEHOLDER.search(p) for p in ("runs/RUN_DIR", "runs/s20N_r30", "runs/seedN"))
    assert not PLACEHOLDER.search("runs/s202_r30/adapt/weak_switch-2@50-goal_x=0.5")
    assert _named_paths(text) == ["docs/results/pets/run.sh",
                                  "docs/results/a/b_c-2@50-goal_x=0.5", "scripts/x.py"]
