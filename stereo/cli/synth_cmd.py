"""``stereo synth --out <dir>``: render a synthetic oblique stereo pair with exact truth.

Values are parsed here rather than by argparse so that a bad one is reported
in one line (exit status 2) like every other input error.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from stereo.cli.flags import add_force_flag, add_noise_flags
from stereo.cli.progress import Reporter, verbose_log
from stereo.errors import ConfigError
from stereo.synth.scene import SynthSpec, synthesize
from stereo.synth.terrain import KINDS

_DEFAULTS = SynthSpec()


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "synth",
        help="render a synthetic oblique stereo pair with exact truth",
        description=(
            "Render a pair (or triplet) of oblique, rotated, scaled, partly overlapping images of a synthetic "
            "terrain by ray casting, and write it as a pair folder: images, tiepoints.csv (5 rough clicks, "
            "2-4 px off), gcps.csv (12 ground control points, 0.3 px noise by default), pair.yaml and truth/ (dem.tif, "
            "cameras.json, scene.json). The pair is a deterministic function of the options."
        ),
    )
    parser.add_argument("--out", metavar="DIR", help="pair folder to write (must not exist, unless --force)")
    parser.add_argument("out_dir", nargs="?", metavar="OUT_DIR", help="the same as --out (deprecated: use --out)")
    parser.add_argument("--terrain", default=_DEFAULTS.terrain, metavar="{" + ",".join(KINDS) + "}",
                        help="hills: smooth relief; mountain: steep ridges and a cliff; urban: buildings "
                             f"(default {_DEFAULTS.terrain})")
    parser.add_argument("--seed", default=str(_DEFAULTS.seed), metavar="N", help="random seed (default 0)")
    parser.add_argument("--size", default=str(_DEFAULTS.size), metavar="PX",
                        help="image side in pixels, 64-16384; written by strips as tiled TIFFs, and above 2048 from "
                             f"a coarser heightfield and a texture computed at the ray hits (default {_DEFAULTS.size})")
    parser.add_argument("--views", default=str(_DEFAULTS.views), metavar="{2,3}",
                        help="3 adds a third camera from another direction (default 2)")
    parser.add_argument("--off-nadir", default=str(_DEFAULTS.off_nadir), metavar="DEG",
                        help=f"off-nadir angle of every view, typically 20-45 (default {_DEFAULTS.off_nadir:g})")
    parser.add_argument("--roll-diff", default=str(_DEFAULTS.roll_diff), metavar="DEG",
                        help="roll of the right view about its optical axis relative to the left, -180 to 180 "
                             f"(default {_DEFAULTS.roll_diff:g})")
    parser.add_argument("--scale", default=str(_DEFAULTS.scale), metavar="R",
                        help="right GSD over left GSD (focal length ratio), 0.5-2 "
                             f"(default {_DEFAULTS.scale:g})")
    parser.add_argument("--bits", default=str(_DEFAULTS.bits), metavar="{8,16}", help="sample depth (default 8)")
    parser.add_argument("--gsd", default=str(_DEFAULTS.gsd), metavar="M",
                        help=f"ground sample distance at the left image centre, metres (default {_DEFAULTS.gsd:g})")
    parser.add_argument("--base-height", default=str(_DEFAULTS.base_height), metavar="R",
                        help="base-to-height ratio of the left-right pair, 0.05-1.5 "
                             f"(default {_DEFAULTS.base_height:g})")
    parser.add_argument("--overlap", default=str(_DEFAULTS.overlap), metavar="F",
                        help="fraction of the finer image (the left one unless --scale < 1) that the other "
                             f"covers, on the mean ground plane (default {_DEFAULTS.overlap:g})")
    parser.add_argument("--relief", default=None, metavar="M",
                        help="peak-to-valley height of the terrain over the ground the DEM covers, metres, at most "
                             "half the flying height (default: the terrain kind's, which grows with --size x --gsd)")
    parser.add_argument("--gcp-noise", default=str(_DEFAULTS.gcp_noise), metavar="PX",
                        help=f"noise of the GCP clicks per coordinate, 0-5 px (default {_DEFAULTS.gcp_noise:g})")
    parser.add_argument("--focal", default=str(_DEFAULTS.focal), metavar="F",
                        help="left focal length per pixel of image side, 1-20: longer flies higher for the same "
                             f"GSD, a flatter perspective as from a satellite (default {_DEFAULTS.focal:g})")
    add_force_flag(parser, "an earlier `stereo synth` pair folder at --out")
    add_noise_flags(parser, "the whole specification and the files written")
    parser.set_defaults(func=run)


def _number(text: str, option: str, kind: type):
    try:
        return kind(text)
    except ValueError:
        what = "an integer" if kind is int else "a number"
        raise ConfigError(f"synth: {option}: expected {what}, got {text!r}") from None


def spec_from_args(args: argparse.Namespace) -> SynthSpec:
    """The :class:`SynthSpec` of parsed command-line arguments."""
    return SynthSpec(
        terrain=args.terrain,
        seed=_number(args.seed, "--seed", int),
        size=_number(args.size, "--size", int),
        views=_number(args.views, "--views", int),
        off_nadir=_number(args.off_nadir, "--off-nadir", float),
        roll_diff=_number(args.roll_diff, "--roll-diff", float),
        scale=_number(args.scale, "--scale", float),
        bits=_number(args.bits, "--bits", int),
        gsd=_number(args.gsd, "--gsd", float),
        base_height=_number(args.base_height, "--base-height", float),
        overlap=_number(args.overlap, "--overlap", float),
        relief=None if args.relief is None else _number(args.relief, "--relief", float),
        gcp_noise=_number(args.gcp_noise, "--gcp-noise", float),
        focal=_number(args.focal, "--focal", float),
    )


def out_folder(args: argparse.Namespace, say) -> str:
    """The pair folder of ``--out`` or of the deprecated positional OUT_DIR (with a warning)."""
    if args.out is not None and args.out_dir is not None:
        raise ConfigError(f"synth: give the pair folder once, as --out (got --out {args.out} and {args.out_dir})")
    if args.out is None and args.out_dir is None:
        raise ConfigError("synth: expected the pair folder to write, as --out DIR")
    if args.out_dir is not None:
        say(f"warning: the positional OUT_DIR is deprecated; use --out {args.out_dir}")
    return args.out if args.out is not None else args.out_dir


def run(args: argparse.Namespace) -> int:
    reporter = Reporter(args.quiet)
    say = reporter.say
    spec = spec_from_args(args)
    out = out_folder(args, say)
    pair = synthesize(out, spec, force=args.force, command=spec.command(out))
    measured = pair.scene["measured"]
    verbose = verbose_log()
    verbose.info("specification: " + ", ".join(f"{k} {v}" for k, v in vars(spec).items()))
    verbose.info("files: " + ", ".join(sorted(str(p.relative_to(out)) for p in Path(out).rglob("*") if p.is_file())))
    if args.quiet:
        return 0
    print(f"wrote {out}: {spec.terrain}, {spec.size} px, {spec.views} views, seed {spec.seed}, "
          f"{spec.bits}-bit")
    for name, value in measured["overlap"].items():
        print(f"  overlap, left ground seen in {name}: {100 * value:.1f} %")
    print("  GSD at image centre: " + ", ".join(f"{k} {v:.3f} m" for k, v in measured["gsd_m"].items()))
    print("  base-to-height: " + ", ".join(f"left-{k} {v:.3f}" for k, v in measured["base_to_height"].items()))
    print(f"  relief {pair.scene['relief_m']:.1f} m; rendered in {pair.timings['total_s']:.1f} s")
    return 0
