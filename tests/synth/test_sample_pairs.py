"""The committed sample pairs stay contract-valid and match how they were made."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from stereo.io.geotiff import read_geotiff
from stereo.io.pairfolder import read_pair
from stereo.geometry.projection import project
from stereo.synth.scene import SynthSpec, frame_and_rig

ROOT = Path(__file__).resolve().parents[2]
SAMPLES = ROOT / "sample_pairs"
PAIRS = {"hills": 1024, "quick": 256, "urban": 512}


@pytest.mark.parametrize("name", sorted(PAIRS))
def test_sample_pair_reads_and_agrees_with_its_truth(name):
    folder = SAMPLES / name
    pair = read_pair(folder)
    size = PAIRS[name]
    assert pair.views == ("left", "right")
    assert pair.left.shape == pair.right.shape == (size, size) and pair.left.bits == 8
    assert pair.crs_epsg == 32633 and pair.truth_dem is not None
    assert len(pair.tiepoints[0]) == 5 and len(np.unique(pair.gcps.ids)) == 12
    # GCP observations are the true projections up to their 0.3 px noise.
    for view in ("left", "right"):
        rows = pair.gcps.image == view
        r = pair.gcps.uv[rows] - project(pair.truth_cameras[view], pair.gcps.world_xyz[rows])
        assert np.sqrt(np.mean(r**2)) < 0.6
    dem, grid = read_geotiff(pair.truth_dem)
    assert grid.epsg == 32633 and grid.resolution == pair.dem_resolution
    assert dem.dtype == np.float32 and np.isfinite(dem).mean() > 0.1


@pytest.mark.parametrize("name", sorted(PAIRS))
def test_sample_pair_is_made_by_its_recorded_command(name):
    """The README and the script give the command; ``truth/scene.json`` records
    it in full, and its cameras are those the spec designs (cheap to check:
    no rendering)."""
    scene = json.loads((SAMPLES / name / "truth" / "scene.json").read_text())
    spec = SynthSpec(**scene["spec"])
    assert scene["command"] == spec.command(f"sample_pairs/{name}")
    script = (ROOT / "scripts" / "make_sample_pairs.sh").read_text()
    readme = (SAMPLES / "README.md").read_text()
    line = re.search(rf"stereo synth --out sample_pairs/{name} [^\n`]*", readme).group(0)
    assert line in script
    cameras = json.loads((SAMPLES / name / "truth" / "cameras.json").read_text())
    rig = frame_and_rig(spec)[3]
    for view, P in rig.cameras.items():
        np.testing.assert_allclose(cameras[view], P, rtol=1e-12)


def test_sample_pairs_stay_small():
    # Most of it is the truth DEMs, which cover every view (the occluders of the stereo coverage too).
    total = sum(p.stat().st_size for p in SAMPLES.rglob("*") if p.is_file())
    assert total < 7e6
