"""The one way ghp-pyro replaces a file: atomically, so that a kill at any moment leaves the
old contents or the new, never a mix (:func:`write_atomically`, and on it :func:`write_text`
and :func:`write_json`); and the one way it reads YAML (:func:`load_yaml`)."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import yaml

from ghp_pyro.faults import crash_point


def write_atomically(path: str | os.PathLike, data: bytes) -> None:
    """Replace ``path``'s contents with ``data``: a temporary file beside it (``*.tmp``),
    flushed to disk, then renamed over it. A kill before the rename leaves the temporary file,
    which :meth:`ghp_pyro.run_dir.RunDir.remove_stale_temp_files` removes."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        crash_point(f"replace:{path.name}")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_text(path: str | os.PathLike, text: str) -> None:
    """Replace ``path``'s contents with ``text`` atomically (a temporary file, then a rename)."""
    write_atomically(path, text.encode())


def write_json(path: str | os.PathLike, data: Any) -> None:
    write_text(path, json.dumps(data, indent=2))


#: libyaml's safe loader where PyYAML has it: reports parse every run's config.yaml, and the
#: pure-Python parser made that most of a report's time
_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def load_yaml(text: str) -> Any:
    """``yaml.safe_load``, by libyaml where it is installed."""
    return yaml.load(text, Loader=_YAML_LOADER)
