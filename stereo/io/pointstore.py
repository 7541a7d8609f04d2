"""World points on disk, partitioned by ground blocks, for grids larger than memory.

Owns :class:`PointStore`: the world points of a run appended in chunks as
they are made (from image tiles, in any order), each with named per-point
fields (``sigma``, ``reliable``, ...), and the points of any ground box
read back without reading the others, so that the DEM is made tile by tile
(:func:`stereo.dem.tiled.make_dem_tiled`) and no stage holds every point.

The ground is cut into square blocks of ``block_m`` metres on a fixed
lattice: a point ``(x, y)`` lies in block ``(floor(x / block_m), floor(y /
block_m))``, whose points are one file of raw records (``xyz`` three
float64, then the fields in the order of the first append, numpy's
structured layout) appended to as chunks arrive. A box reads the blocks it
meets and keeps the points inside it. A block's file is opened, appended
to and closed in one step, so one file at most is open whatever the number
of blocks; appended points wait in a buffer of ``buffer_bytes`` and are
sorted into their blocks when it is full (and before a read), so memory
is that buffer, and a read's points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stereo.errors import InputError, InputFileError
from stereo.geometry.checks import as_points

BUFFER_BYTES = 4 << 20
_SUFFIX = ".pts"


class PointStore:
    """An on-disk store of world points and their fields, by ground blocks.

    Parameters
    ----------
    folder : path-like
        A folder the store makes (its parent must exist, it must not) and
        removes on :meth:`close`, holding nothing but the blocks' files.
    block_m : float
        Side of the ground blocks, metres (> 0): a read of a box reads the
        blocks it meets, so a block about a DEM tile's side reads little
        more than the tile while keeping the files few.
    buffer_bytes : int
        Appended points wait in memory up to this many bytes.

    The store is a context manager (closed on exit).
    """

    def __init__(self, folder, block_m: float, buffer_bytes: int = BUFFER_BYTES):
        if isinstance(block_m, bool) or not isinstance(block_m, (int, float, np.number)) \
                or not (math.isfinite(block_m) and block_m > 0):
            raise InputError(f"PointStore: block_m must be a positive number of metres, got {block_m!r}")
        if isinstance(buffer_bytes, bool) or not isinstance(buffer_bytes, (int, np.integer)) or buffer_bytes < 1:
            raise InputError(f"PointStore: buffer_bytes must be a positive integer, got {buffer_bytes!r}")
        self.folder = Path(folder)
        self.block_m = float(block_m)
        self._buffer_bytes = int(buffer_bytes)
        try:
            self.folder.mkdir()
        except FileExistsError:
            raise InputFileError(f"{self.folder}: already exists; the point store makes a folder of its own") from None
        except OSError as exc:
            raise InputFileError(f"{self.folder}: cannot make the point store's folder ({exc.strerror or exc})") \
                from None
        self._record: np.dtype | None = None  # fixed by the first append
        self._pending: list[np.ndarray] = []
        self._pending_bytes = 0
        self._blocks: dict[tuple[int, int], int] = {}  # points per block on disk
        self._count = 0
        self._lo = np.array([np.inf, np.inf])
        self._hi = np.array([-np.inf, -np.inf])
        self._closed = False

    def __enter__(self) -> PointStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def count(self) -> int:
        """Points appended."""
        return self._count

    @property
    def bounds(self) -> tuple[float, float, float, float] | None:
        """``(x_min, y_min, x_max, y_max)`` of every point appended (None before any)."""
        if not self._count:
            return None
        return (float(self._lo[0]), float(self._lo[1]), float(self._hi[0]), float(self._hi[1]))

    @property
    def fields(self) -> dict[str, np.dtype]:
        """``{name: dtype}`` of the per-point fields (empty before the first append)."""
        if self._record is None:
            return {}
        return {name: self._record[name].base for name in self._record.names[1:]}

    def append(self, xyz, **fields) -> None:
        """Add points: ``xyz`` (N, 3) finite world points (metres) and one
        (N,) array per field. The first append fixes the fields' names and
        dtypes (numbers or booleans); later ones give the same names, cast
        to those dtypes."""
        self._check_open("append")
        xyz = as_points(xyz, "PointStore.append: xyz", dim=3)
        n = len(xyz)
        values = {}
        for name, value in fields.items():
            value = np.asarray(value)
            if value.shape != (n,):
                raise InputError(f"PointStore.append: {name}: expected shape ({n},) (one value per point), "
                                 f"got {value.shape}")
            if value.dtype.kind not in "biuf":
                raise InputError(f"PointStore.append: {name}: expected numbers or booleans, got {value.dtype}")
            values[name] = value
        if self._record is None:
            if "xyz" in values:
                raise InputError("PointStore.append: 'xyz' names the points themselves, not a field")
            self._record = np.dtype([("xyz", np.float64, (3,))] + [(k, v.dtype) for k, v in values.items()])
        expected = list(self._record.names[1:])
        if sorted(values) != sorted(expected):
            raise InputError(f"PointStore.append: expected the fields {expected} of the first append, "
                             f"got {sorted(values)}")
        if n == 0:
            return
        records = np.empty(n, self._record)
        records["xyz"] = xyz
        for name, value in values.items():
            if not np.can_cast(value.dtype, self._record[name], "same_kind"):
                raise InputError(f"PointStore.append: {name}: {value.dtype} does not cast to the store's "
                                 f"{self._record[name]}")
            records[name] = value
        self._pending.append(records)
        self._pending_bytes += records.nbytes
        self._count += n
        self._lo = np.minimum(self._lo, xyz[:, :2].min(axis=0))
        self._hi = np.maximum(self._hi, xyz[:, :2].max(axis=0))
        if self._pending_bytes >= self._buffer_bytes:
            self._flush()

    def read_box(self, x_min: float, y_min: float, x_max: float, y_max: float) -> tuple[np.ndarray, dict]:
        """The points with ``x_min <= x <= x_max`` and ``y_min <= y <= y_max``:
        ``(xyz (N, 3) float64, {field: (N,) array})``, block by block (in
        each block, in the order appended)."""
        self._check_open("read_box")
        return self.view().read_box(x_min, y_min, x_max, y_max)

    def view(self) -> StoreView:
        """The points appended so far as a :class:`StoreView`, which other
        processes can read while the store stays open."""
        self._check_open("view")
        self._flush()
        return StoreView(self.folder, self.block_m, self._record, frozenset(self._blocks))

    def close(self) -> None:
        """Remove the blocks' files and the folder (a folder holding anything
        else is left, with that); idempotent."""
        if self._closed:
            return
        self._closed = True
        self._pending = []
        for key in self._blocks:
            self._path(key).unlink(missing_ok=True)
        try:
            self.folder.rmdir()
        except OSError:
            pass

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise InputError(f"PointStore.{what}: the store in {self.folder} is closed")

    def _path(self, key: tuple[int, int]) -> Path:
        return block_path(self.folder, key)

    def _flush(self) -> None:
        """Sort the buffered points into their blocks and append each block's to its file."""
        if not self._pending:
            return
        records = np.concatenate(self._pending)
        self._pending, self._pending_bytes = [], 0
        bx = np.floor(records["xyz"][:, 0] / self.block_m).astype(np.int64)
        by = np.floor(records["xyz"][:, 1] / self.block_m).astype(np.int64)
        order = np.lexsort((by, bx))
        records, bx, by = records[order], bx[order], by[order]
        starts = np.flatnonzero(np.r_[True, (np.diff(bx) != 0) | (np.diff(by) != 0)])
        ends = np.r_[starts[1:], len(records)]
        for start, end in zip(starts, ends):
            key = (int(bx[start]), int(by[start]))
            try:
                with open(self._path(key), "ab") as fh:
                    fh.write(records[start:end].tobytes())
            except OSError as exc:
                raise InputFileError(f"{self._path(key)}: cannot write the point store ({exc.strerror or exc})") \
                    from None
            self._blocks[key] = self._blocks.get(key, 0) + int(end - start)


@dataclass(frozen=True)
class StoreView:
    """A read-only view of a :class:`PointStore`'s blocks, picklable: a
    worker process reads the points of a box from the same files (the DEM's
    tiles made in parallel, :mod:`stereo.dem.tiled`). Valid while the store
    is open and nothing more is appended."""

    folder: Path
    block_m: float
    record: np.dtype | None
    blocks: frozenset

    def read_box(self, x_min: float, y_min: float, x_max: float, y_max: float) -> tuple[np.ndarray, dict]:
        """:meth:`PointStore.read_box`."""
        box = (x_min, y_min, x_max, y_max)
        if not all(isinstance(v, (int, float, np.number)) and math.isfinite(v) for v in box) \
                or x_max < x_min or y_max < y_min:
            raise InputError(f"PointStore.read_box: expected finite x_min <= x_max, y_min <= y_max, got {box}")
        if self.record is None:
            return np.zeros((0, 3)), {}
        bx0, by0 = math.floor(x_min / self.block_m), math.floor(y_min / self.block_m)
        bx1, by1 = math.floor(x_max / self.block_m), math.floor(y_max / self.block_m)
        if (bx1 - bx0 + 1) * (by1 - by0 + 1) <= len(self.blocks):
            keys = [(bx, by) for bx in range(bx0, bx1 + 1) for by in range(by0, by1 + 1) if (bx, by) in self.blocks]
        else:
            keys = sorted(k for k in self.blocks if bx0 <= k[0] <= bx1 and by0 <= k[1] <= by1)
        parts = []
        for key in keys:
            path = block_path(self.folder, key)
            try:
                records = np.fromfile(path, dtype=self.record)
            except OSError as exc:
                raise InputFileError(f"{path}: cannot read the point store ({exc.strerror or exc})") from None
            x, y = records["xyz"][:, 0], records["xyz"][:, 1]
            parts.append(records[(x >= x_min) & (x <= x_max) & (y >= y_min) & (y <= y_max)])
        records = np.concatenate(parts) if parts else np.zeros(0, self.record)
        return np.ascontiguousarray(records["xyz"]), {name: records[name].copy() for name in self.record.names[1:]}


def block_path(folder: Path, key: tuple[int, int]) -> Path:
    """The file of block ``key`` of a store in ``folder``."""
    return Path(folder) / f"{key[0]}_{key[1]}{_SUFFIX}"
