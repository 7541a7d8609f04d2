"""Match tables as CSV files (``matches.csv``, ``matches_third.csv``, ``matches_right_third.csv``).

Owns their layout: a header line naming the columns (the caller's, which says which views), then one row a match
of ``u, v`` in the first view and ``u, v`` in the second (pixels, 3 decimals) and the correlation score (4
decimals). Written chunk by chunk by :class:`MatchesWriter`; :func:`write_matches` is one chunk.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from stereo.errors import InputError
from stereo.io.chunked import ChunkedWriter

# One format over the whole chunk: what np.savetxt writes, in half the time.
_ROW = "%.3f,%.3f,%.3f,%.3f,%.4f\n"


class MatchesWriter(ChunkedWriter):
    """A match table written chunk by chunk: ``with MatchesWriter(path, header) as table: table.append(uv1, uv2,
    score)``, once a chunk; the file is :func:`write_matches`'s for the chunks' concatenation.

    Parameters
    ----------
    path : path-like
        The new file; its folder must exist and it must not.
    header : str
        The column names, one line (``"u_left,v_left,u_right,v_right,score"``).
    """

    kind = "CSV"

    def __init__(self, path, header: str):
        super().__init__(path)
        if "\n" in header or "\r" in header:
            raise InputError(f"{self.path}: the header must be one line, got {header!r}")
        with self._writing():
            self._fh = self._create(self.path)
            self._fh.write((header + "\n").encode("utf-8"))

    def append(self, uv1, uv2, score) -> None:
        """Write the next chunk of matches.

        Parameters
        ----------
        uv1, uv2 : (N, 2) arrays
            The matched points in the first and the second view (pixels).
        score : (N,) array
            Their correlation scores.
        """
        self.append_rows(format_rows(uv1, uv2, score, str(self.path)))

    def append_rows(self, rows: bytes) -> None:
        """Write the next chunk as rows :func:`format_rows` made (elsewhere, e.g. in a worker process)."""
        with self._writing():
            self._fh.write(rows)


def format_rows(uv1, uv2, score, where: str = "matches") -> bytes:
    """The rows of a chunk of matches (see :meth:`MatchesWriter.append`), as
    the file holds them; ``where`` names the table in errors."""
    a, b, s = (np.asarray(x, dtype=np.float64) for x in (uv1, uv2, score))
    n = len(a) if a.ndim else 0
    for name, values, shape in (("uv1", a, (n, 2)), ("uv2", b, (n, 2)), ("score", s, (n,))):
        if values.shape != shape:
            raise InputError(f"{where}: {name}: expected shape {shape}, got {values.shape}")
    table = np.column_stack([a, b, s])
    return (_ROW * len(table) % tuple(table.ravel())).encode("ascii")


def write_matches(path, header: str, uv1, uv2, score) -> Path:
    """Write a match table (see :class:`MatchesWriter` for the arguments) as one chunk."""
    with MatchesWriter(path, header) as table:
        table.append(uv1, uv2, score)
    return table.path
