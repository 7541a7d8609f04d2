"""Gaussian pyramid levels of a large image, built strip by strip.

Owns :func:`pyr_down_strips` (``cv2.pyrDown`` of an image given as
consecutive strips of rows, yielded as strips, holding only one input strip
and the few rows its 5-tap kernel reaches) and :func:`pyramid_level` (level
``l`` of an :class:`~stereo.io.images.ImageSource` by ``l`` such stages
chained, no intermediate level held), so that the coarse levels the matcher
starts from can be made of an image that never fits in memory.

The levels are those of :func:`stereo.match.pyramid.build_pyramid`: each
output strip is ``cv2.pyrDown`` of an input block starting on an even row
and reaching two rows beyond every output row it keeps (or the image's
edge, where OpenCV's border applies as on the whole image), so the values
are the whole image's, not an approximation.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import cv2
import numpy as np

from stereo.errors import InputError
from stereo.io.images import IMAGE_TILE, ImageSource

# Rows of input either side of an output row's centre that pyrDown's 5 x 5 kernel reads.
_REACH = 2


def pyr_down_strips(strips: Iterable[np.ndarray], height: int) -> Iterator[np.ndarray]:
    """``cv2.pyrDown`` of an image of ``height`` rows given as consecutive
    strips (``(rows, W)`` arrays, any heights), as consecutive float32 strips
    of its ``(height + 1) // 2`` rows."""
    out_height = (height + 1) // 2
    buffer = None  # input rows from `start` on
    start = 0
    done = 0  # output rows yielded
    seen = 0
    for strip in strips:
        strip = np.asarray(strip, dtype=np.float32)
        if strip.ndim != 2 or (buffer is not None and strip.shape[1] != buffer.shape[1]):
            raise InputError(f"pyr_down_strips: expected 2-D strips of one width, got shape {strip.shape}")
        seen += strip.shape[0]
        if seen > height:
            raise InputError(f"pyr_down_strips: the strips hold more than the {height} rows announced")
        buffer = strip if buffer is None else np.concatenate([buffer, strip])
        end = start + buffer.shape[0]
        # Output row i reads input rows 2 i - 2 .. 2 i + 2: those before `end - 2` are complete.
        last = out_height if end == height else max(done, (end - _REACH - 1) // 2 + 1)
        if last > done:
            block = cv2.pyrDown(buffer)
            first = done - start // 2
            yield block[first: first + last - done]
            done = last
            keep = max(0, 2 * done - _REACH)  # even: the next block starts on an output row's centre
            buffer = buffer[keep - start:]
            start = keep
    if done != out_height:
        raise InputError(f"pyr_down_strips: the strips hold {seen} rows, not the {height} announced")


def pyramid_level(source: ImageSource, level: int, strip_rows: int = IMAGE_TILE) -> np.ndarray:
    """Level ``level`` (0: the image) of the Gaussian pyramid of ``source``'s
    grey values, ``(ceil(H / 2**level), ceil(W / 2**level))`` float32, read by
    strips of ``strip_rows`` rows and reduced through ``level`` chained
    :func:`pyr_down_strips`; equal to ``build_pyramid(image, level + 1)[level]``."""
    if not isinstance(level, int) or level < 0:
        raise InputError(f"pyramid_level: level: expected an integer >= 0, got {level!r}")
    strips: Iterable[np.ndarray] = source.strips(strip_rows)
    height = source.height
    for _ in range(level):
        strips = pyr_down_strips(strips, height)
        height = (height + 1) // 2
    return np.concatenate(list(strips))
