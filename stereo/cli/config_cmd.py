"""``stereo config [FILE]``: check a config file and print the effective config."""

from __future__ import annotations

import argparse
import sys

import yaml

from stereo.config import asdict, load_config


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "config",
        help="check a config file and print the effective configuration",
        description="Validate FILE over the defaults and print every key as YAML.",
    )
    parser.add_argument("file", nargs="?", help="config YAML (default: the built-in defaults)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config = load_config(args.file)
    yaml.safe_dump(asdict(config), sys.stdout, sort_keys=False)
    return 0
