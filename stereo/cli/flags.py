"""The flags every subcommand shares, and what they mean everywhere.

``--out`` is always an output folder (``check-gcps`` reads a run's folder
with ``--run``); ``--force`` lets a command replace what an earlier run of
the same command wrote, never anything else (:func:`check_json_target` for
the ``--json FILE`` of ``eval`` and ``check-gcps``); ``--quiet`` prints
nothing but errors; ``--verbose`` adds details through :mod:`logging`
(:func:`stereo.cli.progress.configure_logging`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from stereo.errors import InputFileError


def add_noise_flags(parser: argparse.ArgumentParser, verbose: str) -> None:
    """``--quiet`` and ``--verbose`` (exclusive); ``verbose`` says what it adds."""
    noise = parser.add_mutually_exclusive_group()
    noise.add_argument("--quiet", action="store_true", help="print nothing but errors")
    noise.add_argument("--verbose", action="store_true", help=f"also print {verbose}")


def add_force_flag(parser: argparse.ArgumentParser, what: str) -> None:
    """``--force``: replace ``what`` (an earlier output of the command)."""
    parser.add_argument("--force", action="store_true", help=f"replace {what}")


def check_json_target(path, keys, force: bool, maker: str) -> None:
    """Refuse to overwrite ``path`` unless it is what ``maker`` wrote before
    (a JSON object with exactly the top-level ``keys``) or ``force``; a
    missing file is fine. Raises :class:`~stereo.errors.InputFileError`."""
    path = Path(path)
    if force or not path.exists():
        return
    try:
        earlier = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        earlier = None
    if not (isinstance(earlier, dict) and set(earlier) == set(keys)):
        raise InputFileError(f"{path}: exists and is not an earlier `{maker} --json` output; choose another file, "
                             "or --force to replace it")
