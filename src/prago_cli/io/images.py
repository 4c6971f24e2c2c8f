"""Image discovery, header sizes, EXIF focal lengths and pixel loading.

* :func:`list_images` finds ``.jpg``/``.jpeg``/``.png`` files (any case) recursively, skipping hidden
  files and folders, and reads each size from the file header (PNG ``IHDR``, JPEG ``SOF`` marker) without
  decoding the pixels.
* :func:`read_exif_focal_px` turns the EXIF focal length of a JPEG into pixels.
* :func:`read_image` decodes an image as 8-bit gray and RGB.

Sizes are those of the *stored* pixel grid: EXIF orientation is ignored everywhere (as COLMAP does), so
the decoded pixels, the header size and the boxes all refer to the same grid.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

import numpy as np

from prago_cli.errors import InputError
from prago_cli.types import ImageInfo

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png")

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_SOI = b"\xff\xd8"
# Start-of-frame markers carry the frame size; 0xC4 (DHT), 0xC8 (JPG) and 0xCC (DAC) share the range.
_JPEG_SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
# Markers without a length field: TEM and the restart markers RST0..RST7.
_JPEG_STANDALONE_MARKERS = frozenset({0x01, *range(0xD0, 0xD8)})
_JPEG_SOS, _JPEG_EOI, _JPEG_APP1 = 0xDA, 0xD9, 0xE1

_EXIF_HEADER = b"Exif\x00\x00"
_TAG_EXIF_IFD = 0x8769
_TAG_FOCAL_LENGTH = 0x920A
_TAG_PIXEL_X_DIMENSION = 0xA002
_TAG_FOCAL_PLANE_X_RESOLUTION = 0xA20E
_TAG_FOCAL_PLANE_RESOLUTION_UNIT = 0xA210
_TAG_FOCAL_LENGTH_35MM = 0xA405
# FocalPlaneResolutionUnit -> millimetres per unit; EXIF's default unit is the inch (2).
_FOCAL_PLANE_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
_DEFAULT_FOCAL_PLANE_UNIT = 2
_FULL_FRAME_WIDTH_MM = 36.0
# TIFF field types this parser reads: type -> (struct code, byte size).
_TIFF_TYPES = {1: ("B", 1), 3: ("H", 2), 4: ("I", 4), 5: ("II", 8), 9: ("i", 4), 10: ("ii", 8)}


def list_images(root: Path) -> list[ImageInfo]:
    """All images under ``root`` (recursive, hidden entries skipped), sorted by name.

    Raises :class:`InputError` when the folder is missing, is not a folder, holds no image, or holds an
    empty or unreadable image file.
    """
    root = Path(root)
    if not root.exists():
        raise InputError("image folder does not exist", path=root)
    if not root.is_dir():
        raise InputError("not a directory (expected a folder of images)", path=root)
    root = root.resolve()
    images = []
    for path in _find_image_files(root):
        width, height = _image_size(path)
        images.append(ImageInfo(name=path.relative_to(root).as_posix(), path=path, width=width, height=height))
    if not images:
        raise InputError("no .jpg/.jpeg/.png images found (searched recursively)", path=root)
    return sorted(images, key=lambda info: info.name)


def read_exif_focal_px(path: Path, width: int, height: int) -> float | None:
    """Focal length in pixels from the EXIF block of a JPEG, or None (PNG, no EXIF, no usable tags).

    ``FocalLengthIn35mmFilm`` gives ``f35 / 36 mm * max(width, height)``; otherwise ``FocalLength`` is
    converted with ``FocalPlaneXResolution`` / ``FocalPlaneResolutionUnit`` and rescaled by
    ``width / PixelXDimension`` when the image was resized after capture. A malformed EXIF block
    yields None, never an exception.
    """
    try:
        with open(path, "rb") as f:
            tiff = _read_exif_tiff(f)
        if tiff is None:
            return None
        tags = _read_exif_tags(tiff)
    except (OSError, struct.error, ValueError):
        return None
    if tags is None:
        return None
    focal_px = _focal_px_from_tags(tags, width, height)
    return focal_px if focal_px is not None and np.isfinite(focal_px) and focal_px > 0 else None


def read_image(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Decode an image as ``(gray uint8 HxW, rgb uint8 HxWx3)``.

    ``cv2.IMREAD_COLOR`` converts 16-bit, grayscale and alpha images to 8-bit 3-channel; EXIF orientation
    is ignored so that the pixels match the header size of :func:`list_images`.
    """
    import cv2

    bgr = _decode_bgr(path)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    return gray, rgb


def _find_image_files(root: Path) -> Iterator[Path]:
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        for name in filenames:
            if not name.startswith(".") and name.lower().endswith(IMAGE_EXTENSIONS):
                yield Path(dirpath) / name


def _image_size(path: Path) -> tuple[int, int]:
    """``(width, height)`` from the header, else from decoding; InputError when neither works."""
    try:
        if path.stat().st_size == 0:
            raise InputError("image file is empty (0 bytes)", path=path)
        with open(path, "rb") as f:
            size = _header_size(f)
    except OSError as err:
        raise InputError(f"cannot read image: {err.strerror or err}", path=path) from err
    if size is not None:
        return size
    decoded = _decode_bgr(path)
    return int(decoded.shape[1]), int(decoded.shape[0])


def _decode_bgr(path: Path) -> np.ndarray:
    """8-bit 3-channel BGR pixels in stored orientation; InputError when OpenCV cannot decode them."""
    import cv2  # imported on first use: listing images with readable headers does not need it

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None:
        raise InputError("cannot read image: not a valid PNG/JPEG (corrupt or truncated?)", path=path)
    return bgr


def _header_size(f: BinaryIO) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG ``IHDR`` chunk or a JPEG ``SOF`` segment, None if not found."""
    head = f.read(len(_PNG_SIGNATURE))
    if head == _PNG_SIGNATURE:
        ihdr = f.read(16)  # chunk length, b"IHDR", width, height
        if len(ihdr) < 16 or ihdr[4:8] != b"IHDR":
            return None
        width, height = struct.unpack(">II", ihdr[8:16])
    elif head.startswith(_JPEG_SOI):
        f.seek(0)
        width = height = 0
        for marker, _ in _jpeg_segments(f):
            if marker in _JPEG_SOF_MARKERS:
                sof = f.read(5)  # precision, height, width
                if len(sof) == 5:
                    _, height, width = struct.unpack(">BHH", sof)
                break
    else:
        return None
    return (int(width), int(height)) if width > 0 and height > 0 else None


def _jpeg_segments(f: BinaryIO) -> Iterator[tuple[int, int]]:
    """Yield ``(marker, payload length)`` of the header segments, with ``f`` at the payload start.

    Stops at start-of-scan, end-of-image, or anything that is not a well-formed marker.
    """
    if f.read(2) != _JPEG_SOI:
        return
    while True:
        if f.read(1) != b"\xff":
            return
        byte = f.read(1)
        while byte == b"\xff":  # fill bytes
            byte = f.read(1)
        if not byte:
            return
        marker = byte[0]
        if marker in _JPEG_STANDALONE_MARKERS:
            continue
        if marker in (_JPEG_SOS, _JPEG_EOI):
            return
        raw_length = f.read(2)
        if len(raw_length) < 2:
            return
        length = struct.unpack(">H", raw_length)[0] - 2
        if length < 0:
            return
        start = f.tell()
        yield marker, length
        f.seek(start + length)


def _read_exif_tiff(f: BinaryIO) -> bytes | None:
    """The TIFF block of the first ``Exif`` APP1 segment of a JPEG, or None."""
    for marker, length in _jpeg_segments(f):
        if marker == _JPEG_APP1:
            payload = f.read(length)
            if payload.startswith(_EXIF_HEADER):
                return payload[len(_EXIF_HEADER):]
    return None


def _read_exif_tags(tiff: bytes) -> dict[int, float] | None:
    """The focal-related tags of the Exif IFD (first value of each), or None without an Exif IFD."""
    order = {b"II": "<", b"MM": ">"}.get(tiff[:2])
    if order is None or struct.unpack_from(order + "H", tiff, 2)[0] != 42:
        return None
    ifd0 = _read_ifd(tiff, order, struct.unpack_from(order + "I", tiff, 4)[0])
    exif_offset = ifd0.get(_TAG_EXIF_IFD)
    if exif_offset is None:
        return None
    return _read_ifd(tiff, order, int(exif_offset))


def _read_ifd(tiff: bytes, order: str, offset: int) -> dict[int, float]:
    """First value of each numeric entry of the IFD at ``offset``; struct.error when out of bounds."""
    (count,) = struct.unpack_from(order + "H", tiff, offset)
    values = {}
    for k in range(count):
        entry = offset + 2 + 12 * k
        tag, field_type, n = struct.unpack_from(order + "HHI", tiff, entry)
        if field_type not in _TIFF_TYPES or n == 0:
            continue
        code, size = _TIFF_TYPES[field_type]
        value_at = entry + 8 if size * n <= 4 else struct.unpack_from(order + "I", tiff, entry + 8)[0]
        parts = struct.unpack_from(order + code, tiff, value_at)
        if len(parts) == 2:  # RATIONAL / SRATIONAL
            if parts[1] == 0:
                continue
            values[tag] = parts[0] / parts[1]
        else:
            values[tag] = parts[0]
    return values


def _focal_px_from_tags(tags: dict[int, float], width: int, height: int) -> float | None:
    focal_35mm = tags.get(_TAG_FOCAL_LENGTH_35MM, 0)
    if focal_35mm > 0:
        return focal_35mm / _FULL_FRAME_WIDTH_MM * max(width, height)
    focal_mm = tags.get(_TAG_FOCAL_LENGTH)
    resolution = tags.get(_TAG_FOCAL_PLANE_X_RESOLUTION)
    unit_mm = _FOCAL_PLANE_UNIT_MM.get(int(tags.get(_TAG_FOCAL_PLANE_RESOLUTION_UNIT, _DEFAULT_FOCAL_PLANE_UNIT)))
    if focal_mm is None or resolution is None or unit_mm is None:
        return None
    focal_px = focal_mm * resolution / unit_mm
    pixel_x_dimension = tags.get(_TAG_PIXEL_X_DIMENSION, 0)
    if pixel_x_dimension > 0 and pixel_x_dimension != width:
        focal_px *= width / pixel_x_dimension
    return focal_px
