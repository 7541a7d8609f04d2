"""Image reading and writing (stereo.io.images)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
import tifffile

from stereo.errors import InputError, InputFileError
from stereo.io.images import LUMINANCE, Image, image_shape, read_image, write_image
from tests.jpeg_exif import exif_app1

SHAPE = (21, 34)


def samples(bits, rgb, seed=0):
    rng = np.random.default_rng(seed)
    top = 255 if bits == 8 else 65535
    shape = SHAPE + ((3,) if rgb else ())
    return rng.integers(0, top + 1, shape).astype(np.uint8 if bits == 8 else np.uint16)


def grey_of(s):
    return s.astype(np.float32) if s.ndim == 2 else s.astype(np.float32) @ LUMINANCE


@pytest.mark.parametrize("suffix, compression", [(".tif", None), (".tif", "deflate"), (".tiff", "lzw"), (".png", None)])
@pytest.mark.parametrize("bits", [8, 16])
@pytest.mark.parametrize("rgb", [False, True])
def test_round_trip_lossless(tmp_path, suffix, compression, bits, rgb):
    s = samples(bits, rgb)
    path = write_image(tmp_path / f"img{suffix}", s, bits, compression=compression)
    image = read_image(path)
    assert image.bits == bits and image.path == path
    assert image.data.dtype == np.float32 and image.shape == SHAPE
    np.testing.assert_allclose(image.data, grey_of(s), rtol=1e-6)


def test_luminance_weights_and_channel_order(tmp_path):
    # One colour per image: a swap of R and B (OpenCV's BGR order) would change the grey value.
    colour = np.zeros(SHAPE + (3,), dtype=np.uint8)
    colour[..., 0], colour[..., 1], colour[..., 2] = 200, 100, 50
    expected = 0.299 * 200 + 0.587 * 100 + 0.114 * 50
    for suffix in (".png", ".tif"):
        image = read_image(write_image(tmp_path / f"c{suffix}", colour))
        np.testing.assert_allclose(image.data, expected, rtol=1e-6)


def test_jpeg_round_trip_is_close(tmp_path):
    yy, xx = np.mgrid[0:64, 0:80]
    smooth = 120 + 60 * np.sin(xx / 9.0) * np.cos(yy / 7.0)
    image = read_image(write_image(tmp_path / "s.jpg", smooth))
    assert image.bits == 8
    assert np.abs(image.data - smooth).mean() < 2.0
    rgb = read_image(write_image(tmp_path / "rgb.jpeg", np.dstack([smooth] * 3)))
    assert np.abs(rgb.data - smooth).mean() < 2.5


# What a viewer shows for each EXIF orientation, from the stored raster ``a`` (rows, columns), after the
# EXIF 2.3 definitions (tag 274): 2 mirrors left-right, 3 turns 180 degrees, 4 mirrors top-bottom, 5 is the
# transpose, 6 turns 90 degrees clockwise, 7 is the transverse, 8 turns 90 degrees anticlockwise.
DISPLAYED = {1: lambda a: a, 2: lambda a: a[:, ::-1], 3: lambda a: a[::-1, ::-1], 4: lambda a: a[::-1],
             5: lambda a: a.T, 6: lambda a: np.rot90(a, -1), 7: lambda a: a[::-1, ::-1].T,
             8: lambda a: np.rot90(a, 1)}


@pytest.mark.parametrize("byteorder", ["<", ">"])
@pytest.mark.parametrize("orientation", sorted(DISPLAYED))
def test_jpeg_exif_orientation_is_applied(tmp_path, capsys, orientation, byteorder):
    stored = write_image(tmp_path / "stored.jpg", samples(8, True, seed=orientation))
    raster = read_image(stored).data  # no EXIF: the stored raster
    data = stored.read_bytes()
    tagged = tmp_path / "tagged.jpg"
    tagged.write_bytes(data[:2] + exif_app1(orientation, byteorder) + data[2:])
    image = read_image(tagged)
    np.testing.assert_array_equal(image.data, DISPLAYED[orientation](raster))
    assert image_shape(tagged) == image.shape == DISPLAYED[orientation](raster).shape
    # A mark at stored pixel (row 2, column 5) is where a user sees it, e.g. turned clockwise for 6.
    mark = np.zeros(SHAPE)
    mark[2, 5] = 1
    shown = np.argwhere(DISPLAYED[orientation](mark))[0]
    assert image.data[tuple(shown)] == raster[2, 5]
    assert capsys.readouterr().err == ""  # tifffile's complaint about an IFD without image data stays muted


def test_png_keeps_its_stored_raster_and_broken_exif_is_ignored(tmp_path):
    s = samples(8, False)
    image = read_image(write_image(tmp_path / "p.png", s))
    np.testing.assert_array_equal(image.data, s)
    stored = write_image(tmp_path / "stored.jpg", s)
    data = stored.read_bytes()
    payload = b"Exif\x00\x00II*\x00" + struct.pack("<I", 4096)  # the first IFD past the end of the block
    broken = b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload
    (tmp_path / "broken.jpg").write_bytes(data[:2] + broken + data[2:])
    assert image_shape(tmp_path / "broken.jpg") == read_image(tmp_path / "broken.jpg").shape == SHAPE


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(compression="zlib", tile=(16, 16)),
        dict(compression="lzw", predictor=True),
        dict(compression="zlib", rowsperstrip=3),
        dict(compression=None, tile=(16, 32)),
    ],
)
def test_tiffs_written_by_tifffile(tmp_path, kwargs):
    s = samples(16, False)
    tifffile.imwrite(tmp_path / "t.tif", s, **kwargs)
    image = read_image(tmp_path / "t.tif")
    np.testing.assert_array_equal(image.data, s.astype(np.float32))


def test_twelve_bit_in_uint16_counts_as_16(tmp_path):
    s = (samples(16, False) % 4096).astype(np.uint16)
    tifffile.imwrite(tmp_path / "twelve.tif", s)
    image = read_image(tmp_path / "twelve.tif")
    assert image.bits == 16 and image.data.max() == s.max() <= 4095


def test_planar_rgb_alpha_and_miniswhite(tmp_path):
    rgb = samples(8, True)
    tifffile.imwrite(tmp_path / "planar.tif", np.moveaxis(rgb, -1, 0), photometric="rgb", planarconfig="separate")
    np.testing.assert_allclose(read_image(tmp_path / "planar.tif").data, grey_of(rgb), rtol=1e-6)
    rgba = np.dstack([rgb, np.full(SHAPE, 255, np.uint8)])
    tifffile.imwrite(tmp_path / "rgba.tif", rgba, photometric="rgb", extrasamples=["unassalpha"])
    np.testing.assert_allclose(read_image(tmp_path / "rgba.tif").data, grey_of(rgb), rtol=1e-6)
    grey = samples(8, False)
    tifffile.imwrite(tmp_path / "ga.tif", np.dstack([grey, grey // 2]), photometric="minisblack",
                     extrasamples=["unassalpha"])
    np.testing.assert_array_equal(read_image(tmp_path / "ga.tif").data, grey)
    tifffile.imwrite(tmp_path / "white.tif", grey, photometric="miniswhite")
    np.testing.assert_array_equal(read_image(tmp_path / "white.tif").data, 255 - grey.astype(np.float32))


def test_constant_image_is_accepted(tmp_path):
    image = read_image(write_image(tmp_path / "flat.png", np.full(SHAPE, 7.0)))
    assert np.all(image.data == 7.0)


def truncated(path, fraction=0.6):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    return path


@pytest.mark.parametrize("suffix", [".tif", ".png", ".jpg"])
def test_truncated_files_are_refused(tmp_path, suffix):
    path = truncated(write_image(tmp_path / f"cut{suffix}", samples(8, False), compression=None))
    with pytest.raises(InputFileError, match=rf"cut\{suffix}: not a readable .*truncated or corrupt"):
        read_image(path)


def test_truncated_compressed_tiled_tiff_is_refused(tmp_path):
    tifffile.imwrite(tmp_path / "tiles.tif", samples(16, False, seed=3), compression="zlib", tile=(16, 16))
    with pytest.raises(InputFileError, match="tiles.tif: not a readable TIFF"):
        read_image(truncated(tmp_path / "tiles.tif", 0.8))


@pytest.mark.parametrize(
    "name, make, message",
    [
        ("missing.tif", None, "missing.tif: image file not found"),
        ("garbage.png", lambda p: p.write_bytes(b"\x89PNG not really"), "garbage.png: not a readable PNG"),
        ("garbage.tif", lambda p: p.write_bytes(b"II*\x00 nonsense"), "garbage.tif: not a readable TIFF"),
        ("float.tif", lambda p: tifffile.imwrite(p, np.ones(SHAPE, np.float32)), "float.tif: float32 samples"),
        ("signed.tif", lambda p: tifffile.imwrite(p, np.ones(SHAPE, np.int16)), "signed.tif: int16 samples"),
        ("bands.tif", lambda p: tifffile.imwrite(p, np.ones((4,) + SHAPE, np.uint16), photometric="minisblack",
                                                 planarconfig="separate"), "bands.tif: unsupported TIFF layout"),
        ("palette.tif", lambda p: tifffile.imwrite(p, np.ones(SHAPE, np.uint8), photometric="palette",
                                                   colormap=np.zeros((3, 256), np.uint16)),
         "palette.tif: unsupported TIFF layout .*PALETTE"),
        ("image.bmp", lambda p: p.write_bytes(b"BM"), "image.bmp: unknown image type '.bmp'"),
    ],
)
def test_bad_images_are_refused_with_the_file_named(tmp_path, name, make, message):
    path = tmp_path / name
    if make is not None:
        make(path)
    with pytest.raises(InputFileError, match=message) as err:
        read_image(path)
    assert "expected" in str(err.value) and "\n" not in str(err.value)


def test_write_clips_and_rounds(tmp_path):
    values = np.array([[-5.0, 3.4, 3.6, 300.0]])
    np.testing.assert_array_equal(read_image(write_image(tmp_path / "c.tif", values)).data, [[0, 3, 4, 255]])
    sixteen = read_image(write_image(tmp_path / "c16.png", values * 300, bits=16))
    np.testing.assert_array_equal(sixteen.data, [[0, 1020, 1080, 65535]])


@pytest.mark.parametrize(
    "path, array, bits, message",
    [
        ("a.tif", np.zeros(SHAPE), 12, "bits must be 8 or 16"),
        ("a.tif", np.full(SHAPE, np.nan), 8, "NaN"),
        ("a.tif", np.zeros(SHAPE + (4,)), 8, r"expected an \(H, W\) grey or \(H, W, 3\) RGB"),
        ("a.jpg", np.zeros(SHAPE), 16, "JPEG holds 8-bit samples only"),
        ("a.gif", np.zeros(SHAPE), 8, "unknown image type"),
    ],
)
def test_write_rejects(tmp_path, path, array, bits, message):
    with pytest.raises(InputError, match=message):
        write_image(tmp_path / path, array, bits)


def test_contains_uses_pixel_edges():
    image = Image(np.zeros((10, 20), np.float32), 8)
    uv = np.array([[-0.5, -0.5], [19.5, 9.5], [-0.51, 3], [5, 9.51], [10, 5]])
    np.testing.assert_array_equal(image.contains(uv), [True, True, False, False, True])
