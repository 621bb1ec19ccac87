"""Reading and writing training checkpoints and policy snapshots as data, never as code.

Files are read with ``torch.load(weights_only=True)``: tensors, numbers, strings, lists, tuples
and dicts only, so a crafted file whose pickle would call a function is refused before anything in
it runs. A file that loads but is not a foldrl checkpoint (no ``meta`` with method, grid and
resolution, no ``q``) is refused too. Writes replace the file atomically, so a kill leaves the
previous checkpoint whole.
"""

from __future__ import annotations

import os
import pickle
import re
from pathlib import Path

import torch

__all__ = ["CheckpointError", "load_checkpoint", "save_checkpoint"]

_META_KEYS = ("method", "grid", "resolution")


class CheckpointError(ValueError):
    """The file is not a foldrl checkpoint, or it is one that would run code on loading."""


def load_checkpoint(path: str | Path) -> dict:
    """The checkpoint or snapshot at ``path`` as a dict (``meta``, ``q`` and, for a training
    checkpoint, the training state)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}" + (" (it is a directory)" if path.is_dir() else ""))
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # a pickle that names functions or classes; a truncated file; random bytes
        found = re.search(r"GLOBAL ([\w.]+)", str(err)) if isinstance(err, pickle.UnpicklingError) else None
        if found:
            raise CheckpointError(
                f"refusing {path}: it holds {found.group(1)}, not only tensors and plain data, and could run code "
                "on loading; nothing in it was run"
            ) from None
        lines = [ln for ln in str(err).splitlines() if ln.strip() and "weights_only" not in ln and "Weights only" not in ln]
        raise CheckpointError(f"{path} is not a foldrl checkpoint: torch cannot read it "
                              f"({type(err).__name__}: {lines[0].strip() if lines else '-'})") from None
    meta = state.get("meta") if isinstance(state, dict) else None
    if not isinstance(meta, dict) or any(k not in meta for k in _META_KEYS) or not isinstance(state.get("q"), dict):
        raise CheckpointError(f"{path} is not a foldrl checkpoint (it has no 'meta' with {', '.join(_META_KEYS)} "
                              "and no 'q' parameters)")
    return state


def save_checkpoint(state: dict, path: str | Path) -> None:
    """Write ``state`` to ``path`` through a temporary file and an atomic rename."""
    path = Path(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
