"""Images read by window (issue 18): tiled and strip TIFFs by segment, PNG
and JPEG whole up to a size, corrupt tiles named, pyramid levels by strips."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from stereo.errors import InputError, InputFileError
from stereo.io import images as images_module
from stereo.io.geotiff import GeoGrid, read_geotiff, write_geotiff, write_geotiff_strips
from stereo.io.images import ImageSource, read_image, read_window, write_image_strips
from stereo.io.pyramid_strips import pyr_down_strips, pyramid_level
from stereo.match.pyramid import build_pyramid

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def samples():
    """700 x 900 RGB noise, smooth enough to be an image."""
    rng = np.random.default_rng(3)
    rgb = cv2.GaussianBlur(rng.integers(0, 256, (700, 900, 3)).astype(np.uint8), (0, 0), 1.5)
    return rgb


@pytest.mark.parametrize("layout", ["tiled", "strips", "separate", "png", "grey16"])
def test_windows_are_the_whole_images_crops(samples, layout, tmp_path):
    path = tmp_path / ("a.png" if layout == "png" else "a.tif")
    if layout == "tiled":
        tifffile.imwrite(path, samples, tile=(256, 256), compression="zlib", predictor=True, photometric="rgb")
    elif layout == "strips":
        tifffile.imwrite(path, samples, rowsperstrip=64, compression="lzw", photometric="rgb")
    elif layout == "separate":
        tifffile.imwrite(path, np.moveaxis(samples, 2, 0), planarconfig="separate", photometric="rgb",
                         tile=(128, 128))
    elif layout == "png":
        cv2.imwrite(str(path), samples[..., ::-1])
    else:
        tifffile.imwrite(path, samples[..., 0].astype(np.uint16) * 257, tile=(256, 256), compression="zlib")
    whole = read_image(path)
    # The samples exactly; RGB's grey within float32 rounding (the luminance's sums, by BLAS, group by shape).
    same = np.testing.assert_array_equal if layout == "grey16" else \
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=0)
    with ImageSource(path) as source:
        assert source.shape == (700, 900) and source.bits == whole.bits
        for rows, cols in ((slice(0, 700), slice(0, 900)), (slice(100, 650), slice(30, 899)),
                           (slice(255, 257), slice(511, 513)), (slice(699, 700), slice(0, 1))):
            same(source.read(rows, cols), whole.data[rows, cols])
            if layout != "grey16":
                np.testing.assert_array_equal(source.read_samples(rows, cols), samples[rows, cols])
        same(np.concatenate(list(source.strips(100))), whole.data)
    same(read_window(path, slice(10, 20), slice(5, 9)), whole.data[10:20, 5:9])


def test_a_corrupt_tile_is_named_and_the_others_read(samples, tmp_path):
    path = tmp_path / "c.tif"
    tifffile.imwrite(path, samples[:512, :768, 0], tile=(256, 256), compression="zlib")
    with tifffile.TiffFile(path) as tif:
        offset = int(tif.pages[0].dataoffsets[4])  # row 1, column 1 of 2 x 3 tiles
    raw = bytearray(path.read_bytes())
    raw[offset + 8: offset + 64] = bytes(56)
    path.write_bytes(bytes(raw))
    with ImageSource(path) as source:
        np.testing.assert_array_equal(source.read(slice(0, 256)), samples[:256, :768, 0])
        with pytest.raises(InputFileError) as err:
            source.read(slice(300, 400), slice(300, 400))
    message = str(err.value)
    assert "\n" not in message and str(path) in message
    assert "tile 4 (rows 256-511, columns 256-511) is corrupt" in message


def test_a_big_png_is_refused_naming_the_file_and_the_way_out(samples, tmp_path, monkeypatch):
    path = tmp_path / "big.png"
    cv2.imwrite(str(path), samples)
    monkeypatch.setattr(images_module, "CV_MAX_WINDOWED_PIXELS", 600_000)
    with pytest.raises(InputFileError, match=r"big.png: a 900 x 700 PNG \(0.63 MP\) .* tiled TIFF") as err:
        ImageSource(path)
    assert "\n" not in str(err.value)


def test_strip_writers_round_trip(samples, tmp_path):
    grey = samples[:700, :900, 1]
    path = write_image_strips(tmp_path / "s.tif", (grey[r: r + 512] for r in range(0, 700, 512)), grey.shape)
    np.testing.assert_array_equal(tifffile.imread(path), grey)
    dem = np.where(grey > 100, grey.astype(np.float32) / 7, np.nan).astype(np.float32)
    grid = GeoGrid(500_000.0, 4_200_000.0, 2.0, 900, 700, 32633)
    write_geotiff(tmp_path / "whole.tif", dem, grid)
    write_geotiff_strips(tmp_path / "strips.tif", (dem[r: r + 300] for r in range(0, 700, 300)), grid)
    a, ga = read_geotiff(tmp_path / "whole.tif")
    b, gb = read_geotiff(tmp_path / "strips.tif")
    assert ga == gb == grid
    np.testing.assert_array_equal(a, b)
    # The same file, overviews and all, to the byte.
    assert (tmp_path / "strips.tif").read_bytes() == (tmp_path / "whole.tif").read_bytes()
    with pytest.raises(InputError, match="expected strips of 900 columns and 700 rows in all, got one of shape"):
        write_geotiff_strips(tmp_path / "bad.tif", (dem[r: r + 300, :800] for r in range(0, 700, 300)), grid)
    with pytest.raises(InputError, match="the blocks written hold 540000 cells, the grid 630000"):
        write_geotiff_strips(tmp_path / "bad.tif", (dem[r: r + 300] for r in range(0, 600, 300)), grid)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.tif", "strips.tif", "whole.tif"]


@pytest.mark.parametrize("shape", [(256, 256), (255, 301), (37, 20), (1, 5)])
def test_pyramid_levels_by_strips_are_build_pyramids(shape, tmp_path):
    image = tifffile.imread(ROOT / "sample_pairs" / "quick" / "left.tif")[: shape[0], : shape[1]]
    path = tmp_path / "q.tif"
    tifffile.imwrite(path, image, tile=(64, 64), compression="zlib")
    levels = build_pyramid(image.astype(np.float32), 4)
    with ImageSource(path) as source:
        for level in range(4):
            for rows in (64, 7, 1):
                np.testing.assert_array_equal(pyramid_level(source, level, rows), levels[level])
    # Strips that stop short of the rows announced are an error, not a short level.
    with pytest.raises(InputError, match=f"hold {shape[0] - 1} rows, not the {shape[0]} announced"):
        list(pyr_down_strips([image[:-1]], shape[0]))
