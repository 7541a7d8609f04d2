"""JSON files of the project: reading them with one-line errors, and the ``Q``
of a run's ``geometry.json`` (``../shared/CONTRACT.md``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from stereo.errors import InputError, InputFileError
from stereo.geometry.checks import as_matrix


def read_json(path) -> object:
    """The parsed content of ``path``; an unreadable file or invalid JSON is
    an :class:`InputFileError` naming the file (and the line)."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise InputFileError(f"{path}: line {exc.lineno}: not valid JSON ({exc.msg})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{path}: cannot read ({getattr(exc, 'strerror', None) or exc})") from None


def read_run_fundamental(out, required: bool = True) -> np.ndarray | None:
    """``Q`` (3x3, ``u_right^T Q u_left = 0``) from ``<out>/geometry.json`` of
    a run; ``None`` when the file is absent and not ``required``."""
    path = Path(out) / "geometry.json"
    if not path.is_file():
        if not required:
            return None
        raise InputFileError(f"{path}: file not found; expected the geometry.json of a run (with key 'Q')")
    data = read_json(path)
    if not isinstance(data, dict) or "Q" not in data:
        raise InputFileError(f"{path}: expected a JSON object with key 'Q' (a 3x3 list)")
    try:
        Q = np.asarray(data["Q"], dtype=float)
    except (TypeError, ValueError):
        raise InputFileError(f"{path}: Q: expected a 3x3 list of numbers") from None
    try:
        return as_matrix(Q, (3, 3), f"{path}: Q")
    except InputError as exc:
        raise InputFileError(str(exc)) from None
