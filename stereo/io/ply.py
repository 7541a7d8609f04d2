"""Point clouds as binary little-endian PLY files (``points.ply``).

Owns the PLY layout of the output folder: one ``vertex`` element with
``double x, y, z``, one ``float`` property per extra scalar field (e.g.
``score``) and, when given, ``uchar red, green, blue`` last (a colour, or a
grey value replicated: the intensity of :mod:`stereo.io.las` in 8 bits).
Coordinates are float64 because UTM values need it: a northing of 7.65e6 m
in float32 (24-bit mantissa) is quantised to 0.5 m, as coarse as the DEM
cells. Written chunk by chunk by :class:`PlyWriter` (one structured numpy
array a chunk); :func:`write_ply` is one chunk. Also owns the checks of the
per-point float fields that :mod:`stereo.io.las` stores too.
"""

from __future__ import annotations

import re
import shutil
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from stereo.errors import InputError, InputFileError
from stereo.io.chunked import ChunkedWriter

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
_COPY_BUFFER = 1 << 24  # bytes a read of the body copies at close


def field_names(where: str, names: Iterable[str], reserved: tuple[str, ...]) -> tuple[str, ...]:
    """``names`` as a tuple, checked: each an identifier not in ``reserved``
    and none twice. Raises :class:`InputError` prefixed with ``where``."""
    names = tuple(names)
    for name in names:
        if not isinstance(name, str) or not _NAME.match(name) or name in reserved:
            raise InputError(f"{where}: {name!r} is not a usable property name (an identifier other than "
                             f"{', '.join(reserved)})")
    if len(set(names)) != len(names):
        raise InputError(f"{where}: the property names {', '.join(names)} repeat one")
    return names


def float_fields(where: str, fields: dict, names: tuple[str, ...], n: int) -> dict[str, np.ndarray]:
    """``fields`` as ``(n,)`` float32 arrays in the order of ``names``,
    checked: the keys are ``names`` (a chunk of a file has the file's fields),
    each array of shape ``(n,)``. Raises :class:`InputError` prefixed with
    ``where``, naming the first field missing, unexpected or misshapen."""
    missing = [name for name in names if name not in fields]
    unexpected = [name for name in fields if name not in names]
    if missing or unexpected:
        which = f"lacks the field {missing[0]!r}" if missing else f"has the field {unexpected[0]!r}"
        raise InputError(f"{where}: the chunk {which}; the file's fields are {', '.join(names) or 'none'}")
    columns = {}
    for name in names:
        col = np.asarray(fields[name], dtype=np.float32)
        if col.shape != (n,):
            raise InputError(f"{where}: {name}: expected shape ({n},), got {col.shape}")
        columns[name] = col
    return columns


class PlyWriter(ChunkedWriter):
    """``points.ply`` written chunk by chunk: the file :func:`write_ply` writes for the chunks' concatenation.

    ``with PlyWriter(path, fields=("score", "sigma"), rgb=True) as ply: ply.append(xyz, rgb=rgb, score=s,
    sigma=g)``, once a chunk. The header, which comes first, holds the vertex count, known only at
    :meth:`close`: the chunks go to a hidden temporary beside ``path``, and ``close`` writes the header and then
    copies the body after it. Reserving the count's digits in the header and patching them at the end would save
    that copy (one sequential read and write of the body, which for a moment is on the disk twice), but only with a
    padded count (``element vertex 0000001234``), so the file would no longer be the one every earlier run wrote,
    byte for byte (``tests/io/test_ply.py`` holds the writer to those bytes).

    Parameters
    ----------
    path : path-like
        The new file; its folder must exist and it must not.
    fields : sequence of str
        The extra float32 properties, in their order in the file; every chunk has exactly these.
    rgb : bool
        Whether every chunk has ``uchar red, green, blue`` (stored last).
    """

    kind = "PLY"

    def __init__(self, path, fields: Iterable[str] = (), rgb: bool = False):
        super().__init__(path)
        self.fields = field_names(str(self.path), fields, reserved=("x", "y", "z", *_RGB))
        self.rgb = bool(rgb)
        self._properties = [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), *((name, "<f4") for name in self.fields),
                            *((name, "u1") for name in (_RGB if self.rgb else ()))]
        self.dtype = np.dtype(self._properties)
        self.count = 0
        with self._writing():
            self._body = self._temporary()

    def append(self, xyz, rgb=None, **fields) -> None:
        """Write the next chunk of points.

        Parameters
        ----------
        xyz : (N, 3) array
            World coordinates, stored as float64.
        rgb : (N, 3) uint8 array
            Colours; given exactly when the writer was made with ``rgb=True``.
        **fields : (N,) arrays
            The writer's ``fields``, stored as float32.
        """
        where = str(self.path)
        pts = np.asarray(xyz, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"{where}: xyz: expected an (N, 3) array, got shape {pts.shape}")
        columns = float_fields(where, fields, self.fields, len(pts))
        if (rgb is not None) != self.rgb:
            raise InputError(f"{where}: the chunk {'lacks' if self.rgb else 'has'} rgb; the file's points "
                             f"{'all have' if self.rgb else 'have no'} colours")
        if self.rgb:
            colour = np.asarray(rgb)
            if colour.shape != (len(pts), 3) or colour.dtype != np.uint8:
                raise InputError(f"{where}: rgb: expected a ({len(pts)}, 3) uint8 array, got {colour.dtype} "
                                 f"{colour.shape}")
            columns.update(zip(_RGB, colour.T))
        records = np.empty(len(pts), dtype=self.dtype)
        records["x"], records["y"], records["z"] = pts.T
        for name, col in columns.items():
            records[name] = col
        with self._writing():
            self._body.write(records.tobytes())
        self.count += len(pts)

    def header(self) -> bytes:
        """The PLY header of the points appended so far."""
        lines = ["ply", "format binary_little_endian 1.0", "comment written by stereo", f"element vertex {self.count}"]
        lines += [f"property {_TYPE_NAMES[code]} {name}" for name, code in self._properties]
        lines.append("end_header")
        return ("\n".join(lines) + "\n").encode("ascii")

    def _finish(self) -> None:
        out = self._create(self.path)
        out.write(self.header())
        self._body.seek(0)
        shutil.copyfileobj(self._body, out, _COPY_BUFFER)


def write_ply(path, xyz, *, rgb=None, **scalar_fields) -> Path:
    """Write points as a binary little-endian PLY: one chunk of a :class:`PlyWriter`.

    Parameters
    ----------
    path : path-like
        The new file; its folder must exist and it must not.
    xyz : (N, 3) array
        World coordinates, stored as float64.
    **scalar_fields : (N,) arrays
        Extra per-point properties (``score=...``), stored as float32 under
        their keyword names.
    rgb : (N, 3) uint8 array, optional
        Colours, stored as ``uchar red, green, blue`` after the other
        properties.
    """
    with PlyWriter(path, fields=scalar_fields, rgb=rgb is not None) as ply:
        ply.append(xyz, rgb=rgb, **scalar_fields)
    return ply.path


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
