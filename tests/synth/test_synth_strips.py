"""``stereo synth`` by strips (issue 18): the same pixels as a whole-image
render, tiled TIFFs, sizes up to 16384 px and the large scene on small sizes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import tifffile

from stereo.errors import ConfigError
from stereo.geometry import project
from stereo.geometry.projection import inside_image
from stereo.io.geotiff import read_geotiff
from stereo.io.pairfolder import read_pair
from stereo.synth import scene as scene_module
from stereo.synth.radiometry import expose
from stereo.synth.scene import SynthSpec, prepare_pair, render_pair, render_radiance, synthesize

ROOT = Path(__file__).resolve().parents[2]


def test_a_sample_pair_renders_pixel_for_pixel_as_committed(tmp_path):
    """sample_pairs/urban (512 px) was rendered whole, before strips: the
    streamed render writes the same images and truth DEM, now as tiled TIFFs."""
    folder = tmp_path / "urban"
    synthesize(folder, SynthSpec(terrain="urban", seed=3, size=512))
    for name in ("left.tif", "right.tif", "truth/dem.tif"):
        np.testing.assert_array_equal(tifffile.imread(folder / name),
                                      tifffile.imread(ROOT / "sample_pairs/urban" / name))
    with tifffile.TiffFile(folder / "left.tif") as tif:
        page = tif.pages[0]
        assert page.is_tiled and (page.tilelength, page.tilewidth) == (512, 512)
        assert page.compression == tifffile.COMPRESSION.ADOBE_DEFLATE


def test_strips_are_the_whole_image_render(tmp_path):
    """Over several strips (600 px rows, strips of 512): the blur's halo and
    the noise's order make the strips the image rendered and exposed whole;
    the written files are the in-memory render."""
    spec = SynthSpec(size=600, gsd=6.0, seed=9)
    pair = render_pair(spec)
    radiance = render_radiance(pair.caster, pair.texture, pair.cameras["left"], spec.size)
    rng_noise = scene_module._streams(spec)[5]
    whole = expose(radiance, pair.radiometry["left"], rng_noise, spec.bits)
    np.testing.assert_array_equal(pair.images["left"], whole)
    folder = tmp_path / "p"
    synthesize(folder, spec)
    for view in ("left", "right"):
        np.testing.assert_array_equal(tifffile.imread(folder / f"{view}.tif"), pair.images[view])
    dem, grid = read_geotiff(folder / "truth" / "dem.tif")
    assert grid == pair.truth_grid
    np.testing.assert_array_equal(dem, pair.truth_dem)


def test_sizes_up_to_16384_are_accepted():
    assert SynthSpec(size=16384).size == 16384
    with pytest.raises(ConfigError, match="--size: expected an integer from 64 to 16384"):
        SynthSpec(size=16385)


@pytest.fixture(scope="module")
def large():
    """The large scene (a heightfield of k GSD cells, the procedural texture)
    on a small pair: k = 4 with the heightfield limited to 160 cells."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(scene_module, "LARGE_HEIGHTFIELD_CELLS", 160)
        return render_pair(SynthSpec(size=256, gsd=4.0, seed=5), exact=False)


def test_large_scene_truth_is_its_surface(large):
    hf = large.terrain.heightfield
    assert not large.exact and hf.grid.resolution == 16.0 and max(hf.grid.shape) <= 160
    X, Y = large.truth_grid.cell_centres()
    valid = np.isfinite(large.truth_dem)
    assert 0.1 < valid.mean() < 0.9
    np.testing.assert_allclose(large.truth_dem[valid], hf.sample(X[valid], Y[valid]), atol=1e-3)
    # Every 4th truth cell centre is a heightfield node: the truth is its elevation there.
    nodes = large.truth_dem[::4, ::4]
    z = hf.z[: nodes.shape[0], : nodes.shape[1]]
    np.testing.assert_array_equal(nodes[np.isfinite(nodes)], z[np.isfinite(nodes)])


def test_large_scene_gcps_are_first_hits_and_the_views_correlate(large):
    gcps = large.gcps
    for view in ("left", "right"):
        rows = gcps.image == view
        X = gcps.world_xyz[rows]
        r = gcps.uv[rows] - project(large.cameras[view], X)
        assert np.sqrt(np.mean(r**2)) < 0.5
        hits = large.caster.cast_pixels(large.cameras[view], project(large.cameras[view], X))
        assert np.linalg.norm(hits - X, axis=1).max() < 0.05
    # The true correspondences of the truth DEM carry the texture from one view to the other.
    X, Y = large.truth_grid.cell_centres()
    valid = np.isfinite(large.truth_dem)
    XYZ = np.column_stack([X[valid], Y[valid], large.truth_dem[valid]])
    XYZ = XYZ[np.logical_and.reduce([inside_image(project(large.cameras[v], XYZ), (256, 256))
                                     for v in ("left", "right")])][::7]  # the stereo coverage
    grey = {}
    for view in ("left", "right"):
        uv = project(large.cameras[view], XYZ)
        seen = large.caster.cast_pixels(large.cameras[view], uv)
        grey[view] = (uv, np.linalg.norm(seen - XYZ, axis=1) < 0.5)
    both = grey["left"][1] & grey["right"][1]
    assert both.mean() > 0.5
    values = [large.images[v].astype(float)[np.rint(grey[v][0][both, 1]).astype(int),
                                            np.rint(grey[v][0][both, 0]).astype(int)] for v in ("left", "right")]
    assert np.corrcoef(values[0], values[1])[0, 1] > 0.6
    for view in ("left", "right"):
        image = large.images[view].astype(float)
        assert image[image > 0].std() > 10  # textured, not flat


def test_prepare_pair_holds_no_image(tmp_path):
    pair = prepare_pair(SynthSpec(size=96, gsd=8.0, seed=2))
    assert pair.images == {} and pair.truth_dem is None
    folder = tmp_path / "p"
    synthesize(folder, SynthSpec(size=96, gsd=8.0, seed=2))
    read = read_pair(folder)
    assert read.left.shape == (96, 96) and read.truth_dem is not None
