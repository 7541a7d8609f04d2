#!/usr/bin/env python
"""Figures of ``stereo check-gcps`` on blundered ground control (issue 17), printed; not a test.

The check needs only the GCP observations, so no image is matched: each
scene is a pair rendered by ``stereo synth`` (:func:`stereo.synth.render_pair`,
1024 px, 12 GCPs), of which the true cameras and the GCPs' exact world
points are kept; every trial projects those points through the true cameras
and adds Gaussian click noise of ``stereo.synth.scene.GCP_NOISE_PX`` per
coordinate, from its own seed.

1. The figures of the issue, by :func:`~stereo.gcpcheck.check_gcps` (all
   three opinions) on the main pair (``--terrain``, ``--seed``):

   * 24 trials of one 10 px image blunder: GCP ``t // 2`` of trial ``t``,
     in the left image for even ``t`` and the right for odd ``t``, in u or v
     alternately (each GCP moved once in each image, once in u and once in
     v; each image six times in u and six in v); how many are flagged, and
     how many are named alone;
   * 24 trials of one +30 m z blunder (each GCP twice, two noise seeds);
   * 24 clean sets: how many of their GCPs are flagged by mistake.

   Target: the 10 px blunder flagged in every one of the 24 trials.

2. The thresholds of the resection opinion
   (:data:`~stereo.gcpcheck.RESECTION_THRESHOLD`,
   :data:`~stereo.gcpcheck.HEIGHT_THRESHOLD`), by
   :func:`~stereo.gcpcheck.resection_opinion` alone on several scenes
   (``--scenes``: terrains and seeds): per scene, the largest image score and
   height score of each of ``--sets`` clean sets, and the scores of the
   blundered GCP in 24 image-blunder and 24 z-blunder trials. A threshold
   must sit above nearly all the clean maxima and below every blunder's
   score; the table gives both sides.

The figures go to this script's section of ``BENCHMARKS.md`` (``--no-write``
to only print them, ``--md PATH`` to write another file).

Run: ``python scripts/bench_gcp_blunders.py [--sets N] [--scenes hills:0,mountain:0] [--no-write] [--md PATH]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from stereo.gcpcheck import (
    HEIGHT_THRESHOLD,
    INVARIANT_THRESHOLD,
    RESECTION_THRESHOLD,
    check_gcps,
    resection_opinion,
)
from stereo.io.pairfolder import GroundControl
from stereo.synth import SynthSpec, render_pair
from stereo.synth.control import ground_control
from stereo.synth.scene import GCP_NOISE_PX

import benchmarks_md

VIEWS = ("left", "right")
TRIALS = 24
IMAGE_BLUNDER_PX = 10.0
Z_BLUNDER_M = 30.0
# Noise seeds of the three kinds of trial, apart so that no two trials share noise.
IMAGE_SEEDS, Z_SEEDS, CLEAN_SEEDS = 1000, 2000, 3000
# The main pair: hills, another seed than sample_pairs/hills (seed 1).
MAIN = ("hills", 0)
SWEEP_SCENES = "hills:0,hills:2,hills:3,mountain:0,mountain:1,urban:0"


class Scene:
    """The true cameras and exact GCP world points of one rendered pair."""

    def __init__(self, terrain: str, seed: int):
        pair = render_pair(SynthSpec(terrain=terrain, seed=seed, size=1024))
        self.name = f"{terrain} seed {seed}"
        self.cameras = {view: pair.cameras[view] for view in VIEWS}
        first = pair.gcps.image == VIEWS[0]
        self.ids, self.world = pair.gcps.ids[first], pair.gcps.world_xyz[first]

    def gcps(self, seed: int) -> GroundControl:
        """The GCPs projected through the true cameras with click noise of ``seed``."""
        return ground_control(self.world, self.cameras, VIEWS, GCP_NOISE_PX, np.random.default_rng(seed))


def image_trial(t: int) -> tuple[int, str, int]:
    """GCP index, image and axis (0: u, 1: v) of image-blunder trial ``t`` (see the module docstring)."""
    gcp, image = t // 2, VIEWS[t % 2]
    return gcp, image, (gcp + t) % 2


def with_image_blunder(gcps: GroundControl, gcp_id: str, image: str, axis: int) -> GroundControl:
    uv = gcps.uv.copy()
    uv[(gcps.ids == gcp_id) & (gcps.image == image), axis] += IMAGE_BLUNDER_PX
    return GroundControl(gcps.ids, gcps.world_xyz, gcps.image, uv)


def with_z_blunder(gcps: GroundControl, gcp_id: str) -> GroundControl:
    world = gcps.world_xyz.copy()
    world[gcps.ids == gcp_id, 2] += Z_BLUNDER_M
    return GroundControl(gcps.ids, world, gcps.image, gcps.uv)


def figures_of_check(scene: Scene) -> tuple[list[list[object]], dict]:
    """The issue's three counts by check_gcps on ``scene``."""
    counts = {"image": [0, 0, 0, 0], "z": [0, 0, 0, 0]}  # flagged, alone, by invariants, by resection
    for kind in counts:
        for t in range(TRIALS):
            if kind == "image":
                g, image, axis = image_trial(t)
                gcps = with_image_blunder(scene.gcps(IMAGE_SEEDS + t), scene.ids[g], image, axis)
            else:
                g = t % len(scene.ids)
                gcps = with_z_blunder(scene.gcps(Z_SEEDS + t), scene.ids[g])
            check = check_gcps(gcps)
            k = list(check.ids).index(scene.ids[g])
            named = check.verdict[k] == "blunder"
            counts[kind][0] += named
            counts[kind][1] += named and len(check.blunders) == 1
            counts[kind][2] += bool(check.invariant_score[k] > check.threshold)
            counts[kind][3] += bool(check.resection_flag[k])
    false_flags = sets_flagged = 0
    for t in range(TRIALS):
        check = check_gcps(scene.gcps(CLEAN_SEEDS + t))
        false_flags += len(check.blunders)
        sets_flagged += bool(check.blunders)
    n_gcps = len(scene.ids)
    rows = [
        [f"one {IMAGE_BLUNDER_PX:g} px image blunder", TRIALS, *counts["image"]],
        [f"one +{Z_BLUNDER_M:g} m z blunder", TRIALS, *counts["z"]],
    ]
    clean = {"false_flags": false_flags, "clean_gcps": TRIALS * n_gcps, "sets_flagged": sets_flagged}
    return rows, clean


def sweep(scene: Scene, sets: int) -> dict:
    """Resection scores on ``scene``: clean maxima per set, blunders' scores."""
    clean_image, clean_height = [], []
    for s in range(sets):
        gcps = scene.gcps(CLEAN_SEEDS + s)
        ids, world, uv = gcps.by_point(VIEWS)
        op = resection_opinion(uv, world, ids)
        clean_image.append(np.nanmax(op.score))
        clean_height.append(np.nanmax(op.height_score))
    blunder_image, blunder_height, worst_other = [], [], []
    for t in range(TRIALS):
        g, image, axis = image_trial(t)
        gcps = with_image_blunder(scene.gcps(IMAGE_SEEDS + t), scene.ids[g], image, axis)
        ids, world, uv = gcps.by_point(VIEWS)
        op = resection_opinion(uv, world, ids)
        k = list(ids).index(scene.ids[g])
        blunder_image.append(op.score[k, VIEWS.index(image)])
        worst_other.append(np.nanmax(np.delete(op.score, k, axis=0)))
        gcps = with_z_blunder(scene.gcps(Z_SEEDS + t), scene.ids[t % len(scene.ids)])
        ids, world, uv = gcps.by_point(VIEWS)
        op = resection_opinion(uv, world, ids)
        k = list(ids).index(scene.ids[t % len(scene.ids)])
        blunder_height.append(op.height_score[k])
        worst_other.append(np.nanmax(np.delete(op.score, k, axis=0)))
    return {
        "clean_image": np.array(clean_image), "clean_height": np.array(clean_height),
        "blunder_image": np.array(blunder_image), "blunder_height": np.array(blunder_height),
        "worst_other": np.array(worst_other),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--terrain", default=MAIN[0], help=f"terrain of the main pair (default {MAIN[0]})")
    parser.add_argument("--seed", type=int, default=MAIN[1], help=f"seed of the main pair (default {MAIN[1]})")
    parser.add_argument("--scenes", default=SWEEP_SCENES,
                        help=f"terrain:seed list of the threshold sweep (default {SWEEP_SCENES})")
    parser.add_argument("--sets", type=int, default=40, help="clean sets per scene in the sweep (default 40)")
    benchmarks_md.add_arguments(parser)
    args = parser.parse_args()
    start = time.perf_counter()

    main_scene = Scene(args.terrain, args.seed)
    rows, clean = figures_of_check(main_scene)
    header = ["trials", "count", "blunder flagged", "named alone", "by the invariants", "by the resection"]
    part1 = benchmarks_md.table(header, rows)
    clean_line = (f"clean sets: {clean['false_flags']} of {clean['clean_gcps']} clean GCPs flagged by mistake "
                  f"over {TRIALS} sets ({clean['sets_flagged']} sets with a flag)")
    print(f"check-gcps on {main_scene.name}, 12 GCPs, {GCP_NOISE_PX:g} px click noise "
          f"(thresholds: invariant {INVARIANT_THRESHOLD:g}, resection {RESECTION_THRESHOLD:g}, "
          f"height {HEIGHT_THRESHOLD:g})")
    print(part1)
    print(clean_line)

    sweep_rows = []
    scenes = [main_scene] + [Scene(t, int(s)) for t, s in (item.split(":") for item in args.scenes.split(","))
                             if (t, int(s)) != (args.terrain, args.seed)]
    pooled: dict[str, list] = {}
    for scene in scenes:
        got = sweep(scene, args.sets)
        for key, value in got.items():
            pooled.setdefault(key, []).append(value)
        sweep_rows.append(_sweep_row(scene.name, got))
    sweep_rows.append(_sweep_row("all", {key: np.concatenate(v) for key, v in pooled.items()}))
    header2 = ["scene", "clean image score: 99 % / max", f"clean image sets > {RESECTION_THRESHOLD:g}",
               "clean height score: 99 % / max", f"clean height sets > {HEIGHT_THRESHOLD:g}",
               "10 px blunder image score: min", "+30 m blunder height score: min",
               "other GCPs in blunder trials: max"]
    part2 = benchmarks_md.table(header2, sweep_rows)
    every = {key: np.concatenate(v) for key, v in pooled.items()}
    separation = (
        f"a threshold separates the clean sets from the blunders where it lies above the largest clean score "
        f"and below the smallest blunder score: image score {every['clean_image'].max():.2f} to "
        f"{every['blunder_image'].min():.2f} (chosen {RESECTION_THRESHOLD:g}), height score "
        f"{every['clean_height'].max():.2f} to {every['blunder_height'].min():.2f} (chosen {HEIGHT_THRESHOLD:g})"
    )
    print(f"\nresection scores, {args.sets} clean sets and {TRIALS} + {TRIALS} blunder trials per scene:")
    print(part2)
    print(separation)

    body = "\n\n".join([
        f"`stereo check-gcps` (library `check_gcps`) on the {main_scene.name} 1024 px pair of `stereo synth`, "
        f"its 12 GCPs re-projected through the true cameras with {GCP_NOISE_PX:g} px of click noise per trial "
        f"(thresholds: invariant {INVARIANT_THRESHOLD:g}, resection image score {RESECTION_THRESHOLD:g}, "
        f"height score {HEIGHT_THRESHOLD:g}):",
        part1, clean_line + ".",
        f"The resection opinion's scores that decide its thresholds ({args.sets} clean sets per scene; "
        "the blundered GCP's score in the image moved, or its height score):",
        part2,
        separation[0].upper() + separation[1:] + ".",
    ])
    benchmarks_md.write_section("bench_gcp_blunders.py", body, args, time.perf_counter() - start)


def _sweep_row(name: str, got: dict) -> list[object]:
    ci, ch = got["clean_image"], got["clean_height"]
    return [
        name,
        f"{np.percentile(ci, 99):.2f} / {ci.max():.2f}",
        f"{int(np.count_nonzero(ci > RESECTION_THRESHOLD))} of {len(ci)}",
        f"{np.percentile(ch, 99):.2f} / {ch.max():.2f}",
        f"{int(np.count_nonzero(ch > HEIGHT_THRESHOLD))} of {len(ch)}",
        f"{got['blunder_image'].min():.1f}",
        f"{got['blunder_height'].min():.1f}",
        f"{got['worst_other'].max():.2f}",
    ]


if __name__ == "__main__":
    main()
