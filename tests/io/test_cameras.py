"""Tests for prago_cli.io.cameras: sources and their priority, parameter validation, cameras files."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from prago_cli.errors import InputError
from prago_cli.io.cameras import CamerasConfig, parse_camera_params, resolve_cameras
from prago_cli.types import ImageInfo


def jpeg_with_35mm_focal(path: Path, width: int, height: int, focal_35mm: int) -> Path:
    """A JPEG whose EXIF holds only FocalLengthIn35mmFilm (little-endian TIFF)."""
    exif_ifd_offset = 8 + 2 + 12 + 4
    ifd0 = struct.pack("<H", 1) + struct.pack("<HHII", 0x8769, 4, 1, exif_ifd_offset) + struct.pack("<I", 0)
    exif_ifd = struct.pack("<H", 1) + struct.pack("<HHIHH", 0xA405, 3, 1, focal_35mm, 0) + struct.pack("<I", 0)
    payload = b"Exif\x00\x00" + b"II" + struct.pack("<HI", 42, 8) + ifd0 + exif_ifd
    ok, encoded = cv2.imencode(".jpg", np.zeros((height, width, 3), np.uint8))
    assert ok
    data = encoded.tobytes()
    path.write_bytes(data[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + data[2:])
    return path


def png(path: Path, width: int, height: int) -> Path:
    assert cv2.imwrite(str(path), np.zeros((height, width, 3), np.uint8))
    return path


def image_info(path: Path, width: int, height: int) -> ImageInfo:
    return ImageInfo(name=path.name, path=path, width=width, height=height)


@pytest.fixture
def four_images(tmp_path: Path) -> list[ImageInfo]:
    """a.png 200x100, b.png 200x100, c.jpg 300x150 with a 35 mm focal length of 24, d.png 80x60."""
    return [
        image_info(png(tmp_path / "a.png", 200, 100), 200, 100),
        image_info(png(tmp_path / "b.png", 200, 100), 200, 100),
        image_info(jpeg_with_35mm_focal(tmp_path / "c.jpg", 300, 150, 24), 300, 150),
        image_info(png(tmp_path / "d.png", 80, 60), 80, 60),
    ]


def write_json(path: Path, document: object) -> Path:
    path.write_text(json.dumps(document), encoding="utf-8")
    return path


def input_error(call, *mentions: str) -> str:
    with pytest.raises(InputError) as err:
        call()
    text = str(err.value)
    assert "\n" not in text
    for mention in mentions:
        assert mention in text
    return text


# ------------------------------------------------------------------------------------------------ sources


def test_default_and_exif(four_images: list[ImageInfo]) -> None:
    cameras, warnings = resolve_cameras(four_images, CamerasConfig())

    assert [c.source for c in cameras] == ["default", "default", "exif", "default"]
    assert all(c.model == "SIMPLE_RADIAL" for c in cameras)
    assert cameras[0].params == (1.2 * 200, 100.0, 50.0, 0.0)
    assert cameras[2].params == pytest.approx((24 / 36 * 300, 150.0, 75.0, 0.0))
    assert cameras[3].params == (1.2 * 80, 40.0, 30.0, 0.0)
    assert [(c.width, c.height) for c in cameras] == [(200, 100), (200, 100), (300, 150), (80, 60)]
    assert [c.known for c in cameras] == [False, False, True, False]
    assert warnings == [
        "no intrinsics for 3 images: using f = 1.2 x max(width, height); "
        "pass --camera-model/--camera-params for better results"
    ]


def test_default_focal_factor_and_model_are_configurable(four_images: list[ImageInfo]) -> None:
    cameras, warnings = resolve_cameras(four_images, CamerasConfig(default_focal_factor=0.8, default_model="PINHOLE"))

    assert cameras[0].model == "PINHOLE" and cameras[0].params == (160.0, 160.0, 100.0, 50.0)
    assert cameras[2].model == "PINHOLE" and cameras[2].params == pytest.approx((200.0, 200.0, 150.0, 75.0))
    assert "f = 0.8 x max(width, height)" in warnings[0]


def test_camera_model_without_params_shapes_exif_and_default(four_images: list[ImageInfo]) -> None:
    cameras, _ = resolve_cameras(four_images, CamerasConfig(camera_model="opencv"))

    assert all(c.model == "OPENCV" for c in cameras)
    assert cameras[3].params == (96.0, 96.0, 40.0, 30.0, 0.0, 0.0, 0.0, 0.0)
    assert [c.source for c in cameras] == ["default", "default", "exif", "default"]


def test_user_params_override_exif_and_default(four_images: list[ImageInfo]) -> None:
    cfg = CamerasConfig(camera_model="PINHOLE", camera_params=(150.0, 160.0, 100.0, 50.0))

    cameras, warnings = resolve_cameras(four_images, cfg)

    assert all(c.source == "user" and c.model == "PINHOLE" for c in cameras)
    assert all(c.params == (150.0, 160.0, 100.0, 50.0) for c in cameras)
    assert [(c.width, c.height) for c in cameras] == [(200, 100), (200, 100), (300, 150), (80, 60)]
    warning, outside = warnings
    assert "different sizes" in warning and "2 images are not 200x100" in warning
    assert "c.jpg (300x150)" in warning and "d.png (80x60)" in warning
    # (100, 50) is outside the 80 x 60 image, but by less than half its size: a warning, not an error
    assert "principal point lies outside the image for 1 images" in outside and "d.png" in outside


@pytest.mark.parametrize("params", [(150.0, 160.0, 50.0, 100.0 * 10), (150.0, 100.0, 500.0, 50.0), (150.0, 160.0, -150.0, 50.0)])
def test_a_principal_point_far_outside_the_image_is_an_input_error(four_images: list[ImageInfo], params) -> None:
    with pytest.raises(InputError) as err:
        resolve_cameras(four_images[:2], CamerasConfig(camera_model="PINHOLE", camera_params=params))
    message = str(err.value)
    assert "--camera-params" in message and "far outside its 200x100 image" in message and "fx, fy, cx, cy" in message
    assert "\n" not in message


def test_user_params_same_size_no_warning(four_images: list[ImageInfo]) -> None:
    cameras, warnings = resolve_cameras(four_images[:2], CamerasConfig(camera_params=(150.0, 100.0, 50.0)))

    assert [c.model for c in cameras] == ["SIMPLE_PINHOLE"] * 2
    assert warnings == []


@pytest.mark.parametrize(
    ("params", "model"),
    [((100.0, 50.0, 40.0), "SIMPLE_PINHOLE"), ((100.0, 90.0, 50.0, 40.0), "PINHOLE"),
     ((100.0, 90.0, 50.0, 40.0, 0.1, 0.0, 0.0, 0.0), "OPENCV")],
)
def test_model_inferred_from_param_count(four_images: list[ImageInfo], params: tuple[float, ...], model: str) -> None:
    cameras, _ = resolve_cameras(four_images[:1], CamerasConfig(camera_params=params))
    assert cameras[0].model == model and cameras[0].params == params


@pytest.mark.parametrize("count", [1, 2, 5, 12])
def test_model_cannot_be_inferred(four_images: list[ImageInfo], count: int) -> None:
    cfg = CamerasConfig(camera_params=tuple(100.0 for _ in range(count)))
    input_error(lambda: resolve_cameras(four_images, cfg), f"from {count} parameters", "--camera-model")


# ------------------------------------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    ("model", "params", "expected"),
    [
        ("PINHOLE", (100.0, 100.0, 50.0), "PINHOLE takes 4 parameters (fx, fy, cx, cy), got 3"),
        ("SIMPLE_PINHOLE", (1.0, 2.0, 3.0, 4.0), "SIMPLE_PINHOLE takes 3 parameters (f, cx, cy), got 4"),
        ("SIMPLE_RADIAL", (1.0, 2.0, 3.0), "SIMPLE_RADIAL takes 4 parameters (f, cx, cy, k), got 3"),
        ("RADIAL", (1.0, 2.0, 3.0, 4.0), "RADIAL takes 5 parameters (f, cx, cy, k1, k2), got 4"),
        ("OPENCV", (1.0,) * 4, "OPENCV takes 8 parameters (fx, fy, cx, cy, k1, k2, p1, p2), got 4"),
        ("OPENCV_FISHEYE", (1.0,) * 9, "OPENCV_FISHEYE takes 8 parameters (fx, fy, cx, cy, k1, k2, k3, k4), got 9"),
        ("FULL_OPENCV", (1.0,) * 8,
         "FULL_OPENCV takes 12 parameters (fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6), got 8"),
        ("PINHOLE", (100.0, 0.0, 50.0, 40.0), "focal length fy must be > 0, got 0"),
        ("SIMPLE_PINHOLE", (-5.0, 50.0, 40.0), "focal length f must be > 0, got -5"),
        ("SIMPLE_PINHOLE", (float("nan"), 50.0, 40.0), "must be finite"),
        ("FOV", (100.0, 50.0, 40.0, 0.1), "unknown camera model 'FOV'"),
    ],
)
def test_user_camera_validation(four_images: list[ImageInfo], model: str, params: tuple[float, ...],
                                expected: str) -> None:
    cfg = CamerasConfig(camera_model=model, camera_params=params)
    input_error(lambda: resolve_cameras(four_images, cfg), expected)


def test_full_opencv_and_fisheye_are_accepted(four_images: list[ImageInfo]) -> None:
    for model, count in (("FULL_OPENCV", 12), ("OPENCV_FISHEYE", 8), ("RADIAL", 5)):
        params = (100.0, 100.0, 50.0, 40.0) + (0.0,) * (count - 4)
        cameras, _ = resolve_cameras(four_images[:1], CamerasConfig(camera_model=model, camera_params=params))
        assert cameras[0].model == model and len(cameras[0].params) == count
        assert len(cameras[0].to_pycolmap().params) == count  # COLMAP agrees on the count


def test_bad_default_model_and_factor(four_images: list[ImageInfo]) -> None:
    input_error(lambda: resolve_cameras(four_images, CamerasConfig(default_model="NOPE")), "unknown camera model")
    input_error(lambda: resolve_cameras(four_images, CamerasConfig(default_focal_factor=0.0)), "must be > 0")


# ---------------------------------------------------------------------------------------------- parsing


@pytest.mark.parametrize(
    ("text", "expected"),
    [("1000,320,240", (1000.0, 320.0, 240.0)), ("1000 320 240", (1000.0, 320.0, 240.0)),
     (" 1e3, 320.5\t240, ", (1000.0, 320.5, 240.0)), ("-0.1", (-0.1,))],
)
def test_parse_camera_params(text: str, expected: tuple[float, ...]) -> None:
    assert parse_camera_params(text) == expected


@pytest.mark.parametrize(("text", "mention"), [("1000,abc,240", "'abc'"), ("", "empty"), (" , ", "empty"),
                                               ("1000,inf,3", "'inf'"), ("1000;320;240", "'1000;320;240'")])
def test_parse_camera_params_errors(text: str, mention: str) -> None:
    input_error(lambda: parse_camera_params(text), mention)


# ------------------------------------------------------------------------------------------- cameras JSON


def test_cameras_json_has_priority_then_user_params(tmp_path: Path, four_images: list[ImageInfo]) -> None:
    path = write_json(tmp_path / "cams.json", {"a.png": {"model": "SIMPLE_PINHOLE", "params": [90, 100, 50]},
                                               "c.jpg": {"model": "PINHOLE", "params": [1, 2, 150, 75],
                                                         "width": 300, "height": 150}})
    cfg = CamerasConfig(cameras_file=path, camera_params=(120.0, 100.0, 50.0))

    cameras, warnings = resolve_cameras(four_images, cfg)

    assert [c.source for c in cameras] == ["file", "user", "file", "user"]
    assert cameras[0].params == (90.0, 100.0, 50.0) and cameras[0].model == "SIMPLE_PINHOLE"
    assert cameras[2].params == (1.0, 2.0, 150.0, 75.0)  # the file beats the EXIF focal length
    assert cameras[1].params == cameras[3].params == (120.0, 100.0, 50.0)
    [uncovered] = [w for w in warnings if "not in the cameras file" in w]
    assert uncovered.startswith("2 images") and "'b.png'" in uncovered and "'d.png'" in uncovered


def test_cameras_json_falls_through_to_exif_and_default(tmp_path: Path, four_images: list[ImageInfo]) -> None:
    path = write_json(tmp_path / "cams.json", {"a.png": {"model": "SIMPLE_PINHOLE", "params": [90, 100, 50]}})

    cameras, warnings = resolve_cameras(four_images, CamerasConfig(cameras_file=path))

    assert [c.source for c in cameras] == ["file", "default", "exif", "default"]
    assert any("3 images are not in the cameras file" in w for w in warnings)
    assert any(w.startswith("no intrinsics for 2 images") for w in warnings)


def test_cameras_json_star_default(tmp_path: Path, four_images: list[ImageInfo]) -> None:
    path = write_json(tmp_path / "cams.json", {"*": {"model": "simple_radial", "params": [99, 1, 2, 0.01]},
                                               "d.png": {"model": "SIMPLE_PINHOLE", "params": [50, 40, 30]},
                                               "ghost.png": {"model": "SIMPLE_PINHOLE", "params": [50, 40, 30]}})

    cameras, warnings = resolve_cameras(four_images, CamerasConfig(cameras_file=path))

    assert [c.source for c in cameras] == ["file"] * 4
    assert [c.model for c in cameras] == ["SIMPLE_RADIAL"] * 3 + ["SIMPLE_PINHOLE"]
    assert cameras[2].params == (99.0, 1.0, 2.0, 0.01)
    assert warnings == ["1 names in the cameras file are not images in the folder (ignored): 'ghost.png'"]


def test_cameras_json_size_mismatch(tmp_path: Path, four_images: list[ImageInfo]) -> None:
    path = write_json(tmp_path / "cams.json", {"b.png": {"model": "SIMPLE_PINHOLE", "params": [90, 100, 50],
                                                         "width": 400, "height": 100}})
    cfg = CamerasConfig(cameras_file=path)
    input_error(lambda: resolve_cameras(four_images, cfg), str(path), "'b.png'", "400x100", "200x100")


@pytest.mark.parametrize(
    ("content", "mention"),
    [
        ('{"a.png": {"model": "PINHOLE", "params": [1, 2, 3]}}', "the camera of 'a.png': PINHOLE takes 4 parameters"),
        ('{"a.png": {"model": "BROWN", "params": [1, 2, 3]}}', "unknown camera model 'BROWN'"),
        ('{"a.png": {"params": [1, 2, 3]}}', "must be an object with a 'model'"),
        ('{"a.png": {"model": "PINHOLE", "params": [1, "2", 3, 4]}}', "'params' must be a list of numbers"),
        ('{"*": {"model": "SIMPLE_PINHOLE", "params": [0, 1, 2]}}', "default camera '*'"),
        ('{"a.png": {"model": "SIMPLE_PINHOLE", "params": [9, 1, 2], "width": 200}}', "both 'width' and 'height'"),
        ('{"a.png": {"model": "SIMPLE_PINHOLE", "params": [9, 1, 2], "width": 2.5, "height": 1}}',
         "positive integers"),
        ('["a.png"]', "must be an object"),
        ('{"a.png": {"model": "PINHOLE",\n "params": [1, 2, 3, 4],}}', "malformed JSON at line 2, column"),
    ],
)
def test_cameras_json_errors(tmp_path: Path, four_images: list[ImageInfo], content: str, mention: str) -> None:
    path = tmp_path / "cams.json"
    path.write_text(content)
    input_error(lambda: resolve_cameras(four_images, CamerasConfig(cameras_file=path)), str(path), mention)


def test_cameras_file_missing(tmp_path: Path, four_images: list[ImageInfo]) -> None:
    cfg = CamerasConfig(cameras_file=tmp_path / "nope.json")
    input_error(lambda: resolve_cameras(four_images, cfg), "nope.json", "does not exist")


# ------------------------------------------------------------------------------------------ COLMAP models


def write_colmap_model(folder: Path, cameras: dict[str, pycolmap.Camera], binary: bool) -> Path:
    """A COLMAP model with one image per name, each with its own camera."""
    reconstruction = pycolmap.Reconstruction()
    for image_id, (name, camera) in enumerate(cameras.items(), start=1):
        camera.camera_id = image_id
        reconstruction.add_camera_with_trivial_rig(camera)
        reconstruction.add_image_with_trivial_frame(
            pycolmap.Image(name=name, camera_id=image_id, image_id=image_id), pycolmap.Rigid3d())
    folder.mkdir(parents=True)
    if binary:
        reconstruction.write_binary(str(folder))
    else:
        reconstruction.write_text(str(folder))
    return folder


def colmap_camera(model: str, width: int, height: int, params: list[float]) -> pycolmap.Camera:
    return pycolmap.Camera(model=model, width=width, height=height, params=np.array(params, dtype=np.float64))


@pytest.mark.parametrize("binary", [True, False])
def test_colmap_model_folder(tmp_path: Path, four_images: list[ImageInfo], binary: bool) -> None:
    folder = write_colmap_model(tmp_path / "model", {
        "a.png": colmap_camera("OPENCV", 200, 100, [150, 151, 100, 50, 0.1, -0.01, 0, 0]),
        "d.png": colmap_camera("SIMPLE_RADIAL", 80, 60, [70, 40, 30, 0.02]),
        "other.png": colmap_camera("PINHOLE", 10, 10, [5, 5, 5, 5]),
    }, binary)

    cameras, warnings = resolve_cameras(four_images, CamerasConfig(cameras_file=folder))

    assert [c.source for c in cameras] == ["file", "default", "exif", "file"]
    assert cameras[0].model == "OPENCV" and cameras[0].params == pytest.approx((150, 151, 100, 50, 0.1, -0.01, 0, 0))
    assert cameras[3].model == "SIMPLE_RADIAL" and cameras[3].params == pytest.approx((70, 40, 30, 0.02))
    assert any("2 images are not in the cameras file" in w for w in warnings)


def test_colmap_text_model_without_points3d_and_cameras_txt_path(tmp_path: Path,
                                                                 four_images: list[ImageInfo]) -> None:
    folder = write_colmap_model(tmp_path / "model", {"b.png": colmap_camera("PINHOLE", 200, 100, [1, 2, 3, 4])},
                                binary=False)
    for extra in ("points3D.txt", "rigs.txt", "frames.txt"):
        (folder / extra).unlink()

    for cameras_file in (folder, folder / "cameras.txt"):
        cameras, _ = resolve_cameras(four_images, CamerasConfig(cameras_file=cameras_file))
        assert cameras[1].source == "file" and cameras[1].params == (1.0, 2.0, 3.0, 4.0)


def test_colmap_model_size_mismatch(tmp_path: Path, four_images: list[ImageInfo]) -> None:
    folder = write_colmap_model(tmp_path / "model", {"a.png": colmap_camera("PINHOLE", 100, 200, [1, 2, 3, 4])},
                                binary=True)
    cfg = CamerasConfig(cameras_file=folder)
    input_error(lambda: resolve_cameras(four_images, cfg), "'a.png'", "100x200", "200x100")


def test_colmap_model_unsupported_camera_model(tmp_path: Path, four_images: list[ImageInfo]) -> None:
    folder = write_colmap_model(tmp_path / "model", {"a.png": colmap_camera("FOV", 200, 100, [1, 2, 3, 4, 0.1])},
                                binary=True)
    cfg = CamerasConfig(cameras_file=folder)
    input_error(lambda: resolve_cameras(four_images, cfg), "'a.png'", "FOV", "does not support")


def test_colmap_folder_without_model(tmp_path: Path, four_images: list[ImageInfo]) -> None:
    (tmp_path / "empty").mkdir()
    cfg = CamerasConfig(cameras_file=tmp_path / "empty")
    input_error(lambda: resolve_cameras(four_images, cfg), "empty", "cameras.bin + images.bin")


def test_colmap_corrupt_model(tmp_path: Path, four_images: list[ImageInfo]) -> None:
    folder = write_colmap_model(tmp_path / "model", {"a.png": colmap_camera("PINHOLE", 200, 100, [1, 2, 3, 4])},
                                binary=False)
    (folder / "cameras.txt").write_text("1 NOT_A_MODEL 200 100 1 2 3 4\n")
    cfg = CamerasConfig(cameras_file=folder)
    input_error(lambda: resolve_cameras(four_images, cfg), str(folder), "cannot read COLMAP model")
