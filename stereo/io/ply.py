"""Point clouds as binary little-endian PLY files (``points.ply``).

Owns the PLY layout of the output folder: one ``vertex`` element with
``double x, y, z``, one ``float`` property per extra scalar field (e.g.
``score``) and, when given, ``uchar red, green, blue`` last (a colour, or a
grey value replicated: the intensity of :mod:`stereo.io.las` in 8 bits).
Coordinates are float64 because UTM values need it: a northing of 7.65e6 m
in float32 (24-bit mantissa) is quantised to 0.5 m, as coarse as the DEM
cells. Written in one block from a structured numpy array.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from stereo.errors import InputError, InputFileError

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_ENDIAN = {"binary_little_endian": "<", "binary_big_endian": ">"}
_TYPE_NAMES = {"<f8": "double", "<f4": "float", "u1": "uchar"}
_RGB = ("red", "green", "blue")


def float_fields(caller: str, fields: dict, n: int, reserved: tuple[str, ...]) -> dict[str, np.ndarray]:
    """``fields`` as ``(n,)`` float32 arrays, checked: each name an
    identifier not in ``reserved``, each array of shape ``(n,)``. Raises
    :class:`InputError` prefixed with ``caller``."""
    columns = {}
    for name, values in fields.items():
        if not _NAME.match(name) or name in reserved:
            raise InputError(f"{caller}: {name!r} is not a usable property name (an identifier other than "
                             f"{', '.join(reserved)})")
        col = np.asarray(values, dtype=np.float32)
        if col.shape != (n,):
            raise InputError(f"{caller}: {name}: expected shape ({n},), got {col.shape}")
        columns[name] = col
    return columns


def write_ply(path, xyz, *, rgb=None, **scalar_fields) -> Path:
    """Write points as a binary little-endian PLY.

    Parameters
    ----------
    path : path-like
        Output file; its folder must exist.
    xyz : (N, 3) array
        World coordinates, stored as float64.
    **scalar_fields : (N,) arrays
        Extra per-point properties (``score=...``), stored as float32 under
        their keyword names.
    rgb : (N, 3) uint8 array, optional
        Colours, stored as ``uchar red, green, blue`` after the other
        properties.
    """
    path = Path(path)
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"write_ply: xyz: expected an (N, 3) array, got shape {pts.shape}")
    columns = float_fields("write_ply", scalar_fields, len(pts), reserved=("x", "y", "z", *_RGB))
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), *((name, "<f4") for name in columns)]
    if rgb is not None:
        colour = np.asarray(rgb)
        if colour.shape != (len(pts), 3) or colour.dtype != np.uint8:
            raise InputError(f"write_ply: rgb: expected a ({len(pts)}, 3) uint8 array, got {colour.dtype} "
                             f"{colour.shape}")
        columns.update(zip(_RGB, colour.T))
        fields += [(name, "u1") for name in _RGB]
    records = np.empty(len(pts), dtype=fields)
    records["x"], records["y"], records["z"] = pts.T
    for name, col in columns.items():
        records[name] = col
    header = ["ply", "format binary_little_endian 1.0", "comment written by stereo",
              f"element vertex {len(pts)}"]
    header += [f"property {_TYPE_NAMES[dt]} {name}" for name, dt in fields]
    header.append("end_header")
    try:
        with open(path, "wb") as fh:
            fh.write(("\n".join(header) + "\n").encode("ascii"))
            fh.write(records.tobytes())
    except OSError as exc:
        raise InputFileError(f"{path}: cannot write PLY ({exc.strerror or exc})") from None
    return path


def read_ply(path) -> dict[str, np.ndarray]:
    """Read the ``vertex`` element of a binary PLY as ``{property: (N,) array}``.

    The vertex element must be the first element and hold scalar properties
    only (any later elements, such as faces, are not read).
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read PLY ({exc.strerror or exc})") from None
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise InputFileError(f"{path}: not a PLY file (expected 'ply' ... 'end_header')")
    body = raw.index(b"\n", end) + 1
    lines = [line.strip().split() for line in raw[:end].decode("ascii", "replace").splitlines()]
    endian, count, fields, element = None, None, [], None
    for words in lines:
        if not words or words[0] in ("ply", "comment", "obj_info"):
            continue
        if words[0] == "format":
            endian = _ENDIAN.get(words[1]) if len(words) > 1 else None
            if endian is None:
                raise InputFileError(f"{path}: PLY format {' '.join(words[1:])!r} is not read; expected binary")
        elif words[0] == "element":
            if element is None and words[1:2] != ["vertex"]:
                raise InputFileError(f"{path}: the first PLY element is {words[1:2]}, expected 'vertex'")
            element = words[1]
            if element == "vertex":
                count = int(words[2])
        elif words[0] == "property" and element == "vertex":
            if len(words) != 3 or words[1] not in _PLY_TYPES:
                raise InputFileError(f"{path}: unsupported vertex property {' '.join(words[1:])!r}")
            fields.append((words[2], _PLY_TYPES[words[1]]))
    if endian is None or count is None:
        raise InputFileError(f"{path}: PLY header lacks a format or a vertex element")
    dtype = np.dtype([(name, endian + code) for name, code in fields])
    if len(raw) - body < count * dtype.itemsize:
        raise InputFileError(f"{path}: truncated PLY ({count} vertices announced)")
    records = np.frombuffer(raw, dtype=dtype, count=count, offset=body)
    return {name: records[name].astype(records[name].dtype.newbyteorder("=")) for name, _ in fields}
