"""Limits before allocation (issue 17): an image is refused from its header, a
DEM from its cell count, and running out of memory is one line naming the stage."""

from __future__ import annotations

import shutil
import struct
import zlib
from pathlib import Path

import pytest
import tifffile

from stereo.cli.main import main
from stereo.io.images import image_shape

ROOT = Path(__file__).resolve().parents[2]
QUICK = ROOT / "sample_pairs" / "quick"


@pytest.fixture
def pair(tmp_path):
    folder = tmp_path / "quick"
    shutil.copytree(QUICK, folder)
    return folder


def one_line_error(capsys, *args) -> str:
    status = main([str(a) for a in args])
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("stereo: error: "), err
    return lines[0]


def png_header(width: int, height: int) -> bytes:
    """A PNG signature and IHDR chunk claiming ``width`` x ``height`` grey pixels, and no image data."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr
    return b"\x89PNG\r\n\x1a\n" + chunk + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))


def test_a_tiff_claiming_a_huge_raster_is_refused_from_its_header(capsys, pair, tmp_path):
    (pair / "left.tif").unlink()
    tifffile.imwrite(pair / "left.tif", shape=(100000, 100000), dtype="uint8")  # a sparse file: no data on disk
    line = one_line_error(capsys, "run", pair, "--out", tmp_path / "out")
    assert "left.tif: 100000 x 100000 pixels (10000 MP), more than io.max_pixels (400 MP)" in line
    assert not (tmp_path / "out").exists()


def test_a_png_claiming_a_huge_raster_is_refused_and_the_limit_is_a_config_key(capsys, pair, tmp_path):
    (pair / "left.tif").unlink()
    (pair / "left.png").write_bytes(png_header(30000, 30000))
    assert image_shape(pair / "left.png") == (30000, 30000)
    assert "left.png: 30000 x 30000 pixels (900 MP), more than io.max_pixels" in \
        one_line_error(capsys, "run", pair, "--out", tmp_path / "out")
    config = tmp_path / "small.yaml"
    config.write_text("io:\n  max_pixels: 1000\n")
    assert "quick/left.tif: 256 x 256 pixels (0.065536 MP), more than io.max_pixels (0.001 MP)" in \
        one_line_error(capsys, "run", QUICK, "--out", tmp_path / "out", "--config", config)


def test_io_keys_are_refused_in_pair_yaml(capsys, pair, tmp_path):
    (pair / "pair.yaml").write_text((pair / "pair.yaml").read_text() + "io.max_pixels: 1000000000\n")
    assert "pair.yaml: io.max_pixels: set the io keys in the --config file" in \
        one_line_error(capsys, "run", pair, "--out", tmp_path / "out")


@pytest.mark.parametrize("text, words", [
    ("dem.resolution: 1.0e6\n", "dem.resolution: 1e+06 m gives a DEM of 1 x 1 cells; expected a cell size near"),
    ("dem.resolution: 1000000\n", "dem.resolution: 1e+06 m gives a DEM of 1 x 1 cells"),
    ("dem_resolution: 500\n", "pair.yaml: dem_resolution: 500 m gives a DEM of"),
])
def test_a_dem_of_a_few_cells_names_its_key(capsys, pair, tmp_path, text, words):
    (pair / "pair.yaml").write_text((pair / "pair.yaml").read_text() + text)
    assert words in one_line_error(capsys, "run", pair, "--out", tmp_path / "out", "--no-report")
    assert not (tmp_path / "out").exists()


def test_a_dem_larger_than_the_memory_is_refused_before_it_is_made(capsys, pair, tmp_path, monkeypatch):
    import stereo.run as run_module

    monkeypatch.setattr(run_module, "available_memory", lambda: 10**8)
    (pair / "pair.yaml").write_text((pair / "pair.yaml").read_text() + "dem.resolution: 0.05\n")
    line = one_line_error(capsys, "run", pair, "--out", tmp_path / "out", "--no-report")
    assert "dem.resolution: 0.05 m gives a DEM of" in line and "which needs about" in line
    assert "0.1 GB are available; choose a coarser dem.resolution (the ground sample distance is" in line


def test_running_out_of_memory_names_the_stage(capsys, tmp_path, monkeypatch):
    import stereo.run as run_module

    def no_memory(*_args, **_kwargs):
        raise MemoryError

    monkeypatch.setattr(run_module, "make_dem", no_memory)
    line = one_line_error(capsys, "run", QUICK, "--out", tmp_path / "out", "--no-report")
    assert "quick: out of memory in the dem stage; choose a coarser dem.resolution" in line
    assert list(tmp_path.iterdir()) == []
