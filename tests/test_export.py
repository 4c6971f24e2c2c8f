"""``prago export``: every format round-trips against pycolmap; transforms.json loads in a nerfstudio-style
reader written here, with the axes checked on a camera whose pose is known."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from click.testing import CliRunner

from prago_cli.cli import main
from prago_cli.errors import EXIT_INPUT, EXIT_OUTPUT_EXISTS, InputError, OutputExistsError
from prago_cli.export import FORMATS, export_model, transforms_json, tum_timestamps
from prago_cli.geometry.rigid import Rigid3
from prago_cli.geometry.rotations import quat_to_matrix, random_rotation
from prago_cli.io.conventions import rigid_from_pycolmap, rigid_to_pycolmap, tum_to_cam_from_world
from synthetic import look_at

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "tum_fr3_office"
W, H = 640, 480
# camera 1 has a known pose: at KNOWN_CENTRE, looking at KNOWN_TARGET, world z up
KNOWN_CENTRE, KNOWN_TARGET = np.array([2.0, -1.0, 1.2]), np.array([0.0, 0.5, 0.3])
CAMERAS = [
    ("PINHOLE", [500.0, 510.0, 320.5, 239.25]),
    ("SIMPLE_RADIAL", [480.0, 321.0, 241.0, -0.05]),
    ("OPENCV", [505.0, 495.0, 318.0, 242.0, -0.1, 0.02, 0.001, -0.002]),
]


def _pose(k: int, rng) -> Rigid3:
    if k == 0:
        return look_at(KNOWN_CENTRE, KNOWN_TARGET)
    return Rigid3(random_rotation(rng), rng.normal(size=3))


def make_model(folder: Path, names: list[str], cameras=CAMERAS, seed: int = 0) -> dict[str, Rigid3]:
    """A binary COLMAP model with one camera per image (cycling through ``cameras``) and a 3D point."""
    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    poses = {}
    for k, name in enumerate(names):
        model, params = cameras[k % len(cameras)]
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model=model, width=W, height=H, params=np.array(params), camera_id=k + 1))
        pts = pycolmap.Point2DList([pycolmap.Point2D(np.array([100.0 + k, 200.0])), pycolmap.Point2D(np.array([300.0, 50.0 + k]))])
        image = pycolmap.Image(name=name, points2D=pts, camera_id=k + 1, image_id=k + 1)
        poses[name] = _pose(k, rng)
        rec.add_image_with_trivial_frame(image, rigid_to_pycolmap(poses[name]))
    rec.add_point3D(np.array([0.1, 0.2, 0.3]), pycolmap.Track([pycolmap.TrackElement(k + 1, 0) for k in range(len(names))]), np.array([10, 20, 30], np.uint8))
    folder.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(folder))
    return poses


@pytest.fixture()
def model(tmp_path) -> tuple[Path, dict[str, Rigid3]]:
    names = ["1341847981.726650.png", "1341847979.5.png", "sub/1341847990.810771.png"]
    folder = tmp_path / "sparse" / "0"
    return folder, make_model(folder, names)


def _assert_pose(a: Rigid3, b: Rigid3, atol=1e-9) -> None:
    np.testing.assert_allclose(a.R, b.R, atol=atol)
    np.testing.assert_allclose(a.t, b.t, atol=atol)


def _data_lines(text: str) -> list[str]:
    return [l for l in text.splitlines() if l.strip() and not l.startswith("#")]


# ------------------------------------------------------------------------------------------------ round trips


def test_colmap_txt_round_trip(model, tmp_path):
    folder, poses = model
    out = tmp_path / "txt"
    summary = export_model(folder.parent, "colmap-txt", out)  # a run output: sub-model 0
    assert summary["num_images"] == 3 and summary["model"] == str(folder)
    for f in ("cameras.txt", "images.txt", "points3D.txt"):
        head = (out / f).read_text().splitlines()[:2]
        assert "cam_from_world" in head[1] and "OpenCV" in head[1] and "QW QX QY QZ" in head[1]
    src, back = pycolmap.Reconstruction(str(folder)), pycolmap.Reconstruction(str(out))
    assert back.num_reg_images() == 3 and back.num_points3D() == 1
    for image in back.images.values():
        _assert_pose(rigid_from_pycolmap(image.cam_from_world()), poses[image.name], atol=1e-12)
        cam, cam0 = back.cameras[image.camera_id], src.cameras[image.camera_id]
        assert cam.model == cam0.model
        np.testing.assert_allclose(cam.params, cam0.params, atol=1e-12)
    np.testing.assert_allclose(next(iter(back.points3D.values())).xyz, [0.1, 0.2, 0.3])


def test_transforms_json_round_trip(model, tmp_path):
    folder, poses = model
    out = tmp_path / "transforms.json"
    export_model(folder, "transforms-json", out)
    data = json.loads(out.read_text())
    assert data["camera_model"] == "OPENCV" and "applied_transform" not in data
    assert "OpenGL" in data["prago"]["camera_axes"] and "camera-to-world" in data["prago"]["transform_matrix"]
    rec = pycolmap.Reconstruction(str(folder))
    by_name = {im.name: im for im in rec.images.values()}
    assert [f["file_path"] for f in data["frames"]] == [f"images/{n}" for n in sorted(poses)]
    for frame in data["frames"]:
        name = frame["file_path"][len("images/"):]
        c2w_gl = np.array(frame["transform_matrix"])
        # back to pycolmap's cam_from_world: undo the OpenGL flip, invert
        c2w_cv = c2w_gl.copy()
        c2w_cv[:3, 1:3] *= -1
        w2c = np.linalg.inv(c2w_cv)
        expected = np.asarray(by_name[name].cam_from_world().matrix())
        np.testing.assert_allclose(w2c[:3], expected, atol=1e-9)
        np.testing.assert_allclose(c2w_gl[3], [0, 0, 0, 1])
        # cameras differ: intrinsics per frame, COLMAP's values unchanged
        cam = rec.cameras[by_name[name].camera_id]
        assert frame["w"] == W and frame["h"] == H and frame["colmap_im_id"] == by_name[name].image_id
        if cam.model.name == "PINHOLE":
            assert [frame[k] for k in ("fl_x", "fl_y", "cx", "cy")] == list(cam.params)
            assert not any(k in frame for k in ("k1", "k2", "p1", "p2"))
        elif cam.model.name == "SIMPLE_RADIAL":
            f, cx, cy, k = cam.params
            assert (frame["fl_x"], frame["fl_y"], frame["cx"], frame["cy"], frame["k1"]) == (f, f, cx, cy, k)
            assert "k2" not in frame
        else:
            assert [frame[k] for k in ("fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2")] == list(cam.params)


def test_tum_round_trip(model, tmp_path):
    folder, poses = model
    out = tmp_path / "traj.txt"
    export_model(folder, "tum", out)
    text = out.read_text()
    assert "# timestamp tx ty tz qx qy qz qw" in text and "world_from_cam" in text
    rows = _data_lines(text)
    stamps = [r.split()[0] for r in rows]
    # the stems as written, sorted by time
    assert stamps == ["1341847979.5", "1341847981.726650", "1341847990.810771"]
    names = {_stem(n): n for n in poses}
    for row in rows:
        values = row.split()
        assert len(values) == 8
        pose = np.array([float(v) for v in values[1:]])
        _assert_pose(tum_to_cam_from_world(pose), poses[names[values[0]]], atol=1e-12)
        np.testing.assert_allclose(pose[:3], poses[names[values[0]]].centre(), atol=1e-12)  # tx ty tz: camera centre
        # qx qy qz qw in pycolmap's order is the world_from_cam rotation
        np.testing.assert_allclose(pycolmap.Rotation3d(pose[3:]).matrix(), poses[names[values[0]]].R.T, atol=1e-12)


def _stem(name: str) -> str:
    return Path(name).stem


def test_tum_timestamps_fall_back_to_indices():
    assert tum_timestamps(["b.png", "a.png"]) == (["0", "1"], tum_timestamps(["x.png"])[1])
    assert tum_timestamps(["0001.jpg", "0002.jpg"])[0] == ["0001", "0002"]
    assert tum_timestamps(["1.5.png", "1e3.png"])[0] == ["0", "1"]  # not all plain decimals
    assert tum_timestamps(["1.0.png", "1.png"])[0] == ["0", "1"]  # the same time twice


def test_csv_round_trip(model, tmp_path):
    folder, poses = model
    out = tmp_path / "poses.csv"
    export_model(folder, "csv", out)
    lines = out.read_text().splitlines()
    comments = [l for l in lines if l.startswith("#")]
    assert any("cam_from_world: world-to-camera" in c for c in comments) and any("world_from_cam" in c for c in comments)
    rows = list(csv.DictReader(l for l in lines if not l.startswith("#")))
    assert len(rows) == 3
    rec = pycolmap.Reconstruction(str(folder))
    for row in rows:
        image = rec.image(int(row["image_id"]))
        assert image.name == row["image_name"] and image.camera_id == int(row["camera_id"])
        for prefix, expected in (("cam_from_world", image.cam_from_world()), ("world_from_cam", image.cam_from_world().inverse())):
            q_wxyz = np.array([float(row[f"{prefix}_q{a}"]) for a in "wxyz"])
            t = np.array([float(row[f"{prefix}_t{a}"]) for a in "xyz"])
            np.testing.assert_allclose(quat_to_matrix(q_wxyz), expected.rotation.matrix(), atol=1e-12)
            np.testing.assert_allclose(t, expected.translation, atol=1e-12)
    # world_from_cam t is the camera centre
    for row in rows:
        np.testing.assert_allclose([float(row[f"world_from_cam_t{a}"]) for a in "xyz"], poses[row["image_name"]].centre(), atol=1e-12)


# ------------------------------------------------------------------------------------------------ nerfstudio-style reader


class NerfstudioStyleReader:
    """What a nerfstudio-like consumer does with transforms.json: intrinsics (top-level or per frame),
    camera-to-world OpenGL matrices, rays through pixel centres at +0.5 from the image corner."""

    def __init__(self, path: Path):
        self.meta = json.loads(Path(path).read_text())
        self.frames = self.meta["frames"]

    def intrinsics(self, k: int) -> tuple[float, float, float, float]:
        src = self.frames[k] if "fl_x" in self.frames[k] else self.meta
        return src["fl_x"], src["fl_y"], src["cx"], src["cy"]

    def c2w(self, k: int) -> np.ndarray:
        M = np.array(self.frames[k]["transform_matrix"], dtype=np.float64)
        assert M.shape == (4, 4)
        return M

    def project(self, k: int, X: np.ndarray) -> np.ndarray:
        """World point -> pixel with an OpenGL camera (x right, y up, looking down -z), no distortion."""
        fx, fy, cx, cy = self.intrinsics(k)
        p = np.linalg.inv(self.c2w(k)) @ np.append(X, 1.0)
        depth = -p[2]
        return np.array([fx * p[0] / depth + cx, fy * -p[1] / depth + cy])

    def ray(self, k: int, u_index: int, v_index: int) -> tuple[np.ndarray, np.ndarray]:
        """Origin and direction of the ray through the centre of pixel (u_index, v_index)."""
        fx, fy, cx, cy = self.intrinsics(k)
        d_cam = np.array([(u_index + 0.5 - cx) / fx, -(v_index + 0.5 - cy) / fy, -1.0])
        M = self.c2w(k)
        return M[:3, 3], M[:3, :3] @ d_cam


def test_nerfstudio_reader_sees_the_known_camera(tmp_path):
    folder = tmp_path / "m"
    make_model(folder, ["known.png", "other.png"], cameras=[CAMERAS[0]])
    out = tmp_path / "transforms.json"
    export_model(folder, "transforms-json", out, image_prefix="")
    reader = NerfstudioStyleReader(out)
    assert reader.meta["fl_x"] == 500.0 and reader.meta["w"] == W  # one shared camera: top-level intrinsics
    k = [f["file_path"] for f in reader.frames].index("known.png")
    M = reader.c2w(k)
    np.testing.assert_allclose(M[:3, 3], KNOWN_CENTRE, atol=1e-12)
    # the OpenGL camera looks down -z at the point the OpenCV camera sees on +z
    forward = (KNOWN_TARGET - KNOWN_CENTRE) / np.linalg.norm(KNOWN_TARGET - KNOWN_CENTRE)
    np.testing.assert_allclose(M[:3, :3] @ [0, 0, -1.0], forward, atol=1e-12)
    target_gl = np.linalg.inv(M) @ np.append(KNOWN_TARGET, 1.0)
    np.testing.assert_allclose(target_gl[:2], 0.0, atol=1e-12)
    assert target_gl[2] < 0
    cv_pose = look_at(KNOWN_CENTRE, KNOWN_TARGET)
    assert cv_pose.apply(KNOWN_TARGET)[2] > 0
    assert (M[:3, :3] @ [0, 1.0, 0])[2] > 0  # camera y is up: world z up
    # projecting a known point with fl_x, fl_y, cx, cy and the transform gives pycolmap's pixel
    cam = pycolmap.Reconstruction(str(folder)).cameras[1]
    for X in (np.array([0.3, 0.2, 0.5]), np.array([-0.2, 0.9, 0.1]), KNOWN_TARGET):
        expected = cam.img_from_cam(cv_pose.apply(X)[None])[0]
        np.testing.assert_allclose(reader.project(k, X), expected, atol=1e-9)
    # and a ray through a pixel centre passes through the point pycolmap projects there
    X = np.array([0.3, 0.2, 0.5])
    u, v = cam.img_from_cam(cv_pose.apply(X)[None])[0]
    o, d = reader.ray(k, int(np.floor(u)), int(np.floor(v)))
    depth = np.linalg.norm(X - o)
    miss = np.linalg.norm(np.cross(X - o, d / np.linalg.norm(d)))
    assert miss < depth * 1.0 / 500.0  # within a pixel's angle (the ray goes through the pixel's centre, not X's)
    # the principal point is on the optical axis
    o, d = reader.ray(k, 320, 239)  # pixel centre (320.5, 239.5) vs cx, cy = 320.5, 239.25
    np.testing.assert_allclose(np.cross(d / np.linalg.norm(d), forward), 0.0, atol=1e-3)


def test_example_transforms_json_loads_and_matches_gt(tmp_path):
    out = tmp_path / "transforms.json"
    res = CliRunner().invoke(main, ["export", str(EXAMPLE / "gt"), "--format", "transforms-json", "-o", str(out)])
    assert res.exit_code == 0, res.stderr
    reader = NerfstudioStyleReader(out)
    assert reader.intrinsics(0) == (535.4, 539.2, 320.1, 247.6)
    assert len(reader.frames) == 8
    gt = pycolmap.Reconstruction(str(EXAMPLE / "gt"))
    for k, frame in enumerate(reader.frames):
        image = next(im for im in gt.images.values() if f"images/{im.name}" == frame["file_path"])
        X = np.asarray(image.cam_from_world().inverse() * np.array([0.05, -0.03, 1.5]))  # a point 1.5 m ahead
        np.testing.assert_allclose(reader.project(k, X), gt.cameras[image.camera_id].img_from_cam(np.array([[0.05, -0.03, 1.5]]))[0], atol=1e-8)


# ------------------------------------------------------------------------------------------------ errors and CLI


def test_unrepresentable_cameras(tmp_path):
    folder = tmp_path / "full"
    make_model(folder, ["a.png"], cameras=[("FULL_OPENCV", [500, 500, 320, 240, 0.1, 0.01, 0, 0, 0.001, 0, 0.02, 0])])
    with pytest.raises(InputError, match="rational"):
        export_model(folder, "transforms-json", tmp_path / "t.json")
    folder = tmp_path / "fov"
    make_model(folder, ["a.png"], cameras=[("FOV", [500, 500, 320, 240, 0.9])])
    with pytest.raises(InputError, match="no transforms.json equivalent"):
        export_model(folder, "transforms-json", tmp_path / "t.json")
    assert not (tmp_path / "t.json").exists()
    # the other formats do not care about the camera model
    export_model(folder, "tum", tmp_path / "t.txt")
    folder = tmp_path / "fisheye"
    make_model(folder, ["a.png"], cameras=[("OPENCV_FISHEYE", [500, 501, 320, 240, 0.1, 0.01, 0.001, 0.0001])])
    data = transforms_json(pycolmap.Reconstruction(str(folder)))
    assert data["camera_model"] == "OPENCV_FISHEYE" and (data["k1"], data["k4"]) == (0.1, 0.0001) and "p1" not in data


def test_output_exists_and_bad_model(model, tmp_path):
    folder, _ = model
    out = tmp_path / "t.csv"
    out.write_text("keep")
    with pytest.raises(OutputExistsError):
        export_model(folder, "csv", out)
    assert out.read_text() == "keep"
    export_model(folder, "csv", out, overwrite=True)
    assert out.read_text().startswith("# prago")
    with pytest.raises(InputError, match="no sub-model 3"):
        export_model(folder.parent, "csv", tmp_path / "x.csv", model_index=3)


@pytest.mark.parametrize("fmt", FORMATS)
def test_cli_export_every_format(model, tmp_path, fmt):
    folder, _ = model
    out = tmp_path / "out"
    runner = CliRunner()
    res = runner.invoke(main, ["export", str(folder.parent), "--format", fmt, "-o", str(out), "--json"])
    assert res.exit_code == 0, res.stderr
    assert json.loads(res.stdout)["num_images"] == 3 and out.exists()
    again = runner.invoke(main, ["export", str(folder.parent), "--format", fmt, "-o", str(out)])
    assert again.exit_code == EXIT_OUTPUT_EXISTS
    lines = [l for l in again.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "--overwrite" in lines[0]
    assert runner.invoke(main, ["export", str(folder.parent), "--format", fmt, "-o", str(out), "--overwrite"]).exit_code == 0


def test_cli_export_errors(tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["export", str(tmp_path / "missing"), "--format", "tum", "-o", str(tmp_path / "t.txt")])
    assert res.exit_code == EXIT_INPUT and "model folder not found" in res.stderr
    res = runner.invoke(main, ["export", str(EXAMPLE / "gt"), "--format", "ply", "-o", str(tmp_path / "t")])
    assert res.exit_code == 2
