"""The GHP-MDP structures, written as Pyro models, and the registry that names them.

``joint``, ``structured`` and ``generalist`` are built in; a user's structure is a Python file
that defines ``STRUCTURE = MyStructure`` (a :class:`ghp_pyro.structure.Structure` subclass),
passed by path wherever a structure name goes.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

from ghp_pyro.models.generalist import Generalist
from ghp_pyro.models.joint import Joint
from ghp_pyro.models.structured import Structured
from ghp_pyro.structure import Structure, StructureError, check_structure_class

STRUCTURES: dict[str, type[Structure]] = {
    "joint": Joint,
    "structured": Structured,
    "generalist": Generalist,
}

__all__ = ["STRUCTURES", "Generalist", "Joint", "Structured", "load_structure"]


def load_structure(name_or_path: str) -> type[Structure]:
    """A built-in structure by name, or the ``STRUCTURE`` exported by a Python file."""
    if name_or_path in STRUCTURES:
        return STRUCTURES[name_or_path]
    path = Path(name_or_path)
    if path.suffix != ".py":
        raise StructureError(
            f"unknown structure {name_or_path!r}; valid: {', '.join(STRUCTURES)} or a .py file"
        )
    if not path.is_file():
        raise StructureError(f"structure file {name_or_path} does not exist")
    module_name = f"ghp_pyro_user_structure_{path.stem}"
    spec = importlib.util.spec_from_file_location(module_name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as e:  # a user's file: report where, in one line
        hint = ""
        if isinstance(e, TypeError) and "Structure.__init__()" in str(e):
            hint = " (STRUCTURE must be the class, `STRUCTURE = YourStructure`, not an instance)"
        raise StructureError(f"{path}: {type(e).__name__}: {e}{hint}") from e
    if not hasattr(module, "STRUCTURE"):
        raise StructureError(
            f"{path}: defines no STRUCTURE; add `STRUCTURE = YourStructure` at the end"
        )
    return check_structure_class(module.STRUCTURE, str(path))
