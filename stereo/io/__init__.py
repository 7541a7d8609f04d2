"""Files in and out: images, GeoTIFF grids, pair folders (and their assembly
from the user's own files, ``pair_init``), other programs' GCP files
(``gcp_formats``), PLY and LAS/LAZ point clouds and CSV match tables (whole,
or chunk by chunk: ``chunked``) and all-or-nothing output folders (one module
each)."""

from stereo.io.atomic import atomic_output_dir, atomic_write_bytes, atomic_write_text, check_output_dir
from stereo.io.geotiff import GeoGrid, parse_crs, read_geotiff, write_geotiff
from stereo.io.images import Image, read_image, write_image
from stereo.io.pairfolder import GroundControl, Pair, read_pair, write_pair
from stereo.io.las import LasWriter, write_las
from stereo.io.matches import MatchesWriter, write_matches
from stereo.io.ply import PlyWriter, read_ply, write_ply

__all__ = [
    "GeoGrid",
    "GroundControl",
    "Image",
    "LasWriter",
    "MatchesWriter",
    "Pair",
    "PlyWriter",
    "atomic_output_dir",
    "atomic_write_bytes",
    "atomic_write_text",
    "check_output_dir",
    "parse_crs",
    "read_geotiff",
    "read_image",
    "read_pair",
    "read_ply",
    "write_geotiff",
    "write_image",
    "write_las",
    "write_matches",
    "write_pair",
    "write_ply",
]
