"""Atomic state_dict checkpoints that load with ``torch.load(weights_only=True)``.

A checkpoint is a dict of tensors, numbers, strings and nested containers of them, tagged with
a format marker, written to a temporary file and moved into place, so a crash mid-write never
leaves a truncated checkpoint where a good one was.
"""

from __future__ import annotations

import hashlib
import io
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from ghp_pyro.files import write_atomically

FORMAT = "ghp-pyro-checkpoint"
VERSION = 1


class CheckpointError(ValueError):
    """A missing, truncated or foreign checkpoint."""


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> str:
    """Write ``payload`` atomically to ``path``; returns the SHA-256 of the bytes written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = io.BytesIO()
    torch.save({"format": FORMAT, "version": VERSION, **payload}, data)
    write_atomically(path, data.getbuffer())
    return hashlib.sha256(data.getbuffer()).hexdigest()


def missing_keys(state: dict[str, Any], keys: Sequence[str],
                 nested: Mapping[str, Sequence[str]] | None = None) -> list[str]:
    """What a loaded checkpoint lacks: each of ``keys`` not in ``state``, then, for each part of
    ``nested`` that ``state`` has, ``part.key`` for each of its keys the part lacks."""
    missing = [k for k in keys if k not in state]
    for part, part_keys in (nested or {}).items():
        if part in state:
            value = state[part]
            missing += [f"{part}.{k}" for k in part_keys
                        if not isinstance(value, dict) or k not in value]
    return missing


def load_checkpoint(path: str | os.PathLike, map_location: str | None = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`.

    :raises CheckpointError: naming the file, when it is missing, truncated or not ours.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        raise CheckpointError(f"{path} is not a readable ghp-pyro checkpoint "
                              f"(truncated or foreign): {type(e).__name__}") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a ghp-pyro checkpoint")
    return payload
