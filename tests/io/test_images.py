"""Tests for prago_cli.io.images: listing, header sizes, EXIF focal lengths and decoding."""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from prago_cli.errors import InputError
from prago_cli.io.images import list_images, read_exif_focal_px, read_image

SHORT, LONG, RATIONAL = 3, 4, 5


def _noise(height: int, width: int, channels: int = 3) -> np.ndarray:
    rng = np.random.default_rng(height * 1000 + width)
    shape = (height, width, channels) if channels > 1 else (height, width)
    return rng.integers(0, 256, size=shape, dtype=np.uint8)


def _ifd(entries: dict[int, tuple[int, object]], order: str, offset: int) -> tuple[bytes, bytes]:
    """An IFD at ``offset`` and the data area right after it (for values that do not fit inline)."""
    table_size = 2 + 12 * len(entries) + 4
    table, data = struct.pack(order + "H", len(entries)), b""
    for tag in sorted(entries):
        field_type, value = entries[tag]
        if field_type == RATIONAL:
            table += struct.pack(order + "HHII", tag, field_type, 1, offset + table_size + len(data))
            data += struct.pack(order + "II", *value)
        elif field_type == SHORT:
            table += struct.pack(order + "HHIHH", tag, field_type, 1, value, 0)
        else:
            table += struct.pack(order + "HHII", tag, field_type, 1, value)
    return table + struct.pack(order + "I", 0), data


def exif_app1(exif_tags: dict[int, tuple[int, object]], order: str = "<", orientation: int | None = None) -> bytes:
    """A minimal EXIF APP1 segment: TIFF header, IFD0 (ExifIFD pointer, Orientation) and the Exif IFD."""
    ifd0_entries: dict[int, tuple[int, object]] = {0x8769: (LONG, 0)}
    if orientation is not None:
        ifd0_entries[0x0112] = (SHORT, orientation)
    ifd0_size = 2 + 12 * len(ifd0_entries) + 4
    ifd0_entries[0x8769] = (LONG, 8 + ifd0_size)
    ifd0, _ = _ifd(ifd0_entries, order, 8)
    exif_ifd, exif_data = _ifd(exif_tags, order, 8 + ifd0_size)
    tiff = (b"II" if order == "<" else b"MM") + struct.pack(order + "HI", 42, 8) + ifd0 + exif_ifd + exif_data
    payload = b"Exif\x00\x00" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def write_jpeg(path: Path, height: int, width: int, app1: bytes = b"", **params: int) -> Path:
    """A JPEG from cv2.imencode with ``app1`` spliced in right after the SOI marker."""
    flags = [item for key_value in ((getattr(cv2, k), v) for k, v in params.items()) for item in key_value]
    ok, encoded = cv2.imencode(".jpg", _noise(height, width), flags)
    assert ok
    data = encoded.tobytes()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data[:2] + app1 + data[2:])
    return path


def write_png(path: Path, image: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image)
    return path


def assert_one_line_error(err: pytest.ExceptionInfo, *mentions: str) -> None:
    text = str(err.value)
    assert "\n" not in text
    for mention in mentions:
        assert mention in text


# ----------------------------------------------------------------------------------------------- listing


def test_list_images_recursive_sorted_with_header_sizes(tmp_path: Path) -> None:
    write_png(tmp_path / "b.png", _noise(23, 37))
    write_jpeg(tmp_path / "a" / "z.JPG", 41, 29)
    write_jpeg(tmp_path / "a" / "deep" / "y.Jpeg", 16, 64, IMWRITE_JPEG_PROGRESSIVE=1)
    write_png(tmp_path / "c.PNG", _noise(5, 7, 1))
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "a" / "photo.tif").write_bytes(b"II*\x00")

    images = list_images(tmp_path)

    assert [im.name for im in images] == ["a/deep/y.Jpeg", "a/z.JPG", "b.png", "c.PNG"]
    assert [(im.width, im.height) for im in images] == [(64, 16), (29, 41), (37, 23), (7, 5)]
    assert all(im.path.is_absolute() and im.path.is_file() for im in images)
    assert images[1].path == (tmp_path / "a" / "z.JPG").resolve()


def test_list_images_skips_hidden_files_and_folders(tmp_path: Path) -> None:
    write_png(tmp_path / "keep.png", _noise(4, 4))
    write_png(tmp_path / ".hidden.png", _noise(4, 4))
    write_png(tmp_path / ".cache" / "inside.png", _noise(4, 4))
    write_png(tmp_path / "sub" / ".git" / "x.png", _noise(4, 4))

    assert [im.name for im in list_images(tmp_path)] == ["keep.png"]


def test_list_images_reads_size_without_decoding(tmp_path: Path) -> None:
    path = write_jpeg(tmp_path / "cut.jpg", 48, 80)
    data = path.read_bytes()
    path.write_bytes(data[: data.index(b"\xff\xda") + 4])  # keep the header, drop the entropy-coded data

    [image] = list_images(tmp_path)

    assert (image.width, image.height) == (80, 48)


def test_list_images_falls_back_to_decoding_when_header_is_not_png_or_jpeg(tmp_path: Path) -> None:
    ok, bmp = cv2.imencode(".bmp", _noise(13, 21))
    assert ok
    (tmp_path / "actually_bmp.png").write_bytes(bmp.tobytes())

    [image] = list_images(tmp_path)

    assert (image.width, image.height) == (21, 13)


def test_list_images_missing_folder(tmp_path: Path) -> None:
    with pytest.raises(InputError) as err:
        list_images(tmp_path / "nope")
    assert_one_line_error(err, str(tmp_path / "nope"), "does not exist")


def test_list_images_not_a_directory(tmp_path: Path) -> None:
    path = write_png(tmp_path / "a.png", _noise(4, 4))
    with pytest.raises(InputError) as err:
        list_images(path)
    assert_one_line_error(err, str(path), "not a directory")


def test_list_images_no_images(tmp_path: Path) -> None:
    (tmp_path / "readme.txt").write_text("x")
    write_png(tmp_path / ".hidden.png", _noise(4, 4))
    with pytest.raises(InputError) as err:
        list_images(tmp_path)
    assert_one_line_error(err, str(tmp_path.resolve()), "no .jpg/.jpeg/.png images found (searched recursively)")


@pytest.mark.parametrize(
    ("content", "reason"),
    [
        (b"\x89PNG\r\n\x1a\n", "truncated PNG (the file ends after 8 bytes, before its IEND chunk)"),
        (b"\xff\xd8\xff\xe0\x00", "truncated JPEG (the file ends after 5 bytes, in its headers)"),
        (b"garbage, not an image", "not a valid PNG/JPEG (corrupt or truncated?)"),
    ],
)
def test_list_images_unreadable_image(tmp_path: Path, content: bytes, reason: str) -> None:
    write_png(tmp_path / "good.png", _noise(4, 4))
    (tmp_path / "bad.jpg").write_bytes(content)
    with pytest.raises(InputError) as err:
        list_images(tmp_path)
    assert_one_line_error(err, "bad.jpg", f"cannot read image: {reason}")


def test_list_images_zero_byte_file(tmp_path: Path) -> None:
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(InputError) as err:
        list_images(tmp_path)
    assert_one_line_error(err, "empty.png", "empty")


# ------------------------------------------------------------------------------------------------- EXIF


@pytest.mark.parametrize("order", ["<", ">"])
def test_exif_focal_35mm(tmp_path: Path, order: str) -> None:
    app1 = exif_app1({0xA405: (SHORT, 28), 0x920A: (RATIONAL, (50, 1))}, order=order)
    path = write_jpeg(tmp_path / "a.jpg", 30, 60, app1)

    assert read_exif_focal_px(path, 60, 30) == pytest.approx(28 / 36 * 60)


@pytest.mark.parametrize("order", ["<", ">"])
@pytest.mark.parametrize(
    ("unit", "resolution", "expected_px"),
    [(4, (200, 1), 4.5 * 200), (3, (2000, 1), 4.5 * 200), (2, (5080, 1), 4.5 * 200), (5, (1, 5), 4.5 * 200)],
)
def test_exif_focal_plane_resolution(tmp_path: Path, order: str, unit: int, resolution: tuple[int, int],
                                     expected_px: float) -> None:
    tags = {0x920A: (RATIONAL, (45, 10)), 0xA20E: (RATIONAL, resolution), 0xA210: (SHORT, unit)}
    path = write_jpeg(tmp_path / "a.jpg", 20, 40, exif_app1(tags, order=order))

    assert read_exif_focal_px(path, 40, 20) == pytest.approx(expected_px)


def test_exif_focal_plane_default_unit_is_inch(tmp_path: Path) -> None:
    tags = {0x920A: (RATIONAL, (10, 1)), 0xA20E: (RATIONAL, (254, 1))}
    path = write_jpeg(tmp_path / "a.jpg", 20, 40, exif_app1(tags))

    assert read_exif_focal_px(path, 40, 20) == pytest.approx(10 * 254 / 25.4)


def test_exif_focal_plane_rescaled_by_pixel_x_dimension(tmp_path: Path) -> None:
    tags = {0x920A: (RATIONAL, (4, 1)), 0xA20E: (RATIONAL, (100, 1)), 0xA210: (SHORT, 4), 0xA002: (LONG, 160)}
    path = write_jpeg(tmp_path / "a.jpg", 20, 40, exif_app1(tags, order=">"))

    assert read_exif_focal_px(path, 40, 20) == pytest.approx(4 * 100 * 40 / 160)


def test_exif_zero_35mm_falls_back_to_focal_plane(tmp_path: Path) -> None:
    tags = {0xA405: (SHORT, 0), 0x920A: (RATIONAL, (4, 1)), 0xA20E: (RATIONAL, (100, 1)), 0xA210: (SHORT, 4)}
    path = write_jpeg(tmp_path / "a.jpg", 20, 40, exif_app1(tags))

    assert read_exif_focal_px(path, 40, 20) == pytest.approx(400)


@pytest.mark.parametrize(
    "tags",
    [
        {},  # Exif IFD without focal tags
        {0x920A: (RATIONAL, (4, 1))},  # focal length alone is not enough
        {0x920A: (RATIONAL, (4, 0)), 0xA20E: (RATIONAL, (100, 1)), 0xA210: (SHORT, 4)},  # zero denominator
        {0x920A: (RATIONAL, (4, 1)), 0xA20E: (RATIONAL, (100, 1)), 0xA210: (SHORT, 9)},  # unknown unit
    ],
)
def test_exif_without_usable_tags_gives_none(tmp_path: Path, tags: dict) -> None:
    path = write_jpeg(tmp_path / "a.jpg", 20, 40, exif_app1(tags))

    assert read_exif_focal_px(path, 40, 20) is None


def test_exif_absent_or_png_gives_none(tmp_path: Path) -> None:
    jpeg = write_jpeg(tmp_path / "plain.jpg", 20, 40)
    png = write_png(tmp_path / "a.png", _noise(20, 40))

    assert read_exif_focal_px(jpeg, 40, 20) is None
    assert read_exif_focal_px(png, 40, 20) is None


def _corrupt_variants() -> list[bytes]:
    good = exif_app1({0xA405: (SHORT, 28)})
    payload = good[4:]
    tiff = payload[6:]
    variants = [
        tiff[:5],  # truncated TIFF header
        b"XX" + tiff[2:],  # unknown byte order
        tiff[:2] + b"\x2b\x00" + tiff[4:],  # wrong magic number
        tiff[:4] + struct.pack("<I", 10_000) + tiff[8:],  # IFD0 offset past the end
        tiff[:8] + struct.pack("<H", 500) + tiff[10:],  # IFD0 entry count past the end
        tiff[:18] + struct.pack("<I", 99_999) + tiff[22:],  # ExifIFD pointer past the end
    ]
    segments = []
    for variant in variants:
        body = b"Exif\x00\x00" + variant
        segments.append(b"\xff\xe1" + struct.pack(">H", len(body) + 2) + body)
    segments.append(b"\xff\xe1\x00\x01")  # segment length shorter than its own length field
    segments.append(b"\xff\xe1\xff\xf0" + b"Exif\x00\x00II")  # length runs past the end of the file
    return segments


@pytest.mark.parametrize("app1", _corrupt_variants())
def test_exif_malformed_gives_none(tmp_path: Path, app1: bytes) -> None:
    path = tmp_path / "a.jpg"
    path.write_bytes(b"\xff\xd8" + app1)

    assert read_exif_focal_px(path, 40, 20) is None


def test_exif_corrupt_variants_start_from_a_valid_block(tmp_path: Path) -> None:
    # The malformed cases above are only meaningful if the block they damage is read correctly.
    path = tmp_path / "a.jpg"
    path.write_bytes(b"\xff\xd8" + exif_app1({0xA405: (SHORT, 28)}))

    assert read_exif_focal_px(path, 40, 20) == pytest.approx(28 / 36 * 40)


# ---------------------------------------------------------------------------------------------- decoding


def test_read_image_rgb_order_and_gray(tmp_path: Path) -> None:
    bgr = np.zeros((6, 9, 3), np.uint8)
    bgr[..., 2] = 255  # red in OpenCV's BGR order
    path = write_png(tmp_path / "red.png", bgr)

    gray, rgb = read_image(path)

    assert gray.dtype == np.uint8 and gray.shape == (6, 9)
    assert rgb.dtype == np.uint8 and rgb.shape == (6, 9, 3)
    assert (rgb[..., 0] == 255).all() and (rgb[..., 1:] == 0).all()
    assert (gray == 76).all()  # 0.299 * 255


def test_read_image_16bit_png(tmp_path: Path) -> None:
    image = np.zeros((4, 5, 3), np.uint16)
    image[..., 0] = 65535
    image[..., 1] = 0x8000
    path = write_png(tmp_path / "deep.png", image)

    gray, rgb = read_image(path)

    assert rgb.dtype == np.uint8 and rgb.shape == (4, 5, 3)
    assert (rgb[..., 2] == 255).all()
    assert (rgb[..., 1] == 128).all()
    assert (rgb[..., 0] == 0).all()
    assert gray.shape == (4, 5)


def test_read_image_grayscale_and_alpha_png(tmp_path: Path) -> None:
    plain = np.full((3, 4), 200, np.uint8)
    gray_path = write_png(tmp_path / "gray.png", plain)
    rgba = np.zeros((3, 4, 4), np.uint8)
    rgba[..., 1] = 100
    rgba[..., 3] = 50
    alpha_path = write_png(tmp_path / "alpha.png", rgba)

    gray, rgb = read_image(gray_path)
    assert rgb.shape == (3, 4, 3) and (rgb == 200).all() and (gray == 200).all()

    _, rgb = read_image(alpha_path)
    assert rgb.shape == (3, 4, 3) and (rgb[..., 1] == 100).all()


def test_read_image_ignores_exif_orientation(tmp_path: Path) -> None:
    # Orientation 6 (rotate 90 degrees) must not swap width and height: sizes come from the header.
    path = write_jpeg(tmp_path / "rot.jpg", 16, 48, exif_app1({}, orientation=6))
    [info] = list_images(tmp_path)

    gray, rgb = read_image(path)

    assert gray.shape == (info.height, info.width) == (16, 48)
    assert rgb.shape == (16, 48, 3)


def test_read_image_undecodable(tmp_path: Path) -> None:
    path = tmp_path / "bad.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    with pytest.raises(InputError) as err:
        read_image(path)
    assert_one_line_error(err, str(path))
