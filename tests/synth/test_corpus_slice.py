"""The CI slice of the corpus of ``scripts/bench_corpus.py``: three small
scenes (hills, mountain, urban) rendered by ``stereo synth``, run through
``stereo batch`` and scored by ``stereo eval``, each held to the figures
measured when the slice was made, within a margin."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from stereo.geometry.projection import project
from stereo.io.geotiff import read_geotiff
from stereo.io.pairfolder import read_pair
from stereo.synth.raycast import RayCaster
from stereo.synth.terrain import Heightfield
from stereo.synth.visibility import pixel_lattice, visible

SCRIPTS = Path(__file__).resolve().parents[2] / "scripts"
sys.path.insert(0, str(SCRIPTS))
import bench_corpus

# Per scene of bench_corpus.SLICE: the height NMAD in parallax pixels and the
# completeness (%) measured when the slice was made (`python
# scripts/bench_corpus.py --slice`). The runs are deterministic functions of
# the scenes and the code, so the margins only leave room for platform
# differences (OpenCV, BLAS) and for changes that trade a little of one
# figure for the other: a scene fails the test when its NMAD grows by more
# than NMAD_MARGIN (a fraction) or its completeness drops by more than
# COMPLETENESS_MARGIN points. A change that improves them should lower these.
MEASURED = {"h901": (0.188, 90.6), "m902": (0.781, 78.9), "u903": (0.190, 87.5)}
NMAD_MARGIN = 0.25
COMPLETENESS_MARGIN = 5.0


@pytest.fixture(scope="module")
def pairs(tmp_path_factory):
    return bench_corpus.make_corpus(tmp_path_factory.mktemp("corpus") / "scenes", bench_corpus.SLICE, workers=2)


@pytest.fixture(scope="module")
def rows(pairs, tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    return {row.name: row for row in bench_corpus.run_corpus(pairs, bench_corpus.SLICE, runs, workers=2)}


def test_slice_is_small_and_covers_every_terrain():
    assert {d.terrain for d in bench_corpus.SLICE} == {"hills", "mountain", "urban"}
    assert all(256 <= d.size <= 384 for d in bench_corpus.SLICE)
    assert set(MEASURED) == {d.name for d in bench_corpus.SLICE}


@pytest.mark.parametrize("name", sorted(MEASURED))
def test_slice_scene_holds_its_figures(rows, name):
    row = rows[name]
    ours = row.figures("ours")
    assert ours is not None, f"{name} failed: {row.ours.get('reason') or row.ours.get('eval_note')}"
    nmad_px, completeness = MEASURED[name]
    assert ours["nmad_px"] <= nmad_px * (1 + NMAD_MARGIN), ours
    assert ours["completeness"] >= completeness - COMPLETENESS_MARGIN, ours
    # The matching's share: the same matches through the true cameras err less than through the GCPs' orientation.
    assert 0 < ours["matching_px"] <= ours["nmad_px"] * 1.05, ours
    # The baseline ran beside it (its figures are the bench's to report, not a test's).
    assert row.opencv["status"] in ("ok", "failed") and row.opencv["wall_s"] is not None
    assert row.parallax_px > 5.0


def test_corpus_draws_span_the_axes_of_the_issue():
    draws = bench_corpus.CORPUS
    assert len(draws) >= 30 and len({d.name for d in draws}) == len(draws)
    assert {d.terrain for d in draws} == {"hills", "mountain", "urban"} and {d.bits for d in draws} == {8, 16}
    for axis, lo, hi in (("off_nadir", 10, 45), ("roll_diff", 0, 180), ("scale", 0.6, 1.6),
                         ("base_height", 0.08, 0.8), ("gcp_noise", 0.1, 1.0), ("size", 512, 768),
                         ("parallax_px", 10, 400)):
        values = [abs(getattr(d, axis)) if axis == "roll_diff" else getattr(d, axis) for d in draws]
        assert min(values) == lo and max(values) == hi, axis
    for draw in draws[:3]:
        assert bench_corpus.scene_spec(draw).relief > 0


def test_matching_nmad_of_exact_matches_is_the_gridding_alone(pairs, tmp_path):
    # The town's flat roofs and streets gridded from exact matches every second pixel: nothing but the walls'
    # cells can err, and the NMAD ignores those.
    pair = read_pair(pairs["u903"])
    P1, P2 = pair.truth_cameras["left"], pair.truth_cameras["right"]
    caster = RayCaster(Heightfield(*read_geotiff(pair.truth_dem)))
    uv1 = pixel_lattice((pair.left.width, pair.left.height), 2)
    xyz = caster.cast_pixels(P1, uv1)
    seen = visible(caster, P2, (pair.right.width, pair.right.height), xyz, tolerance=0.5)
    rows = np.column_stack([uv1[seen], project(P2, xyz[seen]), np.ones(int(seen.sum()))])
    np.savetxt(tmp_path / "matches.csv", rows, delimiter=",", fmt="%.4f", comments="",
               header="u_left,v_left,u_right,v_right,score")
    assert bench_corpus.matching_nmad(pairs["u903"], tmp_path) < 0.02
    assert bench_corpus.matching_nmad(pairs["u903"], tmp_path / "nothing here") is None
    (tmp_path / "one").mkdir()
    (tmp_path / "one" / "matches.csv").write_text("u_left,v_left,u_right,v_right,score\n10,10,12,11,0.9\n")
    assert bench_corpus.matching_nmad(pairs["u903"], tmp_path / "one") is None  # no DEM to score: "-", not a crash
