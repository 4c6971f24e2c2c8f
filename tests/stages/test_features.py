"""Tests of prago_cli.stages.features: RootSIFT, matching semantics, keypoint geometry and pixel convention."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from prago_cli.stages.features import (
    SIFT_UPSCALE_OFFSET_PX,
    FeaturesConfig,
    MatchingConfig,
    _root_sift,
    extract_features,
    extract_one,
    match_all_pairs,
    match_descriptors,
)
from prago_cli.types import ImageInfo
from synthetic import random_unit


# ----------------------------------------------------------------------------------- helpers


def _write(tmp_path: Path, name: str, img: np.ndarray) -> ImageInfo:
    path = tmp_path / name
    assert cv2.imwrite(str(path), img)
    return ImageInfo(name=name, path=path, width=int(img.shape[1]), height=int(img.shape[0]))


def _textured(rng: np.random.Generator, h: int = 480, w: int = 640, n: int = 600) -> np.ndarray:
    """Random grey discs of many sizes, slightly blurred: plenty of SIFT blobs."""
    img = np.full((h, w), 128, np.uint8)
    for _ in range(n):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(img, centre, int(rng.integers(3, 25)), int(rng.integers(0, 256)), -1, lineType=cv2.LINE_AA)
    return cv2.GaussianBlur(img, (0, 0), 1.0)


def _blobs(rng: np.random.Generator, w: int, h: int, step: int = 50, sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian blobs centred at known sub-pixel positions, given in prago pixels (pixel centres at +0.5)."""
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    img = np.full((h, w), 30.0)
    pts = []
    for gx in np.arange(step, w - step / 2, step):
        for gy in np.arange(step, h - step / 2, step):
            X, Y = gx + rng.uniform(-3, 3), gy + rng.uniform(-3, 3)
            pts.append((X, Y))
            r = int(6 * sigma)
            sl = (slice(max(int(Y) - r, 0), int(Y) + r), slice(max(int(X) - r, 0), int(X) + r))
            img[sl] += 200.0 * np.exp(-((xx[sl] - X) ** 2 + (yy[sl] - Y) ** 2) / (2 * sigma**2))
    return np.clip(np.round(img), 0, 255).astype(np.uint8), np.array(pts)


def _offsets_to_blobs(kp: np.ndarray, pts: np.ndarray, radius: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(kp[:, None] - pts[None], axis=2)
    j = d.argmin(1)
    ok = d.min(1) < radius
    return kp[ok] - pts[j[ok]], pts[j[ok]]


def _apply_h(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    y = np.c_[xy, np.ones(len(xy))] @ H.T
    return y[:, :2] / y[:, 2:]


def _shift(s: float) -> np.ndarray:
    return np.array([[1.0, 0, s], [0, 1.0, s], [0, 0, 1.0]])


def _brute_force_matches(d1: np.ndarray, d2: np.ndarray, ratio: float, mutual: bool) -> np.ndarray:
    """Reference: explicit Euclidean distances, Lowe's ratio on the two nearest, optional mutual check."""
    if len(d1) < 2 or len(d2) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    D = np.sqrt(((d1[:, None, :].astype(np.float64) - d2[None, :, :].astype(np.float64)) ** 2).sum(-1))
    out = []
    for i in range(len(d1)):
        order = np.argsort(D[i], kind="stable")
        j, j2 = order[0], order[1]
        if not D[i, j] < ratio * D[i, j2]:
            continue
        if mutual and int(np.argmin(D[:, j])) != i:
            continue
        out.append((i, int(j)))
    return np.array(out, dtype=np.int64).reshape(-1, 2)


@pytest.fixture(scope="module")
def textured_pair(tmp_path_factory):
    """A textured image and its warp by a known homography (given in prago pixels)."""
    rng = np.random.default_rng(7)
    tmp = tmp_path_factory.mktemp("homography")
    img = _textured(rng)
    h, w = img.shape
    a, s = np.deg2rad(8.0), 0.9
    A = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    c = np.array([w / 2, h / 2])
    H = np.eye(3)
    H[:2, :2] = A
    H[:2, 2] = c - A @ c + [10.0, -5.0]
    H[2, :2] = [2e-5, -1e-5]
    # cv2.warpPerspective works in OpenCV pixels (centres at integers): conjugate by the 0.5 shift
    H_cv = _shift(-0.5) @ H @ _shift(0.5)
    img2 = cv2.warpPerspective(img, H_cv, (w, h), flags=cv2.INTER_LINEAR)
    i1, i2 = _write(tmp, "a.png", img), _write(tmp, "b.png", img2)
    cfg = FeaturesConfig()
    return img, H, extract_one(i1, cfg), extract_one(i2, cfg), tmp


# ----------------------------------------------------------------------------------- RootSIFT


def test_root_sift_unit_norm_and_definition(rng):
    sift = rng.integers(0, 256, size=(40, 128)).astype(np.float32)
    sift[0] = 0.0  # an all-zero descriptor must not produce NaNs
    out = _root_sift(sift.copy())
    assert out.dtype == np.float32
    assert np.all(np.isfinite(out)) and np.all(out >= 0)
    np.testing.assert_allclose(np.linalg.norm(out[1:], axis=1), 1.0, atol=1e-5)
    expected = np.sqrt(sift[1:] / sift[1:].sum(1, keepdims=True))
    np.testing.assert_allclose(out[1:], expected, atol=1e-6)


def test_extracted_descriptors_are_unit_root_sift(textured_pair):
    _, _, f1, _, _ = textured_pair
    assert len(f1) > 300
    assert f1.descriptors.shape == (len(f1), 128) and f1.descriptors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(f1.descriptors, axis=1), 1.0, atol=1e-4)
    assert np.all(f1.descriptors >= 0)
    assert f1.keypoints.dtype == np.float64 and f1.keypoints.shape == (len(f1), 2)
    assert f1.scales.shape == f1.orientations.shape == (len(f1),)
    assert f1.colors.shape == (len(f1), 3) and f1.colors.dtype == np.uint8
    assert np.all((f1.orientations >= 0) & (f1.orientations < 2 * np.pi + 1e-5))


# ----------------------------------------------------------------------------------- matching


@pytest.fixture(params=[None, 7], ids=["one-block", "blocks-of-7"])
def match_blocks(request, monkeypatch):
    """match_descriptors' block size: the default (one block at these sizes), and 7 rows, whose block edges
    split the descriptor groups of grouped matching."""
    import prago_cli.stages.features as features_module

    if request.param is not None:
        monkeypatch.setattr(features_module, "MATCH_BLOCK_ROWS", request.param)
    return request.param


@pytest.mark.parametrize("ratio", [0.6, 0.8, 0.95])
@pytest.mark.parametrize("mutual", [True, False])
def test_match_descriptors_equals_brute_force(rng, ratio, mutual, match_blocks):
    base = random_unit(rng, 60)
    sel = rng.permutation(60)[:40]
    noise = rng.uniform(0.02, 0.6, size=(40, 1))  # from clear matches to ambiguous ones
    d2 = np.vstack([base[sel] + noise * rng.normal(size=(40, 128)) / np.sqrt(128), random_unit(rng, 30)])
    d2 = (d2 / np.linalg.norm(d2, axis=1, keepdims=True)).astype(np.float32)
    d2 = d2[rng.permutation(len(d2))]
    cfg = MatchingConfig(ratio=ratio, mutual=mutual)
    got = match_descriptors(base, d2, cfg)
    ref = _brute_force_matches(base, d2, ratio, mutual)
    assert got.dtype == np.int64 and got.shape[1] == 2
    np.testing.assert_array_equal(got, ref)
    assert np.all(np.diff(got[:, 0]) > 0)  # sorted by the first column, one match per row
    assert 0 < len(got) < 60


def test_ratio_test_rejects_an_ambiguous_match(rng):
    d1 = random_unit(rng, 5)
    d2 = random_unit(rng, 6)
    d2[0] = d1[2]  # an exact, unambiguous match 2 -> 0
    twin = d1[3] + 0.05 * random_unit(rng, 1)[0]
    d2[1] = twin / np.linalg.norm(twin)
    twin = d1[3] + 0.05 * random_unit(rng, 1)[0]
    d2[2] = twin / np.linalg.norm(twin)  # row 3 has two near-equal neighbours: ratio ~ 1
    m = match_descriptors(d1, d2, MatchingConfig(ratio=0.8))
    assert [2, 0] in m.tolist()
    assert 3 not in m[:, 0]
    ref = _brute_force_matches(d1, d2, 0.8, True)
    np.testing.assert_array_equal(m, ref)
    # a ratio of (almost) 1 lets it through
    assert 3 in match_descriptors(d1, d2, MatchingConfig(ratio=0.9999))[:, 0]


def test_mutual_check_rejects_a_one_sided_match(rng):
    d2 = random_unit(rng, 6)
    d1 = random_unit(rng, 5)
    d1[0] = d2[4]  # exact
    near = d2[4] + 0.3 * random_unit(rng, 1)[0]
    d1[1] = near / np.linalg.norm(near)  # its nearest neighbour is d2[4], whose nearest is d1[0]
    D = np.linalg.norm(d1[1] - d2, axis=1)
    assert np.argmin(D) == 4 and np.sort(D)[0] < 0.8 * np.sort(D)[1]  # passes the ratio test
    m = match_descriptors(d1, d2, MatchingConfig(ratio=0.8, mutual=True))
    assert [0, 4] in m.tolist() and 1 not in m[:, 0]
    m = match_descriptors(d1, d2, MatchingConfig(ratio=0.8, mutual=False))
    assert [0, 4] in m.tolist() and [1, 4] in m.tolist()


def test_match_descriptors_needs_two_descriptors_each_side(rng):
    d = random_unit(rng, 5)
    for a, b in [(d[:1], d), (d, d[:1]), (d[:0], d)]:
        m = match_descriptors(a, b)
        assert m.shape == (0, 2) and m.dtype == np.int64


def test_match_all_pairs_keys_and_content(rng):
    from prago_cli.types import ImageFeatures

    feats = []
    base = random_unit(rng, 30)
    for _ in range(4):
        d = base + 0.05 * rng.normal(size=base.shape) / np.sqrt(128)
        d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
        perm = rng.permutation(30)
        feats.append(ImageFeatures(np.zeros((30, 2)), d[perm], np.ones(30, np.float32), np.zeros(30, np.float32), np.zeros((30, 3), np.uint8)))
    out = match_all_pairs(feats)
    assert sorted(out) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    for (i, j), m in out.items():
        np.testing.assert_array_equal(m, match_descriptors(feats[i].descriptors, feats[j].descriptors))
        assert len(m) == 30
    seen = []
    some = match_all_pairs(feats, pairs=[(2, 3), (0, 1)], progress=lambda s, k, n: seen.append((s, k, n)))
    assert sorted(some) == [(0, 1), (2, 3)]
    assert seen[-1] == ("matching", 2, 2)


# ----------------------------------------------------------------------------------- keypoint geometry


def test_homography_warp_keypoints_agree(textured_pair):
    _, H, f1, f2, _ = textured_pair
    m = match_descriptors(f1.descriptors, f2.descriptors)
    assert len(m) > 300
    err = np.linalg.norm(_apply_h(H, f1.keypoints[m[:, 0]]) - f2.keypoints[m[:, 1]], axis=1)
    assert np.mean(err < 1.5) > 0.9
    assert np.median(err) < 0.4


def test_integer_translation_keypoints_shift_exactly(textured_pair, tmp_path):
    img, _, f1, _, _ = textured_pair
    dx, dy = 17, 9
    f2 = extract_one(_write(tmp_path, "crop.png", img[dy:, dx:]), FeaturesConfig())
    m = match_descriptors(f1.descriptors, f2.descriptors)
    assert len(m) > 300
    off = f1.keypoints[m[:, 0]] - f2.keypoints[m[:, 1]] - [dx, dy]
    err = np.linalg.norm(off, axis=1)
    assert np.mean(err < 0.5) > 0.9
    np.testing.assert_allclose(np.median(off, axis=0), 0.0, atol=0.02)


def test_keypoints_are_opencv_keypoints_plus_half(textured_pair):
    """prago pixels = OpenCV SIFT positions + 0.5 (pixel origin) - 0.25 (SIFT's upscaling offset)."""
    img, _, f1, _, _ = textured_pair
    cfg = FeaturesConfig()
    sift = cv2.SIFT_create(nfeatures=cfg.num_features, contrastThreshold=cfg.contrast_threshold, edgeThreshold=cfg.edge_threshold)
    kps = sift.detect(img, None)
    xy = np.array([k.pt for k in kps], dtype=np.float64)
    assert len(xy) == len(f1)
    shift = 0.5 - SIFT_UPSCALE_OFFSET_PX
    np.testing.assert_allclose(np.sort(f1.keypoints[:, 0]), np.sort(xy[:, 0] + shift), atol=1e-4)
    np.testing.assert_allclose(np.sort(f1.keypoints[:, 1]), np.sort(xy[:, 1] + shift), atol=1e-4)


def test_downscaling_keeps_full_resolution_coordinates(textured_pair, tmp_path):
    """A 2x upsampled copy extracted with max_image_size = the original size gives 2x the keypoints."""
    img, _, f1, _, _ = textured_pair
    h, w = img.shape
    big = cv2.resize(img, (2 * w, 2 * h), interpolation=cv2.INTER_CUBIC)
    fb = extract_one(_write(tmp_path, "big.png", big), FeaturesConfig(max_image_size=w))
    assert fb.keypoints[:, 0].max() > w and fb.keypoints[:, 1].max() > h  # full-resolution coordinates
    assert np.all(fb.keypoints >= 0) and np.all(fb.keypoints <= [2 * w, 2 * h])
    m = match_descriptors(f1.descriptors, fb.descriptors)
    assert len(m) > 300
    off = 2.0 * f1.keypoints[m[:, 0]] - fb.keypoints[m[:, 1]]  # corner origin: x_big = 2 x_small exactly
    err = np.linalg.norm(off, axis=1)
    assert np.mean(err < 1.0) > 0.9
    np.testing.assert_allclose(np.median(off, axis=0), 0.0, atol=0.05)
    ratio = fb.scales[m[:, 1]] / f1.scales[m[:, 0]]
    assert np.median(ratio) == pytest.approx(2.0, rel=0.05)  # scales in original-image pixels


def test_blob_centres_within_a_third_of_a_pixel(tmp_path):
    rng = np.random.default_rng(3)
    img, pts = _blobs(rng, 320, 240)
    f = extract_one(_write(tmp_path, "blobs.png", img), FeaturesConfig())
    off, _ = _offsets_to_blobs(f.keypoints, pts)
    assert len(off) >= 0.8 * len(pts)
    assert np.all(np.abs(np.median(off, axis=0)) < 0.3)


def test_blob_centres_are_unbiased(tmp_path):
    rng = np.random.default_rng(3)
    img, pts = _blobs(rng, 320, 240)
    f = extract_one(_write(tmp_path, "blobs.png", img), FeaturesConfig())
    off, _ = _offsets_to_blobs(f.keypoints, pts)
    assert np.all(np.abs(np.median(off, axis=0)) < 0.1)


def test_downscaling_with_rounded_sides_has_no_drift(tmp_path):
    rng = np.random.default_rng(4)
    img, pts = _blobs(rng, 1000, 999, step=50, sigma=4.0)
    f = extract_one(_write(tmp_path, "odd.png", img), FeaturesConfig(max_image_size=500))
    off, p = _offsets_to_blobs(f.keypoints, pts)
    assert len(off) > 200
    drift_y = np.polyfit(p[:, 1], off[:, 1], 1)[0] * img.shape[0]  # offset change over the image height
    drift_x = np.polyfit(p[:, 0], off[:, 0], 1)[0] * img.shape[1]
    assert abs(drift_x) < 0.2
    assert abs(drift_y) < 0.2


def test_colors_are_rgb_at_the_keypoints(tmp_path):
    rng = np.random.default_rng(5)
    gray, _ = _blobs(rng, 320, 240, sigma=4.0)
    bgr = np.zeros((240, 320, 3), np.uint8)
    bgr[..., 2] = gray  # red blobs (OpenCV stores BGR)
    bgr[..., 0] = 255 - gray  # on a blue background
    f = extract_one(_write(tmp_path, "red.png", bgr), FeaturesConfig())
    assert len(f) > 20
    on_blob = f.scales < 20  # small keypoints sit on the blobs
    r, b = f.colors[on_blob, 0].astype(int), f.colors[on_blob, 2].astype(int)
    assert np.mean(r > b) > 0.9


def test_textureless_image_gives_empty_features(tmp_path):
    f = extract_one(_write(tmp_path, "flat.png", np.full((60, 80), 90, np.uint8)), FeaturesConfig())
    assert len(f) == 0
    assert f.keypoints.shape == (0, 2) and f.descriptors.shape == (0, 128)
    assert f.colors.shape == (0, 3)


def test_extract_features_in_image_order(textured_pair, tmp_path):
    img, _, f1, _, tmp = textured_pair
    small = _write(tmp_path, "small.png", img[:200, :300])
    infos = [ImageInfo("a.png", tmp / "a.png", img.shape[1], img.shape[0]), small]
    seen = []
    out = extract_features(infos, FeaturesConfig(num_threads=2), progress=lambda s, k, n: seen.append((s, k, n)))
    assert len(out) == 2
    np.testing.assert_array_equal(out[0].keypoints, f1.keypoints)
    assert out[1].keypoints[:, 0].max() <= 300 and out[1].keypoints[:, 1].max() <= 200
    assert seen == [("features", 1, 2), ("features", 2, 2)]


# ----------------------------------------------------------------------------------- affine-simulated SIFT


def test_affine_views_map_keypoints_back_exactly():
    """SIFT on every simulated view, keypoints mapped back through the view's matrix: blob centres without
    bias in any view (cv2.AffineFeature is off by 0.5 to 1.8 px here)."""
    from prago_cli.stages.features import _affine_views

    img, pts = _blobs(np.random.default_rng(3), 640, 480, step=24)
    sift = cv2.SIFT_create(contrastThreshold=0.01)
    views = list(_affine_views(img, 3))
    assert len(views) == 10  # tilt 1: one view; sqrt 2: rolls every 50.9 deg (4); 2: every 36 deg (5)
    for view, mask, A in views:
        kps, _ = sift.detectAndCompute(view, mask)
        xy_view = np.array([k.pt for k in kps]) - SIFT_UPSCALE_OFFSET_PX
        A_inv = np.linalg.inv(np.vstack([A, [0.0, 0.0, 1.0]]))[:2]
        off, _ = _offsets_to_blobs(xy_view @ A_inv[:, :2].T + A_inv[:, 2] + 0.5, pts)
        assert len(off) > 300
        assert np.all(np.abs(np.median(off, axis=0)) < 0.02)


def test_asift_keypoints_are_one_per_place_with_extra_descriptors(textured_pair):
    cfg = FeaturesConfig(method="asift")
    img = cv2.imread(str(textured_pair[4] / "a.png"), cv2.IMREAD_GRAYSCALE)
    f = extract_one(ImageInfo("a.png", textured_pair[4] / "a.png", img.shape[1], img.shape[0]), cfg)
    plain = extract_one(ImageInfo("a.png", textured_pair[4] / "a.png", img.shape[1], img.shape[0]), FeaturesConfig(method="sift"))
    assert len(f.extra_keypoint) > 0 and len(f) + len(f.extra_keypoint) <= cfg.num_features == 4000
    assert f.extra_descriptors.shape == (len(f.extra_keypoint), 128)
    np.testing.assert_allclose(np.linalg.norm(f.extra_descriptors, axis=1), 1.0, atol=1e-5)
    assert f.extra_keypoint.min() >= 0 and f.extra_keypoint.max() < len(f)
    # with nothing dropped by the cap, every plain keypoint is kept where it is (the most precise position)
    # and the simulated views add keypoints and descriptors
    every = extract_one(ImageInfo("a.png", textured_pair[4] / "a.png", img.shape[1], img.shape[0]),
                        FeaturesConfig(method="asift", max_num_features=10**6))
    d = np.linalg.norm(plain.keypoints[:, None] - every.keypoints[None], axis=2).min(axis=1)
    assert np.all(d < 1e-6)
    assert len(every) > 1.5 * len(plain) and len(every.extra_keypoint) > len(plain)


def test_merge_views_rule():
    """Later views' detections within the radius of a kept keypoint with a scale within 2x become its
    extra descriptors; farther or differently sized ones, and the plain view's own, stay keypoints."""
    from prago_cli.stages.features import _merge_views

    xy = np.array([[10.0, 10.0], [10.2, 10.0], [40.0, 5.0],    # view 0 (plain): two close ones both stay
                   [10.5, 10.3], [40.0, 5.9], [40.0, 5.5],     # view 1: merges into 0; merges into 2; scale 3x: new
                   [70.0, 70.0],                               # view 1: far from all: new
                   [70.3, 70.0], [12.0, 10.0]])                # view 2: merges into the view-1 keypoint; 1.8 px: new
    size = np.array([2.0, 2.0, 4.0, 2.5, 4.0, 12.0, 3.0, 3.0, 2.0])
    views = np.array([0, 0, 0, 1, 1, 1, 1, 2, 2])
    kept, extra, eowner = _merge_views(xy, size, views, 1.0)
    np.testing.assert_array_equal(kept, [0, 1, 2, 5, 6, 8])
    np.testing.assert_array_equal(extra, [3, 4, 7])
    # 3 -> keypoint 1 (the nearer of 0 and 1), 4 -> 2, 7 -> the keypoint made from detection 6 (index 4)
    np.testing.assert_array_equal(eowner, [1, 2, 4])


def test_grouped_matching_compares_keypoints_by_their_best_descriptors(rng, match_blocks):
    from prago_cli.stages.features import keypoint_groups
    from prago_cli.types import ImageFeatures

    def feats(n_kp, n_extra):
        d = random_unit(rng, n_kp + n_extra)
        owner = rng.integers(0, n_kp, n_extra)
        z = np.zeros(n_kp, np.float32)
        return ImageFeatures(np.zeros((n_kp, 2)), d[:n_kp], z, z, np.zeros((n_kp, 3), np.uint8), d[n_kp:], owner)

    f1, f2 = feats(40, 30), feats(50, 45)
    # make 15 distinct pairs of keypoints match through an extra descriptor of f2 (and of f1 for even k)
    f1.extra_keypoint[0:15:2] = 20 + np.arange(0, 15, 2)  # owners apart from keypoints 1, 3, ..., 13
    f2.extra_keypoint[:15] = rng.permutation(50)[:15]
    for k in range(15):
        src = f1.descriptors[k] if k % 2 else f1.extra_descriptors[k]
        near = src + 0.02 * rng.normal(size=128)  # near copies (no exact ties)
        f2.extra_descriptors[k] = near / np.linalg.norm(near)
    (d1, s1), (d2, s2) = keypoint_groups(f1), keypoint_groups(f2)
    got = match_descriptors(d1, d2, MatchingConfig(ratio=0.8), s1, s2)
    # reference: keypoint similarity = max over all descriptor pairs, then the plain rule on it
    def all_desc(f):
        return [np.vstack([f.descriptors[k:k + 1], f.extra_descriptors[f.extra_keypoint == k]]) for k in range(len(f))]
    a1, a2 = all_desc(f1), all_desc(f2)
    sim = np.array([[float((x @ y.T).max()) for y in a2] for x in a1])
    best = sim.argmax(1)
    srt = np.sort(sim, axis=1)
    dist = lambda c: np.sqrt(np.maximum(2 - 2 * c, 0))  # noqa: E731
    keep = (dist(srt[:, -1]) < 0.8 * dist(srt[:, -2])) & (sim[np.arange(len(sim)), best] >= sim.max(0)[best])
    np.testing.assert_array_equal(got, np.stack([np.flatnonzero(keep), best[keep]], axis=1))
    planted = {(int(f1.extra_keypoint[k]) if k % 2 == 0 else k, int(f2.extra_keypoint[k])) for k in range(15)}
    assert len(planted & {tuple(m) for m in got.tolist()}) >= 12  # found through extra descriptors


def test_asift_matches_a_strongly_foreshortened_view(tmp_path):
    """A view tilted by 3x along a diagonal (about 70 degrees off the surface normal): affine
    simulation finds correct matches where plain SIFT finds few."""
    rng = np.random.default_rng(11)
    img = _textured(rng, 480, 640, 900)
    h, w = img.shape
    c, s = np.cos(np.deg2rad(30)), np.sin(np.deg2rad(30))
    R = np.array([[c, -s], [s, c]])
    A = R @ np.diag([1.0 / 3.0, 1.0]) @ R.T
    H = np.eye(3)
    H[:2, :2] = A
    H[:2, 2] = np.array([w / 2, h / 2]) - A @ np.array([w / 2, h / 2])
    img2 = cv2.warpPerspective(img, _shift(-0.5) @ H @ _shift(0.5), (w, h), flags=cv2.INTER_AREA)
    i1, i2 = _write(tmp_path, "a.png", img), _write(tmp_path, "b.png", img2)
    correct = {}
    for method in ("sift", "asift"):
        cfg = FeaturesConfig(method=method)
        fs = [extract_one(i1, cfg), extract_one(i2, cfg)]
        m = match_all_pairs(fs)[(0, 1)]
        err = np.linalg.norm(_apply_h(H, fs[0].keypoints[m[:, 0]]) - fs[1].keypoints[m[:, 1]], axis=1)
        correct[method] = int(np.sum(err < 2.0))
    assert correct["asift"] > 3 * max(correct["sift"], 10), correct


def _feats(xy, scales, desc=None):
    from prago_cli.types import ImageFeatures

    xy = np.asarray(xy, float)
    n = len(xy)
    d = np.eye(128, dtype=np.float32)[np.arange(n) % 128] if desc is None else desc
    return ImageFeatures(xy, d, np.asarray(scales, np.float32), np.zeros(n, np.float32), np.full((n, 3), 7, np.uint8))


def test_merge_affine_keeps_sift_keypoints_first_and_maps_every_affine_keypoint():
    """SIFT keypoints keep their indices and positions; an affine keypoint within the radius and with a
    scale within 2x is that keypoint, any other is appended."""
    from prago_cli.stages.features import merge_affine

    plain = _feats([[10.0, 10.0], [50.0, 50.0], [90.0, 20.0]], [2.0, 2.0, 2.0])
    affine = _feats([[10.4, 10.3], [50.0, 50.5], [90.0, 20.2], [200.0, 100.0], [90.5, 20.0]], [3.0, 5.0, 1.5, 2.0, 2.0])
    up = merge_affine(plain, affine, radius_px=1.0)
    # 0 -> 0; 1: scale 2.5x -> new; 2 -> 2; 3: far -> new; 4 -> 2 (two affine detections of one place)
    np.testing.assert_array_equal(up.to_union, [0, 3, 2, 4, 2])
    np.testing.assert_array_equal(up.union.keypoints[:3], plain.keypoints)
    np.testing.assert_array_equal(up.union.keypoints[3:], affine.keypoints[[1, 3]])
    np.testing.assert_array_equal(up.union.descriptors[3:], affine.descriptors[[1, 3]])
    assert len(up.union.scales) == len(up.union.colors) == len(up.union.orientations) == 5
    assert up.affine is affine


def test_match_upgraded_pairs_maps_to_union_indices_and_keeps_keypoints_unique():
    from prago_cli.stages.features import AffineUpgrade, match_upgraded_pairs

    rng = np.random.default_rng(3)
    d = random_unit(rng, 6)
    a = _feats(np.zeros((6, 2)), np.ones(6), d)
    b = _feats(np.zeros((6, 2)), np.ones(6), d[[3, 0, 1, 2, 5, 4]])  # b's k is a's perm[k]
    # in image 0 affine keypoints 4 and 5 are one union keypoint (7); image 1's map is a shift by 10
    ups = {0: AffineUpgrade(a, a, np.array([2, 0, 1, 3, 7, 7])), 5: AffineUpgrade(b, b, np.arange(6) + 10)}
    got = match_upgraded_pairs(ups, [(0, 5)])[(0, 5)]
    direct = match_all_pairs([a, b])[(0, 1)]
    assert len(direct) == 6
    expect = [(ups[0].to_union[i], ups[5].to_union[j]) for i, j in direct]
    first = {}
    for u, v in expect:
        first.setdefault(u, v)  # the union keypoint 7 keeps the match of affine keypoint 4
    np.testing.assert_array_equal(got, sorted(first.items()))
    assert len(np.unique(got[:, 0])) == len(got) == len(np.unique(got[:, 1])) == 5


def test_auto_features_config():
    cfg = FeaturesConfig(method="auto")
    assert cfg.num_features == 8000 and cfg.affine().method == "asift" and cfg.affine().num_features == 3000
    assert FeaturesConfig(method="auto", max_num_features=500).affine().num_features == 3000
    assert FeaturesConfig(method="asift").num_features == 4000
    assert FeaturesConfig(method="asift", max_num_features=500).num_features == 500
    with pytest.raises(ValueError):
        FeaturesConfig(method="surf")


def test_affine_pass_reuses_the_sift_pass_as_its_unwarped_view(textured_pair):
    """Given the image's SIFT features (with responses), asift skips the unwarped view and gets the same
    keypoints and descriptors as when it runs SIFT on it itself; without responses it runs it."""
    import dataclasses

    path = textured_pair[4] / "a.png"
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    info = ImageInfo("a.png", path, img.shape[1], img.shape[0])
    cfg = FeaturesConfig(method="auto")
    plain = extract_one(info, cfg)
    assert plain.responses.shape == (len(plain),) and np.all(plain.responses > 0)
    own = extract_one(info, cfg.affine())
    reused = extract_one(info, cfg.affine(), plain)
    np.testing.assert_allclose(reused.keypoints, own.keypoints, atol=1e-9)
    np.testing.assert_allclose(reused.descriptors, own.descriptors, atol=1e-6)
    np.testing.assert_array_equal(reused.extra_keypoint, own.extra_keypoint)
    np.testing.assert_allclose(reused.extra_descriptors, own.extra_descriptors, atol=1e-6)
    np.testing.assert_allclose(reused.responses, own.responses)
    # a wrong stand-in is used when given (so the test above compares something): shifted keypoints show up
    moved = dataclasses.replace(plain, keypoints=plain.keypoints + 3.0)
    got = extract_one(info, cfg.affine(), moved).keypoints
    assert got.shape != own.keypoints.shape or not np.allclose(got, own.keypoints)
    no_resp = dataclasses.replace(moved, responses=np.zeros(0, np.float32))
    np.testing.assert_allclose(extract_one(info, cfg.affine(), no_resp).keypoints, own.keypoints, atol=1e-9)


def test_max_over_groups_is_reduceat(rng):
    from prago_cli.stages.features import _max_over_groups

    M = rng.normal(size=(40, 7))
    starts = np.array([0, 1, 2, 5, 6, 12, 13, 39])
    np.testing.assert_array_equal(_max_over_groups(M, starts), np.maximum.reduceat(M, starts, axis=0))
    np.testing.assert_array_equal(_max_over_groups(M, np.arange(40)), M)
