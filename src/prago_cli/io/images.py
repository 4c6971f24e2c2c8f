"""Image discovery, header sizes, EXIF focal lengths and pixel loading.

* :func:`list_images` finds ``.jpg``/``.jpeg``/``.png`` files (any case) recursively, skipping hidden
  files and folders, and reads each size from the file header (PNG ``IHDR``, JPEG ``SOF`` marker) without
  decoding the pixels.
* :func:`read_exif_focal_px` turns the EXIF focal length of a JPEG into pixels.
* :func:`read_image` decodes an image as 8-bit gray and RGB.

Sizes are those of the *stored* pixel grid: EXIF orientation is ignored everywhere (as COLMAP does), so
the decoded pixels, the header size and the boxes all refer to the same grid.

Damaged files are errors, one :class:`~prago_cli.errors.InputError` line naming the file, never grey rows
or a decoder's own line on the terminal. Before decoding, the file's structure is checked in Python (cheap:
no pixels): a PNG must reach its ``IEND`` chunk with intact checksums on its critical chunks, a JPEG must
hold an end-of-image marker (``FF D9``) after its start of scan, so truncated files fail with
"truncated ...". OpenCV then decodes the bytes with the C-level stderr (file descriptor 2) redirected
to a temporary file, under a lock (decoding is serialised; feature extraction decodes in threads, and
the redirection is process-wide): libjpeg's "Corrupt JPEG data" / "Premature end of JPEG file" and
libpng's errors become the InputError's reason, benign warnings (``libpng warning: iCCP ...``) are dropped,
and anything else another thread wrote meanwhile is passed on to the real stderr. A zero-byte file is an
error too.
"""

from __future__ import annotations

import os
import struct
import sys
import tempfile
import threading
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

import numpy as np

from prago_cli.errors import InputError
from prago_cli.io.untrusted import first_line, input_error, show_str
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

# Decoding: one at a time, because the C-level stderr is redirected around it (process-wide).
_DECODE_LOCK = threading.Lock()
_CAPTURE_LIMIT = 1 << 16  # bytes of decoder output kept
# Lines the decoders (OpenCV, libjpeg, libpng) write on stderr; they never reach the terminal.
_DECODER_PREFIXES = (
    "libpng ", "Corrupt JPEG data", "Premature end of JPEG file", "Invalid SOS parameters", "Warning: unknown JFIF",
    "Unknown Adobe color transform", "Inconsistent progression sequence", "Application transferred too",
    "Bogus ", "[ WARN:", "[ERROR:", "[ INFO:", "[DEBUG:", "JPEG datastream", "Not a JPEG file", "Unsupported marker",
)
# Of those, the ones that mean the pixels are damaged (anything else, e.g. an unknown JFIF revision, is benign).
_CORRUPTION_PREFIXES = ("libpng error", "Corrupt JPEG data", "Premature end of JPEG file", "Inconsistent progression")
_BENIGN_CORRUPTION = ("bad ICC marker",)  # metadata OpenCV does not use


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

    bgr = _decode_bgr(Path(path))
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
    """8-bit 3-channel BGR pixels in stored orientation.

    InputError (one line, naming the file) when the file is empty, unreadable, truncated (see
    :func:`_structure_problem`), or when the decoder fails or reports damaged data.
    """
    bgr, decoder_lines = _decode_quietly(check_image_file(path))
    damage = next((line for line in decoder_lines if _is_corruption(line)), None)
    if bgr is None:
        reason = damage or next(iter(decoder_lines), None)
        detail = f" (decoder: {_decoder_reason(reason)})" if reason else ""
        raise input_error(f"cannot read image: not a valid PNG/JPEG (corrupt or truncated?){detail}", path=path)
    if damage:
        raise input_error(f"cannot read image: corrupt image data (decoder: {_decoder_reason(damage)})", path=path)
    return bgr


def _decode_quietly(data: bytes) -> tuple[np.ndarray | None, list[str]]:
    """OpenCV's decoding of ``data`` (None if it fails) and the decoder lines it wrote on stderr."""
    import cv2  # imported on first use: listing images with readable headers does not need it

    buffer = np.frombuffer(data, dtype=np.uint8)
    with _DECODE_LOCK, _captured_stderr() as captured:
        try:
            bgr = cv2.imdecode(buffer, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        except cv2.error as err:  # e.g. an image larger than OpenCV's pixel limit
            bgr = None
            captured.append(_opencv_reason(str(err)))
    return bgr, _decoder_lines(captured)


def _opencv_reason(message: str) -> str:
    """The condition of an OpenCV assertion (``pixels <= CV_IO_MAX_IMAGE_PIXELS``), else its first line."""
    if "CV_IO_MAX_IMAGE_PIXELS" in message:
        return "OpenCV: the image has more pixels than OpenCV decodes (CV_IO_MAX_IMAGE_PIXELS)"
    line = next((line.strip() for line in message[:4096].splitlines() if line.strip()), "")
    condition = line.rsplit(" error: ", 1)[-1].split(") ", 1)[-1].split(" in function", 1)[0]
    return f"OpenCV: {first_line(condition)}"


@contextmanager
def _captured_stderr() -> Iterator[list[str]]:
    """Redirect file descriptor 2 into a temporary file for the block; the list receives what was written.

    Lines that are not a decoder's are written on to the real stderr afterwards. Without a usable file
    descriptor 2 (closed, no temporary file) nothing is redirected.
    """
    captured: list[str] = []
    try:
        sys.stderr.flush()
    except Exception:  # noqa: BLE001 - a replaced or closed sys.stderr: nothing of ours to flush
        pass
    try:
        saved = os.dup(2)
    except OSError:
        yield captured
        return
    try:
        sink = tempfile.TemporaryFile()
    except OSError:
        os.close(saved)
        yield captured
        return
    try:
        os.dup2(sink.fileno(), 2)
        try:
            yield captured
        finally:
            os.dup2(saved, 2)
        sink.seek(0)
        text = sink.read(_CAPTURE_LIMIT).decode("utf-8", "replace")
        others = [line for line in text.splitlines(keepends=True) if line.strip() and not _is_decoder_line(line)]
        captured[:0] = [line for line in text.splitlines() if line.strip() and _is_decoder_line(line)]
        if others:
            try:
                os.write(2, "".join(others).encode("utf-8", "replace"))
            except OSError:
                pass
    finally:
        sink.close()
        os.close(saved)


def _decoder_lines(captured: list[str]) -> list[str]:
    return [line.strip() for line in captured if line.strip()]


def _is_decoder_line(line: str) -> bool:
    return line.lstrip().startswith(_DECODER_PREFIXES)


def _is_corruption(line: str) -> bool:
    return line.startswith(_CORRUPTION_PREFIXES) and not any(benign in line for benign in _BENIGN_CORRUPTION)


def _decoder_reason(line: str) -> str:
    """A decoder line without its library prefix, bounded."""
    for prefix in ("libpng error: ", "libpng warning: ", "OpenCV: "):
        if line.startswith(prefix):
            line = line[len(prefix):]
    return first_line(line)[:120]


def check_image_file(path: Path) -> bytes:
    """The cheap checks of :func:`read_image` before decoding: the file reads, is not empty, and (PNG, JPEG) is
    not truncated; returns its bytes. ``prago run`` runs it on every image before feature extraction, so that a
    damaged file fails the run at once. Raises :class:`~prago_cli.errors.InputError` naming the file."""
    try:
        data = Path(path).read_bytes()
    except OSError as err:
        raise InputError(f"cannot read image: {err.strerror or err}", path=path) from None
    if not data:
        raise InputError("image file is empty (0 bytes)", path=path)
    problem = _structure_problem(data)
    if problem:
        raise input_error(f"cannot read image: {problem}", path=path)
    return data


def _structure_problem(data: bytes) -> str | None:
    """Why a PNG or JPEG is truncated or (PNG) fails a checksum, or None; other formats are left to OpenCV."""
    if data.startswith(_PNG_SIGNATURE):
        return _png_problem(data)
    if data.startswith(_JPEG_SOI):
        return _jpeg_problem(data)
    return None


def _png_problem(data: bytes) -> str | None:
    """Walk the chunks to ``IEND``: truncation, an invalid chunk type, or a critical chunk's CRC mismatch."""
    view = memoryview(data)
    offset, size = len(_PNG_SIGNATURE), len(data)
    while True:
        if offset + 12 > size:
            return f"truncated PNG (the file ends after {size:,} bytes, before its IEND chunk)"
        length, chunk_type = struct.unpack_from(">I4s", data, offset)
        if not chunk_type.isalpha():
            return f"corrupt PNG (invalid chunk type {show_str(chunk_type.decode('latin-1'))} at byte {offset:,})"
        end = offset + 12 + length
        if end > size:
            name = chunk_type.decode("ascii")
            return f"truncated PNG (the file ends after {size:,} bytes, inside its {name} chunk)"
        if chunk_type[0] & 0x20 == 0:  # critical chunk (IHDR, PLTE, IDAT, IEND): its CRC must match
            (crc,) = struct.unpack_from(">I", data, end - 4)
            if zlib.crc32(view[offset + 4 : end - 4]) != crc:
                return f"corrupt PNG (checksum error in its {chunk_type.decode('ascii')} chunk at byte {offset:,})"
        if chunk_type == b"IEND":
            return None
        offset = end


def _jpeg_problem(data: bytes) -> str | None:
    """Truncation: the header segments run past the end, or no end-of-image marker follows the start of scan.

    Other damage (a bad marker, corrupt entropy-coded data) is left to the decoder, which reports it.
    """
    size = len(data)
    truncated = f"truncated JPEG (the file ends after {size:,} bytes, "
    pos = len(_JPEG_SOI)
    while True:
        if pos >= size:
            return truncated + "in its headers)"
        if data[pos] != 0xFF:
            return None
        while pos < size and data[pos] == 0xFF:  # fill bytes
            pos += 1
        if pos >= size:
            return truncated + "in its headers)"
        marker = data[pos]
        pos += 1
        if marker in _JPEG_STANDALONE_MARKERS:
            continue
        if marker == _JPEG_EOI:
            return None  # no image data: the decoder says so
        if pos + 2 > size:
            return truncated + "in its headers)"
        length = struct.unpack_from(">H", data, pos)[0]
        if length < 2:
            return None
        if marker == _JPEG_SOS:
            break
        pos += length
        if pos > size:
            return truncated + "in its headers)"
    if data.find(b"\xff\xd9", pos) < 0:
        return truncated + "before its end-of-image marker)"
    return None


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
