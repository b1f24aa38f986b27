"""Paths that must stay inside a folder: run folders named after env ids, files sent between processes."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["resolve_inside"]


def resolve_inside(root: str | os.PathLike, relative: str | os.PathLike, what: str = "path") -> Path:
    """``root / relative`` resolved, refused when it is absolute or leaves ``root`` (``..``, symlinks).

    :param root: the folder that must contain the result
    :param relative: a relative path
    :param what: what the path is, for the error message
    :return: the resolved path inside ``root``
    :raises ValueError: when the path is absolute or resolves outside ``root``
    """
    text = os.fspath(relative)
    if not text or os.path.isabs(text) or Path(text).is_absolute():
        raise ValueError(f"{what} must be a relative path inside {root}, got {text!r}")
    base = Path(root).resolve()
    path = (base / text).resolve()
    if path != base and base not in path.parents:
        raise ValueError(f"{what} {text!r} resolves to {path}, outside {base}")
    return path
