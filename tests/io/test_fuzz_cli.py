"""A sample of the fuzzed inputs through ``prago run``: exit code 3, one ``error:`` line, no output folder.

Box files come from ``fuzz_cases.py`` (the failures listed in the hardening issue, a 50 MB name, a few
seeded mutations); damaged images replace one of the example's (a truncated JPEG, a truncated or corrupt
PNG, a zero-byte file, ...); two cameras files are malformed. Bad box and cameras files fail before any
feature extraction; a damaged image fails when the features stage reads it. Nothing of a decoder's
(libjpeg, libpng) may reach the real stderr either: ``capfd`` sees what C code writes on file
descriptor 2, and one case runs ``python -m prago_cli`` in a subprocess to look at its whole stderr.
"""

from __future__ import annotations

import json
import random
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from fuzz_cases import EXAMPLE, box_cases, example_text, listed_box_cases
from prago_cli.cli import main
from prago_cli.errors import EXIT_INPUT, InputError
from prago_cli.io.boxes import BoxesConfig, load_boxes
from prago_cli.io.images import list_images

INTRINSICS = ["--camera-model", "PINHOLE", "--camera-params", "535.4,539.2,320.1,247.6"]
SEED = 99


def _run(images: Path, boxes: Path, out: Path, *extra: str):
    args = ["run", str(images), str(boxes), "-o", str(out), *INTRINSICS, *extra]
    return CliRunner().invoke(main, args, catch_exceptions=False)


def _assert_one_error_line(res, out: Path, capfd) -> str:
    assert res.exit_code == EXIT_INPUT, (res.exit_code, res.stderr[-2000:])
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, res.stderr[:2000]
    assert lines[0].startswith("error:")
    assert len(lines[0]) <= 420, lines[0][:500]
    assert not out.exists()
    c_level = capfd.readouterr().err  # written on file descriptor 2 by C code (CliRunner has sys.stderr)
    assert c_level == "", c_level[:500]
    return lines[0]


def _sampled_fuzz_cases(count: int) -> list[tuple[str, bytes]]:
    """``count`` seeded box-file mutations that the reader rejects, of different kinds."""
    images = list_images(EXAMPLE / "images")
    picked: list[tuple[str, bytes]] = []
    rng = random.Random(SEED)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "boxes.json"
        for case in box_cases(SEED, 60, 40, big=False):
            path.write_bytes(case.data)
            try:
                load_boxes(path, images, BoxesConfig())
            except InputError:
                if rng.random() < 0.3:
                    picked.append((case.label, case.data))
            if len(picked) == count:
                break
    return picked


BOX_CASES = {**{label: data for label, data in listed_box_cases().items()}, **dict(_sampled_fuzz_cases(4))}
BOX_CASES["invalid UTF-8"] = example_text().encode()[:500] + b"\xff\xfe" + example_text().encode()[500:]
BOX_CASES["truncated JSON"] = example_text().encode()[:3000]


@pytest.mark.parametrize("label", list(BOX_CASES))
def test_bad_box_file_exits_3_with_one_line(label: str, tmp_path: Path, capfd) -> None:
    boxes = tmp_path / "boxes.json"
    boxes.write_bytes(BOX_CASES[label])
    out = tmp_path / "out"
    line = _assert_one_error_line(_run(EXAMPLE / "images", boxes, out), out, capfd)
    assert str(boxes) in line


def test_a_50_mb_image_name_exits_3_with_a_short_line(tmp_path: Path, capfd) -> None:
    doc = json.loads(example_text())
    doc["images"]["n" * (50 << 20)] = [[1, 2, 30, 40]]
    doc["images"].pop(sorted(doc["images"])[0])
    doc["images"] = {k: v for k, v in doc["images"].items() if k.startswith("n")}  # names none of the images
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps(doc))
    out = tmp_path / "out"
    line = _assert_one_error_line(_run(EXAMPLE / "images", boxes, out), out, capfd)
    assert "(52,428,800 characters)" in line


# ------------------------------------------------------------------------------------------------ images


def _damage(kind: str, images: Path, boxes: Path) -> Path:
    """Damage the first example image in the way ``kind`` says; returns the damaged file."""
    doc = json.loads(boxes.read_text())
    first = sorted(doc["images"])[0]
    path = images / first
    data = path.read_bytes()
    if kind in ("truncated JPEG", "corrupt JPEG data"):
        ok, encoded = cv2.imencode(".jpg", cv2.imread(str(path)), [cv2.IMWRITE_JPEG_QUALITY, 95])
        assert ok
        jpeg = encoded.tobytes()
        if kind == "truncated JPEG":
            jpeg = jpeg[: len(jpeg) * 4 // 10]
        else:
            middle = (jpeg.index(b"\xff\xda") + len(jpeg)) // 2
            jpeg = jpeg[:middle] + b"\x13\x37\xc0\xde" + jpeg[middle + 4 :]
        path.unlink()
        path = path.with_suffix(".jpg")
        path.write_bytes(jpeg)
        doc["images"][path.name] = doc["images"].pop(first)
        boxes.write_text(json.dumps(doc))
    elif kind == "truncated PNG":
        path.write_bytes(data[: len(data) * 4 // 10])
    elif kind == "PNG without IEND":
        path.write_bytes(data[:-12])
    elif kind == "zero-byte PNG":
        path.write_bytes(b"")
    elif kind == "corrupt PNG":
        at = data.index(b"IDAT") + 5000
        path.write_bytes(data[:at] + bytes([data[at] ^ 0x55]) + data[at + 1 :])
    elif kind == "random bytes named .png":
        path.write_bytes(np.random.default_rng(5).integers(0, 256, 20000, dtype=np.uint8).tobytes())
    else:
        raise AssertionError(kind)
    return path


IMAGE_CASES = {
    "truncated JPEG": "truncated JPEG",
    "corrupt JPEG data": "corrupt image data (decoder: Corrupt JPEG data",
    "truncated PNG": "truncated PNG",
    "PNG without IEND": "truncated PNG",
    "zero-byte PNG": "image file is empty (0 bytes)",
    "corrupt PNG": "corrupt PNG (checksum error in its IDAT chunk",
    "random bytes named .png": "not a valid PNG/JPEG",
}


@pytest.fixture()
def example_copy(tmp_path: Path) -> Path:
    """The first three example images (the first one gets damaged) and the whole boxes file: the run fails on
    the damaged one before any feature extraction (fast)."""
    dst = tmp_path / "ex"
    (dst / "images").mkdir(parents=True)
    for path in sorted((EXAMPLE / "images").glob("*.png"))[:3]:
        shutil.copy(path, dst / "images" / path.name)
    shutil.copy(EXAMPLE / "boxes.json", dst / "boxes.json")
    return dst


@pytest.mark.parametrize("kind", list(IMAGE_CASES))
def test_damaged_image_exits_3_with_one_line(kind: str, example_copy: Path, tmp_path: Path, capfd) -> None:
    images, boxes = example_copy / "images", example_copy / "boxes.json"
    damaged = _damage(kind, images, boxes)
    out = tmp_path / "out"
    line = _assert_one_error_line(_run(images, boxes, out), out, capfd)
    assert damaged.name in line and IMAGE_CASES[kind] in line, line


def test_the_process_stderr_is_one_line_for_a_truncated_jpeg(example_copy: Path, tmp_path: Path) -> None:
    """The whole stderr of a real ``prago run``, C-level writes included: exactly the one error line."""
    images, boxes = example_copy / "images", example_copy / "boxes.json"
    damaged = _damage("truncated JPEG", images, boxes)
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "prago_cli", "run", str(images), str(boxes), "-o", str(out), *INTRINSICS],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == EXIT_INPUT, proc.stderr[-2000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and damaged.name in lines[0], proc.stderr[-2000:]
    assert not out.exists()


# ----------------------------------------------------------------------------------------------- cameras


@pytest.mark.parametrize(
    "text",
    [
        '{"*": {"model": "PINHOLE", "params": [535.4, 539.2, 320.1, 247.6]}, "*": {"model": "PINHOLE"}}',
        '{"*": {"model": "PINHOLE", "params": [%s, 539.2, 320.1, 247.6]}}' % ("9" * 400),
    ],
    ids=["duplicated key", "400-digit parameter"],
)
def test_bad_cameras_file_exits_3_with_one_line(text: str, tmp_path: Path, capfd) -> None:
    cameras = tmp_path / "cameras.json"
    cameras.write_text(text)
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["run", str(EXAMPLE / "images"), str(EXAMPLE / "boxes.json"), "-o", str(out),
                                    "--cameras-file", str(cameras)], catch_exceptions=False)
    line = _assert_one_error_line(res, out, capfd)
    assert str(cameras) in line
