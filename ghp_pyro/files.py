"""The one way ghp-pyro replaces a file: atomically, so that a kill at any moment leaves the
old contents or the new, never a mix (:func:`write_atomically`)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from ghp_pyro.faults import crash_point


def write_atomically(path: str | os.PathLike, data: bytes) -> None:
    """Replace ``path``'s contents with ``data``: a temporary file beside it (``*.tmp``),
    flushed to disk, then renamed over it. A kill before the rename leaves the temporary file,
    which :meth:`ghp_pyro.runs.RunDir.remove_stale_temp_files` removes."""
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
