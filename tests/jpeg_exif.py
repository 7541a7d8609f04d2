"""JPEGs with an EXIF orientation, for the tests of the image reader and of `stereo pair init`."""

from __future__ import annotations

import struct
from pathlib import Path


def exif_app1(orientation: int, byteorder: str) -> bytes:
    """An APP1 segment holding an EXIF block, as cameras write it: a TIFF
    header and one IFD with Make and Orientation (written by hand, so that
    the test needs no imaging library besides the project's)."""
    head = b"MM\x00*" if byteorder == ">" else b"II*\x00"
    ifd = struct.pack(byteorder + "H", 2)
    ifd += struct.pack(byteorder + "HHI4s", 0x010F, 2, 4, b"cam\x00")  # Make, ASCII, inline
    ifd += struct.pack(byteorder + "HHIHH", 0x0112, 3, 1, orientation, 0)  # Orientation, SHORT
    payload = b"Exif\x00\x00" + head + struct.pack(byteorder + "I", 8) + ifd + struct.pack(byteorder + "I", 0)
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def with_orientation(jpeg: Path, orientation: int, byteorder: str = "<") -> Path:
    """Insert an EXIF block with ``orientation`` after the start of image of ``jpeg`` (in place)."""
    data = jpeg.read_bytes()
    jpeg.write_bytes(data[:2] + exif_app1(orientation, byteorder) + data[2:])
    return jpeg
