#!/usr/bin/env python
"""Where the coarse-to-fine search loses a synthetic pair's true parallax, level by level, printed; not a test.

For each pair folder with truth (``stereo synth``: ``truth/dem.tif`` and ``truth/cameras.json``), the true
correspondence of every first-image pixel is found by casting its ray into the surface the images were rendered from
(:func:`rendered_surface`), over the pixels both true cameras see. The matcher then runs
(:func:`stereo.match.pipeline.match_pair`) with its dense stage observed, and for every forward search of the last
dense pass (the finest level's retries included) the script prints:

* ``pred<=r``: the share of the seen pixels whose true parallax lies within the searched range of the prediction;
* ``<1 px``, ``<3 px``: the share whose answer lies that close to the truth;
* ``score ok``: the share whose score reaches ``matching.min_score``;
* ``truth score``: the median NCC of the level's windows sampled along the true parallax field (each window warped
  by the truth, the best any prediction could give), and the share of it reaching ``min_score``.

Then, at level 0, each reject reason's share of the seen pixels, and the accepted matches' median error along the
epipolar lines. A level whose truth score is high but whose ``<1 px`` share is low lost the truth to its prediction
(the windows sampled along a wrong field); a level whose truth score is low cannot match the scene at that scale.

It observes the dense stage by wrapping three of its functions for the duration of the run (the matcher has no hook
for it) and needs the pair to be matched as one tile (images of at most ``tiling``'s two tiles of 1024 px).

Run: ``python scripts/diag_levels.py PAIR [PAIR ...] [--config FILE]``.
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np

import stereo.match.dense as dense
import stereo.match.epipolar as epipolar
import stereo.match.pipeline as pipeline
from stereo.config import load_config
from stereo.errors import StereoError
from stereo.geometry.projection import apply_homography, project
from stereo.io.geotiff import read_geotiff
from stereo.io.pairfolder import read_pair
from stereo.run import with_pair_overrides
from stereo.synth.raycast import RayCaster
from stereo.synth.scene import SynthSpec, prepare_pair
from stereo.synth.terrain import Heightfield
from stereo.synth.visibility import visible

VISIBILITY_TOLERANCE_PX = 0.5


@contextmanager
def observed_dense_stage(record: list):
    """Appends one dict per dense pass to ``record``: the ``M_I`` it was given, its tile's homography ``M``, the
    forward searches of its levels (their arguments and answers) and its fields."""
    originals = dense.match_region, dense.match_fields, epipolar.search_level
    current: dict = {}

    def match_region(image1, mask1, image2, mask2, M_I, *args, **kwargs):
        current.clear()
        current.update(M_I=M_I, searches=[])
        result = originals[0](image1, mask1, image2, mask2, M_I, *args, **kwargs)
        record.append(dict(current))
        return result

    def match_fields(pyr1, masks1, pyr2, masks2, M, *args, **kwargs):
        current["M"], current["pyr1"] = M, pyr1
        current["fields"] = originals[1](pyr1, masks1, pyr2, masks2, M, *args, **kwargs)
        return current["fields"]

    def search_level(reference, target, target_mask, H, d, t0, radius, window, *args, **kwargs):
        answer = originals[2](reference, target, target_mask, H, d, t0, radius, window, *args, **kwargs)
        # The forward search is the one whose reference is a level of the first image (the backward one's is the
        # second image warped onto the first's grid, widened: it has a homography too, to that frame).
        if "searches" in current and any(reference is level for level in current.get("pyr1", ())):
            core = args[2] if len(args) > 2 else kwargs.get("core")
            current["searches"].append(dict(reference=reference, target=target, target_mask=target_mask, H=H, d=d,
                                            t0=t0.copy(), radius=radius, window=window, core=core,
                                            t=answer[0].copy(), score=answer[1].copy()))
        return answer

    dense.match_region, pipeline.match_region = match_region, match_region
    dense.match_fields, epipolar.search_level = match_fields, search_level
    try:
        yield
    finally:
        dense.match_region, dense.match_fields, epipolar.search_level = originals
        pipeline.match_region = originals[0]


def rendered_surface(pair) -> RayCaster:
    """The surface the images were rendered from: made again from ``truth/scene.json``'s spec when the pair has one
    and its cameras are the pair's, else the truth DEM. The truth DEM holds that surface's heights at its cell
    centres only, and between them its bilinear surface departs from the rendered one, most over steep, curved
    relief, where the matches' errors are measured."""
    scene_file = Path(pair.folder) / "truth" / "scene.json"
    if scene_file.is_file():
        spec = json.loads(scene_file.read_text()).get("spec")
        if spec is not None:
            prepared = prepare_pair(SynthSpec(**spec))
            if all(np.allclose(prepared.cameras[v], pair.truth_cameras[v]) for v in ("left", "right")):
                return prepared.caster
    return RayCaster(Heightfield(*read_geotiff(pair.truth_dem)))


def true_correspondences(pair) -> tuple[np.ndarray, np.ndarray]:
    """``(h, w, 2)`` true second-image positions of every first-image pixel, and ``(h, w)`` whether both true
    cameras see it."""
    h, w = pair.left.data.shape
    P1, P2 = pair.truth_cameras["left"], pair.truth_cameras["right"]
    caster = rendered_surface(pair)
    rows, cols = np.mgrid[0:h, 0:w]
    X = caster.cast_pixels(P1, np.column_stack([cols.ravel(), rows.ravel()]).astype(float))
    hit = np.all(np.isfinite(X), axis=1)
    X = np.nan_to_num(X)
    seen = hit & visible(caster, P2, (pair.right.width, pair.right.height), X, VISIBILITY_TOLERANCE_PX)
    return project(P2, X).reshape(h, w, 2), seen.reshape(h, w)


def level_rows(passed: dict, uv2_true: np.ndarray, seen: np.ndarray, min_score: float) -> list[str]:
    """The figures of each forward search of one dense pass (see the module docstring)."""
    h, w = seen.shape
    M = passed["M"]
    shift = M @ np.linalg.inv(passed["M_I"])  # the translation to the tile's second window
    shift /= shift[2, 2]
    q = np.column_stack(apply_homography(np.linalg.inv(M), uv2_true[..., 0].ravel() + shift[0, 2],
                                         uv2_true[..., 1].ravel() + shift[1, 2])).reshape(h, w, 2)
    lines = []
    for search in passed["searches"]:
        shape = search["t"].shape
        level = int(round(np.log2(h / shape[0])))
        f = 2**level
        rows = np.clip(np.arange(shape[0]) * f + (f - 1) // 2, 0, h - 1)
        cols = np.clip(np.arange(shape[1]) * f + (f - 1) // 2, 0, w - 1)
        here = np.stack(np.meshgrid(np.arange(shape[1]), np.arange(shape[0])), axis=-1)
        t_true = np.sum((q[np.ix_(rows, cols)] / f - here) * search["d"], axis=-1).astype(np.float32)
        s = seen[np.ix_(rows, cols)]
        ref = epipolar._Reference.of(search["reference"], search["window"])
        truth_score = epipolar._candidates(ref, None, search["target"], search["target_mask"], search["H"],
                                           search["d"], t_true, 0, search["core"])[0][0][s]
        pred = np.abs(search["t0"] - t_true)[s]
        err = np.abs(search["t"] - t_true)[s]
        score_ok = np.mean(search["score"][s] >= min_score)
        lines.append(f"  level {level} {shape[1]}x{shape[0]} r{search['radius']}: "
                     f"pred<=r {100 * np.mean(pred <= search['radius']):5.1f}%  <1 px {100 * np.mean(err < 1):5.1f}%  "
                     f"<3 px {100 * np.mean(err < 3):5.1f}%  score ok {100 * score_ok:5.1f}%  "
                     f"truth score {np.median(truth_score):.2f} ({100 * np.mean(truth_score >= min_score):.0f}% ok)")
    fields = passed["fields"]
    t_true = np.sum((q - np.stack(np.meshgrid(np.arange(w), np.arange(h)), axis=-1)) * fields.direction, axis=-1)
    accepted = seen & (fields.reason == 0)
    shares = ", ".join(f"{name} {100 * np.mean(fields.reason[seen] == code):.1f}%"
                       for code, name in [(0, "accepted"), *epipolar.REJECT_REASONS.items()])
    lines.append(f"  level 0 of the seen pixels: {shares}; accepted: median error along the lines "
                 f"{np.median(np.abs(fields.parallax - t_true)[accepted]):.3f} px")
    return lines


def report(folder: str, config_file: str | None) -> None:
    """Prints the figures of one pair folder (see the module docstring)."""
    pair = read_pair(folder)
    if pair.truth_dem is None or pair.truth_cameras is None:
        print(f"{folder}: no truth/dem.tif with truth/cameras.json; skipped")
        return
    config = with_pair_overrides(load_config(config_file), pair)
    uv2_true, seen = true_correspondences(pair)
    record: list = []
    with observed_dense_stage(record):
        pipeline.match_pair(pair.left.data, pair.right.data, *(pair.tiepoints or (None, None)), config)
    if not record or record[-1]["fields"].parallax.shape != seen.shape:
        print(f"{folder}: matched by tiles; this script reads one whole-image dense pass only")
        return
    print(f"{folder}: {int(seen.sum())} pixels seen by both true cameras; {len(record)} dense passes, the last:")
    print("\n".join(level_rows(record[-1], uv2_true, seen, config.matching.min_score)))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("pairs", nargs="+", help="pair folders made by `stereo synth`")
    parser.add_argument("--config", help="a config file over the defaults")
    args = parser.parse_args(argv)
    for folder in args.pairs:
        try:
            report(folder, args.config)
        except StereoError as error:
            print(f"diag_levels: error: {error}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
