"""Entry point of the ``stereo`` console script.

Owns the top-level parser, the registry of subcommands (each a module of this
package exposing ``register(subparsers)`` which sets ``func`` on its parser),
the rule that a :class:`~stereo.errors.StereoError` becomes one line on
stderr and exit status 2, never a traceback, and the logging of ``--quiet``
and ``--verbose`` (:func:`~stereo.cli.progress.configure_logging`).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from stereo import __version__
from stereo.blas import single_threaded_blas
from stereo.cli.progress import configure_logging
from stereo.errors import StereoError
from stereo.memory import keep_freed_memory

# Each subcommand's module, imported only when it is the one run (all of them
# for the top-level help): importing the batch engine and the tuner's SciPy
# statistics with the rest would lengthen the start of every `stereo run`.
SUBCOMMANDS = {"run": "run_cmd", "config": "config_cmd", "synth": "synth_cmd", "eval": "eval_cmd",
               "check-gcps": "checkgcps_cmd", "batch": "batch_cmd", "tune": "tune_cmd", "pair": "pair_cmd"}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser with every subcommand, or with ``only`` that one."""
    parser = argparse.ArgumentParser(
        prog="stereo",
        description=(
            "Stereo without camera models: match two or three uncalibrated, oblique "
            "images by hierarchical area correlation, reconstruct the scene projectively "
            "and place it on the ground with 8 or more ground control points."
        ),
    )
    parser.add_argument("--version", action="version", version=f"stereo {__version__}")
    subparsers = parser.add_subparsers(title="subcommands", metavar="<command>")
    for name, module in SUBCOMMANDS.items():
        if only is None or name == only:
            importlib.import_module(f"stereo.cli.{module}").register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    keep_freed_memory()
    single_threaded_blas()
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv[0] if argv and argv[0] in SUBCOMMANDS else None)
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_help(sys.stderr)
        return 2
    configure_logging(getattr(args, "quiet", False), getattr(args, "verbose", False))
    try:
        return int(args.func(args) or 0)
    except StereoError as exc:
        print(f"stereo: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("stereo: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (``stereo config | head``): stop quietly, and
        # keep Python from failing again on flushing the closed stdout.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
