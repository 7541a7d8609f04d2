"""Reading and writing the input images (TIFF, PNG, JPEG) as grey values.

Owns :class:`Image` and the conversion of whatever a pair folder holds
(8- or 16-bit, grey or RGB(A), plain, tiled or LZW/Deflate-compressed TIFF,
PNG, JPEG) into one 2-D float32 array of grey values in storage units
(0-255 or 0-65535; 12-bit data in uint16 keeps its 0-4095 range). RGB becomes
grey by the ITU-R BT.601 luminance ``0.299 R + 0.587 G + 0.114 B`` (the
weights of OpenCV's ``cvtColor``); an alpha channel is ignored.

TIFFs are read with tifffile (codecs from imagecodecs), PNG and JPEG with
OpenCV's decoder. A JPEG's EXIF orientation tag is applied (OpenCV does it
for every flag but ``IMREAD_UNCHANGED``, so JPEGs are decoded with
``IMREAD_ANYDEPTH | IMREAD_ANYCOLOR``), so that pixel coordinates in tie
points and GCPs are those of the image as viewers display it, where a user
clicks them; PNG and TIFF keep their stored raster. An image's size is read
from its header (:func:`image_shape`, which reads the same EXIF tag, so that
the two agree) and checked against a limit before it is decoded, so a header
that claims a huge raster is refused without allocating it.

Large images (issue 18): :class:`ImageSource` reads a window of a tiled or
strip TIFF by decoding only the segments it touches (tifffile's segment
access), and :func:`write_image_strips` writes a tiled TIFF from strips of
rows, so that neither holds the image whole. ``stereo run`` still reads
whole images (:func:`read_image`).
"""

from __future__ import annotations

import io
import logging
import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import tifffile

from stereo.errors import InputError, InputFileError

TIFF_SUFFIXES = (".tif", ".tiff")
CV_SUFFIXES = (".png", ".jpg", ".jpeg")
IMAGE_SUFFIXES = TIFF_SUFFIXES + CV_SUFFIXES

LUMINANCE = np.array([0.299, 0.587, 0.114], dtype=np.float32)  # ITU-R BT.601, for R, G, B
_BITS = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}
_EXPECTED = "expected an 8- or 16-bit grey or RGB(A) TIFF, PNG or JPEG image"
# PNG and JPEG cannot be decoded by window: ImageSource decodes them whole,
# and refuses them above this many pixels (an RGB decode and its float32 grey
# copy of 50 MP are some 350 MB, a sixth of the 2 GB ceiling issue 18 aims at).
# Refused, not converted: a temporary TIFF beside the output would be a file
# the run did not ask for, and one conversion by the user serves every run.
CV_MAX_WINDOWED_PIXELS = 50_000_000
# Side of the tiles of the TIFFs written by strips (write_image_strips): what
# GDAL and tifffile read fastest by window, a strip of them fits in cache.
IMAGE_TILE = 512


@dataclass(frozen=True, eq=False)
class Image:
    """A grey image.

    Attributes
    ----------
    data : (H, W) float32 array
        Grey values in storage units.
    bits : int
        Storage depth, 8 or 16.
    path : Path or None
        The file it was read from.
    """

    data: np.ndarray
    bits: int
    path: Path | None = None

    @property
    def height(self) -> int:
        return int(self.data.shape[0])

    @property
    def width(self) -> int:
        return int(self.data.shape[1])

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``."""
        return (self.height, self.width)

    def contains(self, uv) -> np.ndarray:
        """``(N,)`` bool: which of the ``(N, 2)`` points ``uv`` lie on the
        image, ``-0.5 <= u <= W - 0.5`` and ``-0.5 <= v <= H - 0.5`` (the
        outer edges of the border pixels, pixel centres being integers)."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        return (
            (uv[:, 0] >= -0.5) & (uv[:, 0] <= self.width - 0.5)
            & (uv[:, 1] >= -0.5) & (uv[:, 1] <= self.height - 0.5)
        )

    def grey_at(self, uv) -> np.ndarray:
        """``(N,)`` float32 grey values of the pixels holding the ``(N, 2)``
        points ``uv`` (the nearest pixel centre); NaN for points that are
        NaN or off the image (:meth:`contains`)."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        on = np.all(np.isfinite(uv), axis=1) & self.contains(uv)
        out = np.full(len(uv), np.nan, dtype=np.float32)
        col = np.clip(np.rint(uv[on, 0]).astype(int), 0, self.width - 1)
        row = np.clip(np.rint(uv[on, 1]).astype(int), 0, self.height - 1)
        out[on] = self.data[row, col]
        return out


@dataclass(frozen=True, eq=False)
class ImageFile:
    """An image known by its file's header, its pixels left in the file to
    be read by window (:class:`ImageSource`): the images of a pair too large
    to hold (:mod:`stereo.match.tiled`). It has :class:`Image`'s shape and
    :meth:`Image.contains`, not its ``data``."""

    path: Path
    shape: tuple[int, int]
    bits: int

    @property
    def height(self) -> int:
        return int(self.shape[0])

    @property
    def width(self) -> int:
        return int(self.shape[1])

    contains = Image.contains


def open_image_file(path, max_pixels: int | None = None) -> ImageFile:
    """The :class:`ImageFile` of ``path``, its header checked as
    :class:`ImageSource` checks it (a layout read by window, 8 or 16 bits)."""
    with ImageSource(path, max_pixels) as source:
        return ImageFile(source.path, source.shape, source.bits)


def _grey(samples: np.ndarray) -> np.ndarray:
    """``(H, W)`` float32 from ``(H, W)`` grey or ``(H, W, 3)`` RGB samples."""
    if samples.ndim == 2:
        return samples.astype(np.float32)
    return samples.astype(np.float32) @ LUMINANCE


def _tiff_layout(page, path: Path):
    """The function taking a TIFF page's decoded samples (``(H, W)`` or
    ``(H, W, S)``, samples last) to grey ``(H, W)`` or RGB ``(H, W, 3)``;
    :class:`InputFileError` for a layout that has no grey value."""
    photometric = page.photometric
    extras = tuple(page.extrasamples)
    per_pixel = page.samplesperpixel
    colour = per_pixel - len(extras)
    # A grey image may carry one alpha sample; extra samples of another kind are the bands of a
    # multispectral image, which have no single grey value.
    grey_alpha = len(extras) == 0 or (
        len(extras) == 1 and extras[0] in (tifffile.EXTRASAMPLE.ASSOCALPHA, tifffile.EXTRASAMPLE.UNASSALPHA)
    )
    if photometric in (tifffile.PHOTOMETRIC.MINISBLACK, tifffile.PHOTOMETRIC.MINISWHITE) and colour == 1 \
            and grey_alpha:
        white = photometric == tifffile.PHOTOMETRIC.MINISWHITE

        def grey(samples: np.ndarray) -> np.ndarray:
            samples = samples[..., 0] if samples.ndim == 3 else samples
            if white and samples.dtype in _BITS:
                samples = np.iinfo(samples.dtype).max - samples
            return samples
        return grey
    if photometric in (tifffile.PHOTOMETRIC.RGB, tifffile.PHOTOMETRIC.YCBCR) and colour == 3:
        return lambda samples: samples[..., :3]
    name = getattr(photometric, "name", photometric)
    raise InputFileError(
        f"{path}: unsupported TIFF layout (photometric {name}, {per_pixel} samples per pixel); {_EXPECTED}"
    )


def _read_tiff(path: Path) -> np.ndarray:
    """Grey ``(H, W)`` or RGB ``(H, W, 3)`` samples of the first TIFF page."""
    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            samples = page.asarray()
            planar_separate = page.planarconfig == tifffile.PLANARCONFIG.SEPARATE
            layout = page
    except Exception as exc:  # tifffile and its codecs raise many types for a bad file
        reason = " ".join(str(exc).split())
        raise InputFileError(f"{path}: not a readable TIFF, truncated or corrupt ({reason}); {_EXPECTED}") from None
    if samples.ndim == 3 and planar_separate:
        samples = np.moveaxis(samples, 0, -1)
    return _tiff_layout(layout, path)(samples)


def _read_cv(path: Path) -> np.ndarray:
    """Grey ``(H, W)`` or RGB ``(H, W, 3)`` samples of a PNG or JPEG."""
    try:
        raw = np.frombuffer(path.read_bytes(), dtype=np.uint8)
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read ({exc.strerror or exc}); {_EXPECTED}") from None
    # For a JPEG (no alpha to lose) IMREAD_ANYCOLOR keeps grey or colour and, unlike IMREAD_UNCHANGED,
    # applies the EXIF orientation; a PNG is read as stored, alpha and all.
    flags = cv2.IMREAD_UNCHANGED if path.suffix.lower() == ".png" else cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR
    try:
        samples = cv2.imdecode(raw, flags) if raw.size else None
    except cv2.error:
        samples = None
    if samples is None:
        kind = path.suffix[1:].upper()
        raise InputFileError(f"{path}: not a readable {kind} image (truncated or corrupt); {_EXPECTED}")
    if samples.ndim == 3:
        channels = samples.shape[2]
        if channels not in (3, 4):
            raise InputFileError(f"{path}: {channels} channels; {_EXPECTED}")
        samples = samples[..., 2::-1]  # OpenCV's BGR(A) to RGB
    return samples


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (every coding process); C4, C8 and CC are other segments.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def _png_shape(head: bytes) -> tuple[int, int] | None:
    if head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR" or len(head) < 24:
        return None
    width, height = struct.unpack(">II", head[16:24])
    return height, width


# EXIF orientations whose display swaps rows and columns (5: transpose, 6: rotate 90 degrees clockwise,
# 7: transverse, 8: rotate 90 degrees anticlockwise); 1-4 keep the shape.
_TRANSPOSING = frozenset({5, 6, 7, 8})
_EXIF_HEADER = b"Exif\x00\x00"
_ORIENTATION_TAG = 274


def _exif_orientation(payload: bytes) -> int:
    """The orientation tag (1-8) of an APP1 segment's payload, 1 when it has none.

    The payload after ``Exif\\0\\0`` is a TIFF structure whose first IFD
    holds the tag; tifffile reads it (and logs that the IFD has no image
    data, which is expected here, so its logger is muted meanwhile).
    """
    if not payload.startswith(_EXIF_HEADER):
        return 1
    log = logging.getLogger("tifffile")
    muted, log.disabled = log.disabled, True
    try:
        with tifffile.TiffFile(io.BytesIO(payload[len(_EXIF_HEADER):])) as tif:
            tag = tif.pages.first.tags.get(_ORIENTATION_TAG)
            value = int(tag.value) if tag is not None else 1
    except Exception:  # a broken EXIF block: OpenCV ignores it too
        value = 1
    finally:
        log.disabled = muted
    return value


def _jpeg_shape(path: Path) -> tuple[int, int] | None:
    """``(height, width)`` as displayed: from the first start-of-frame segment
    (which comes before the first scan, so no entropy-coded data is crossed),
    swapped when an EXIF orientation before it transposes the image."""
    orientation = 1
    with open(path, "rb") as fh:
        if fh.read(2) != b"\xff\xd8":
            return None
        while True:
            if fh.read(1) != b"\xff":
                return None
            marker = fh.read(1)
            while marker == b"\xff":  # fill bytes
                marker = fh.read(1)
            if not marker or marker[0] == 0xD9:
                return None
            if marker[0] == 0x01 or 0xD0 <= marker[0] <= 0xD7:  # segments without a length
                continue
            length = fh.read(2)
            if len(length) < 2:
                return None
            if marker[0] in _JPEG_SOF:
                frame = fh.read(5)
                if len(frame) < 5:
                    return None
                height, width = struct.unpack(">HH", frame[1:5])
                return (width, height) if orientation in _TRANSPOSING else (height, width)
            size = struct.unpack(">H", length)[0] - 2
            if marker[0] == 0xE1 and orientation == 1:  # APP1, where EXIF lives
                orientation = _exif_orientation(fh.read(size))
            else:
                fh.seek(size, 1)


def image_shape(path) -> tuple[int, int]:
    """``(height, width)`` of an image file, from its header only (nothing is decoded).

    Raises :class:`InputFileError` naming the file when the header cannot be read.
    """
    path = Path(path)
    try:
        if path.suffix.lower() in TIFF_SUFFIXES:
            with tifffile.TiffFile(path) as tif:
                page = tif.pages[0]
                return int(page.imagelength), int(page.imagewidth)
        with open(path, "rb") as fh:
            head = fh.read(24)
        shape = _png_shape(head) if head.startswith(_PNG_SIGNATURE) else _jpeg_shape(path)
    except Exception as exc:  # tifffile raises many types for a bad header
        reason = " ".join(str(exc).split())
        raise InputFileError(f"{path}: cannot read the image header ({reason}); {_EXPECTED}") from None
    if shape is None:
        raise InputFileError(f"{path}: not a readable {path.suffix[1:].upper()} header; {_EXPECTED}")
    return shape


def check_image_size(path, max_pixels: int) -> tuple[int, int]:
    """``(height, width)`` of the image file ``path`` from its header, after
    checking it has at most ``max_pixels`` pixels (``io.max_pixels``)."""
    height, width = image_shape(path)
    if height * width > max_pixels:
        raise InputFileError(
            f"{path}: {width} x {height} pixels ({height * width / 1e6:.6g} MP), more than io.max_pixels "
            f"({max_pixels / 1e6:.6g} MP); use smaller images or raise io.max_pixels in the --config file"
        )
    return height, width


def read_image(path, max_pixels: int | None = None) -> Image:
    """Read an image file as an :class:`Image` of grey values.

    Raises :class:`InputFileError` naming the file for a missing, unreadable,
    truncated or corrupt file, an unknown extension, a layout other than
    grey or RGB(A), samples other than uint8/uint16, or an empty image.
    A constant image is accepted (texture is the matcher's to judge). With
    ``max_pixels``, an image of more pixels is refused from its header,
    before it is decoded (:func:`check_image_size`).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise InputFileError(f"{path}: unknown image type {path.suffix!r}; expected one of {', '.join(IMAGE_SUFFIXES)}")
    if not path.is_file():
        raise InputFileError(f"{path}: image file not found; {_EXPECTED}")
    if max_pixels is not None:
        check_image_size(path, max_pixels)
    samples = _read_tiff(path) if suffix in TIFF_SUFFIXES else _read_cv(path)
    if samples.dtype not in _BITS:
        raise InputFileError(f"{path}: {samples.dtype} samples; {_EXPECTED}")
    if samples.ndim not in (2, 3) or samples.shape[0] == 0 or samples.shape[1] == 0:
        raise InputFileError(f"{path}: empty or not 2-D (shape {samples.shape}); {_EXPECTED}")
    return Image(data=_grey(samples), bits=_BITS[samples.dtype], path=path)


def _quantise(array, bits: int) -> np.ndarray:
    if bits not in (8, 16):
        raise InputError(f"write_image: bits must be 8 or 16, got {bits!r}")
    arr = np.asarray(array, dtype=float)
    if not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] == 3)) or 0 in arr.shape:
        raise InputError(f"write_image: expected an (H, W) grey or (H, W, 3) RGB array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError("write_image: the array has NaN or infinite values")
    dtype = np.uint8 if bits == 8 else np.uint16
    return np.rint(np.clip(arr, 0, np.iinfo(dtype).max)).astype(dtype)


def write_image(path, array, bits: int = 8, *, compression: str | None = "deflate", jpeg_quality: int = 95) -> Path:
    """Write ``array`` (grey ``(H, W)`` or RGB ``(H, W, 3)``, in storage units)
    as an image whose type follows the extension.

    Values are clipped to ``[0, 2**bits - 1]`` and rounded. TIFF is written
    with tifffile (``compression`` "deflate", "lzw" or None), PNG and JPEG
    (8-bit only, ``jpeg_quality``) with OpenCV.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise InputError(f"{path}: unknown image type {path.suffix!r}; expected one of {', '.join(IMAGE_SUFFIXES)}")
    if compression not in ("deflate", "lzw", None):
        raise InputError(f"write_image: compression must be 'deflate', 'lzw' or None, got {compression!r}")
    samples = _quantise(array, bits)
    if suffix in TIFF_SUFFIXES:
        encoded = None
    elif suffix != ".png" and bits != 8:
        raise InputError(f"{path}: JPEG holds 8-bit samples only; write a .tif or .png for {bits} bits")
    else:
        bgr = samples if samples.ndim == 2 else samples[..., ::-1]
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if suffix != ".png" else []
        ok, encoded = cv2.imencode(suffix, np.ascontiguousarray(bgr), params)
        if not ok:
            raise InputError(f"{path}: OpenCV could not encode the image")
    try:
        if encoded is None:
            tifffile.imwrite(
                path, samples, photometric="minisblack" if samples.ndim == 2 else "rgb",
                compression={"deflate": "zlib", "lzw": "lzw", None: None}[compression],
                metadata=None, software="stereo",
            )
        else:
            path.write_bytes(encoded.tobytes())
    except OSError as exc:
        raise InputFileError(f"{path}: cannot write image ({exc.strerror or exc})") from None
    return path


def write_image_strips(path, strips, shape: tuple[int, int], bits: int = 8) -> Path:
    """Write a grey image given by strips of rows (an iterable of ``(rows,
    W)`` arrays in storage units, :data:`IMAGE_TILE` rows each but the last)
    as a tiled TIFF of :data:`IMAGE_TILE` tiles, Deflate with the horizontal
    predictor, never holding it whole: how ``stereo synth`` writes images of
    up to 16384 pixels a side, and what :class:`ImageSource` reads by window."""
    path = Path(path)
    dtype = {8: np.uint8, 16: np.uint16}.get(bits)
    if dtype is None:
        raise InputError(f"write_image_strips: bits must be 8 or 16, got {bits!r}")
    height, width = shape

    def tiles():
        for strip in strips:
            if strip.ndim != 2 or strip.shape[1] != width or strip.shape[0] > IMAGE_TILE:
                raise InputError(f"write_image_strips: expected strips of at most {IMAGE_TILE} rows of {width} "
                                 f"columns, got shape {strip.shape}")
            strip = strip.astype(dtype, copy=False)
            for c0 in range(0, width, IMAGE_TILE):
                yield np.ascontiguousarray(strip[:, c0: c0 + IMAGE_TILE])

    try:
        tifffile.imwrite(path, tiles(), shape=(height, width), dtype=dtype, photometric="minisblack",
                         compression="zlib", predictor=True, tile=(IMAGE_TILE, IMAGE_TILE), metadata=None,
                         software="stereo")
    except OSError as exc:
        raise InputFileError(f"{path}: cannot write image ({exc.strerror or exc})") from None
    return path


class ImageSource:
    """An image file read by window, never decoded whole when it is a tiled
    or strip TIFF.

    TIFF segments (tiles or strips) are read and decoded one by one through
    tifffile's segment access (``TiffPage.dataoffsets`` and
    ``TiffPage.decode``), only those a window touches; PNG and JPEG, which
    cannot be read by window, are decoded once whole, up to
    :data:`CV_MAX_WINDOWED_PIXELS`. :meth:`read` gives grey values in storage
    units as :func:`read_image` does (the same luminance for RGB).

    A segment that does not decode raises :class:`InputFileError` naming the
    file, the segment and the rows and columns it covers. Use as a context
    manager, or call :meth:`close`.

    Attributes
    ----------
    path : Path
    shape : (height, width)
    dtype : numpy dtype of the stored samples (uint8 or uint16)
    bits : 8 or 16
    """

    def __init__(self, path, max_pixels: int | None = None):
        path = Path(path)
        suffix = path.suffix.lower()
        if suffix not in IMAGE_SUFFIXES:
            raise InputFileError(f"{path}: unknown image type {path.suffix!r}; expected one of "
                                 f"{', '.join(IMAGE_SUFFIXES)}")
        if not path.is_file():
            raise InputFileError(f"{path}: image file not found; {_EXPECTED}")
        height, width = check_image_size(path, max_pixels) if max_pixels is not None else image_shape(path)
        self.path = path
        self.shape = (int(height), int(width))
        self._tif = None
        self._whole = None
        if suffix in TIFF_SUFFIXES:
            self._open_tiff()
        else:
            if height * width > CV_MAX_WINDOWED_PIXELS:
                raise InputFileError(
                    f"{path}: a {width} x {height} {suffix[1:].upper()} ({height * width / 1e6:.4g} MP) is decoded "
                    f"whole, over the {CV_MAX_WINDOWED_PIXELS / 1e6:g} MP read by window; convert it to a tiled TIFF "
                    "(e.g. gdal_translate -co TILED=YES, or tifffile.imwrite(..., tile=(512, 512)))")
            self._whole = _read_cv(path)
            self.dtype = self._whole.dtype
        if self.dtype not in _BITS:
            self.close()
            raise InputFileError(f"{path}: {self.dtype} samples; {_EXPECTED}")
        self.bits = _BITS[self.dtype]

    def _open_tiff(self) -> None:
        path = self.path
        try:
            self._tif = tifffile.TiffFile(path)
            page = self._tif.pages[0]
            self._page = page
            self.dtype = np.dtype(page.dtype)
            self._layout = _tiff_layout(page, path)
            self._separate = page.planarconfig == tifffile.PLANARCONFIG.SEPARATE and page.samplesperpixel > 1
            if page.is_tiled:
                self._segment = (int(page.tilelength), int(page.tilewidth))
            else:
                self._segment = (int(min(page.rowsperstrip or page.imagelength, page.imagelength)),
                                 int(page.imagewidth))
            self._across = -(-self.shape[1] // self._segment[1])
            self._down = -(-self.shape[0] // self._segment[0])
            planes = page.samplesperpixel if self._separate else 1
            if len(page.dataoffsets) != planes * self._across * self._down or page.imagedepth > 1:
                raise InputFileError(f"{path}: {len(page.dataoffsets)} segments, a layout not read by window; "
                                     f"{_EXPECTED}")
        except InputFileError:
            self.close()
            raise
        except Exception as exc:  # tifffile raises many types for a bad file
            self.close()
            reason = " ".join(str(exc).split())
            raise InputFileError(f"{path}: not a readable TIFF, truncated or corrupt ({reason}); "
                                 f"{_EXPECTED}") from None

    def close(self) -> None:
        if self._tif is not None:
            self._tif.close()
            self._tif = None

    def __enter__(self) -> ImageSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def height(self) -> int:
        return self.shape[0]

    @property
    def width(self) -> int:
        return self.shape[1]

    def _window(self, rows: slice, cols: slice) -> tuple[int, int, int, int]:
        r0, r1, step_r = rows.indices(self.shape[0])
        c0, c1, step_c = cols.indices(self.shape[1])
        if step_r != 1 or step_c != 1 or r1 <= r0 or c1 <= c0:
            raise InputError(f"{self.path}: read: expected a non-empty window of unit steps, got rows {rows} and "
                             f"columns {cols} of {self.shape[0]} x {self.shape[1]}")
        return r0, r1, c0, c1

    def read_samples(self, rows: slice, cols: slice) -> np.ndarray:
        """The stored samples of a window, ``(h, w)`` grey or ``(h, w, 3)`` RGB."""
        r0, r1, c0, c1 = self._window(rows, cols)
        if self._whole is not None:
            return self._whole[r0:r1, c0:c1]
        if self._tif is None:
            raise InputError(f"{self.path}: read after close")
        page = self._page
        sl, sw = self._segment
        planes = page.samplesperpixel if self._separate else 1
        samples = 1 if self._separate else page.samplesperpixel
        out = np.zeros((r1 - r0, c1 - c0, planes * samples), dtype=self.dtype)
        fh = self._tif.filehandle
        for plane in range(planes):
            for tr in range(r0 // sl, (r1 - 1) // sl + 1):
                for tc in range(c0 // sw, (c1 - 1) // sw + 1):
                    index = (plane * self._down + tr) * self._across + tc
                    segment = self._decode(fh, index, tr * sl, tc * sw)
                    a0, a1 = max(r0, tr * sl), min(r1, (tr + 1) * sl)
                    b0, b1 = max(c0, tc * sw), min(c1, (tc + 1) * sw)
                    block = segment[a0 - tr * sl: a1 - tr * sl, b0 - tc * sw: b1 - tc * sw]
                    out[a0 - r0: a1 - r0, b0 - c0: b1 - c0, plane * samples: (plane + 1) * samples] = block
        return self._layout(out if out.shape[2] > 1 else out[..., 0])

    def _decode(self, fh, index: int, top: int, left: int) -> np.ndarray:
        """Segment ``index`` as ``(rows, cols, samples)`` (zeros where the file has none)."""
        page = self._page
        sl, sw = self._segment
        offset, count = int(page.dataoffsets[index]), int(page.databytecounts[index])
        try:
            if offset == 0 or count == 0:
                data = None
            else:
                fh.seek(offset)
                data = fh.read(count)
                if len(data) != count:
                    raise ValueError(f"{count} bytes expected, the file ends after {len(data)}")
            segment, _, shape = page.decode(data, index, jpegtables=page.jpegtables)
            if segment is None:
                return np.zeros((sl, sw, shape[-1]), dtype=self.dtype)
            return np.asarray(segment).reshape(shape[1], shape[2], shape[3])
        except Exception as exc:  # the codecs raise many types for a corrupt segment
            reason = " ".join(str(exc).split())
            kind = "tile" if page.is_tiled else "strip"
            bottom, right = min(top + sl, self.shape[0]), min(left + sw, self.shape[1])
            raise InputFileError(f"{self.path}: {kind} {index} (rows {top}-{bottom - 1}, columns {left}-{right - 1}) "
                                 f"is corrupt ({reason}); {_EXPECTED}") from None

    def read(self, rows: slice, cols: slice = slice(None)) -> np.ndarray:
        """Grey values of the window ``rows`` x ``cols``, ``(h, w)`` float32 in storage units."""
        return _grey(self.read_samples(rows, cols))

    def strips(self, rows: int = IMAGE_TILE):
        """The whole image as consecutive strips of ``rows`` rows (the last fewer), float32 grey."""
        for r0 in range(0, self.shape[0], rows):
            yield self.read(slice(r0, min(self.shape[0], r0 + rows)))


def read_window(path, rows: slice, cols: slice) -> np.ndarray:
    """Grey values of one window of an image file (:class:`ImageSource`)."""
    with ImageSource(path) as source:
        return source.read(rows, cols)
