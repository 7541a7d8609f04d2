"""``stereo config [FILE]``: check a config file and print the effective config;
``stereo config --defaults``: print the commented default file."""

from __future__ import annotations

import argparse
import sys

import yaml

from stereo.cli.flags import add_noise_flags
from stereo.cli.progress import verbose_log
from stereo.config import Config, asdict, default_config_text, load_config
from stereo.errors import ConfigError


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "config",
        help="check a config file and print the effective configuration, or the commented defaults",
        description=(
            "Validate FILE over the defaults and print every key as YAML (exit status 2 and one line naming the "
            "key when it is bad). --defaults prints the default config file instead, every key with its default "
            "and a comment on its meaning and range: a starting point for a --config file."
        ),
    )
    parser.add_argument("file", nargs="?", help="config YAML (default: the built-in defaults)")
    parser.add_argument("--defaults", action="store_true",
                        help="print the commented default config file (e.g. stereo config --defaults > my.yaml)")
    add_noise_flags(parser, "the file read and every key that differs from its default (--quiet: only check)")
    parser.set_defaults(func=run)


def _changed(config: dict, default: dict, prefix: str = "") -> list[str]:
    """``key: default -> value`` for every key of ``config`` not at its default."""
    lines = []
    for key, value in config.items():
        if isinstance(value, dict):
            lines += _changed(value, default[key], f"{prefix}{key}.")
        elif value != default[key]:
            lines.append(f"{prefix}{key}: {default[key]!r} -> {value!r}")
    return lines


def run(args: argparse.Namespace) -> int:
    if args.defaults:
        if args.file is not None:
            raise ConfigError(f"config: --defaults prints the defaults; it takes no FILE (got {args.file})")
        if not args.quiet:
            sys.stdout.write(default_config_text())
        return 0
    config = asdict(load_config(args.file))
    log = verbose_log()
    log.info(f"read {args.file}" if args.file else "no file: the built-in defaults")
    for line in _changed(config, asdict(Config())):
        log.info(f"  {line}")
    if not args.quiet:
        yaml.safe_dump(config, sys.stdout, sort_keys=False)
    return 0
