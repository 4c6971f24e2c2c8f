"""Fuzzing the input readers in-process: each malformed input loads or is one InputError line, never anything else.

Seeded generators (``fuzz_cases.py``) feed the readers 2,002 mutated box files (structural and byte-level
mutations of the shipped example and of small prago-object / COCO files, two of them with 50 MB names),
40 odd images (truncated, empty, corrupt, odd formats), and smaller sets of mutated cameras files (400),
PoserNet graph files (300) and COLMAP models (40, read as ground truth and as a cameras file). Every
outcome must be a result or an :class:`InputError` whose message is one line, names the file and stays
under 400 characters; no reader may print a decoder's line on the real stderr. The second half replays
the failures listed in the hardening issue one by one.
"""

from __future__ import annotations

import json
import random
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from fuzz_cases import (
    EXAMPLE,
    Pairs,
    Raw,
    box_cases,
    deep,
    dump,
    image_cases,
    listed_box_cases,
    message_problems,
    mutate,
    mutate_bytes,
)
from prago_cli.errors import InputError
from prago_cli.io.boxes import BoxesConfig, load_boxes
from prago_cli.io.cameras import CamerasConfig, resolve_cameras
from prago_cli.io.images import list_images, read_image
from prago_cli.types import ImageInfo

SEED = 20240607
NUM_STRUCTURAL = 1300
NUM_BYTE_LEVEL = 700  # + the two 50 MB names: 2,002 box files


@pytest.fixture(scope="module")
def example_images() -> list[ImageInfo]:
    return list_images(EXAMPLE / "images")


def _try_read(read, path: Path, label: str, counts: Counter, failures: list[str]) -> None:
    """Run one reader on one input and count how it ended; anything but a load or a clean one-line
    :class:`InputError` naming ``path`` is recorded in ``failures``."""
    try:
        read()
    except InputError as err:
        counts["InputError"] += 1
        problems = message_problems(err, path)
        if problems:
            failures.append(f"{label}: message {', '.join(problems)}: {str(err)[:200]!r}")
    except Exception as err:  # noqa: BLE001 - the point of the test
        counts[type(err).__name__] += 1
        failures.append(f"{label}: {type(err).__name__}: {str(err)[:200]}")
    else:
        counts["loaded"] += 1


def _report(failures: list[str], counts: Counter) -> str:
    shown = "\n".join(failures[:15])
    return f"{len(failures)} of {sum(counts.values())} inputs misbehaved ({dict(counts)}):\n{shown}"


# ------------------------------------------------------------------------------------------ box files


def test_fuzzed_box_files_load_or_raise_one_line_input_errors(tmp_path: Path, example_images) -> None:
    counts: Counter = Counter()
    failures: list[str] = []
    messages: set[str] = set()
    for k, case in enumerate(box_cases(SEED, NUM_STRUCTURAL, NUM_BYTE_LEVEL)):
        path = tmp_path / f"case_{k:04d}.json"
        path.write_bytes(case.data)
        try:
            _, warnings = load_boxes(path, example_images, BoxesConfig())
        except InputError as err:
            counts["InputError"] += 1
            problems = message_problems(err, path)
            messages.add(err.message.split(":")[0][:40])
            if problems:
                failures.append(f"{case.label}: message {', '.join(problems)}: {str(err)[:200]!r}")
        except Exception as err:  # noqa: BLE001 - the point of the test
            counts[type(err).__name__] += 1
            failures.append(f"{case.label}: {type(err).__name__}: {str(err)[:200]}")
        else:
            counts["loaded"] += 1
            bad = [w for w in warnings if "\n" in w or len(w) > 700]
            if bad:
                failures.append(f"{case.label}: warning of {len(bad[0]):,} characters or several lines")
        finally:
            path.unlink()
        del case
    assert not failures, _report(failures, counts)
    assert sum(counts.values()) == NUM_STRUCTURAL + NUM_BYTE_LEVEL + 2
    # the mutations bite, and not always in the same way
    assert counts["InputError"] > 1000 and counts["loaded"] > 50
    assert len(messages) > 30


# ------------------------------------------------------------------------------------------------ images


def test_odd_images_load_or_raise_one_line_input_errors_without_decoder_chatter(tmp_path: Path, capfd) -> None:
    cases = image_cases()
    assert len(cases) >= 30
    failures: list[str] = []
    counts: Counter = Counter()
    for k, case in enumerate(cases):
        folder = tmp_path / f"case_{k:02d}"
        folder.mkdir()
        path = folder / case.file_name
        path.write_bytes(case.data)
        outcome = None
        try:
            gray, rgb = read_image(path)
        except InputError as err:
            outcome = "error"
            problems = message_problems(err, path)
            if problems:
                failures.append(f"{case.label}: read_image message {', '.join(problems)}: {str(err)[:200]!r}")
        except Exception as err:  # noqa: BLE001
            failures.append(f"{case.label}: read_image raised {type(err).__name__}: {str(err)[:200]}")
            continue
        else:
            outcome = "ok"
            if not (gray.dtype == rgb.dtype == np.uint8 and rgb.shape == (*gray.shape, 3) and gray.size > 0):
                failures.append(f"{case.label}: decoded to {gray.shape} / {rgb.shape}")
        counts[outcome] += 1
        if case.expect is not None and outcome != case.expect:
            failures.append(f"{case.label}: expected {case.expect}, got {outcome}")
        # list_images reads the size from the header and decodes only files without one
        try:
            infos = list_images(folder)
        except InputError as err:
            problems = message_problems(err, path.resolve())
            if problems:
                failures.append(f"{case.label}: list_images message {', '.join(problems)}: {str(err)[:200]!r}")
        except Exception as err:  # noqa: BLE001
            failures.append(f"{case.label}: list_images raised {type(err).__name__}: {str(err)[:200]}")
        else:
            if len(infos) != 1 or min(infos[0].width, infos[0].height) < 1:
                failures.append(f"{case.label}: list_images gave {infos}")
            elif outcome == "ok" and (infos[0].height, infos[0].width) != gray.shape:
                failures.append(f"{case.label}: header size {infos[0].width}x{infos[0].height} but pixels {gray.shape}")
    captured = capfd.readouterr()
    assert not failures, _report(failures, counts)
    assert captured.err == "", f"decoder output reached stderr: {captured.err[:500]!r}"
    assert counts["ok"] >= 10 and counts["error"] >= 15


def test_truncated_and_corrupt_images_name_the_problem(tmp_path: Path) -> None:
    by_label = {case.label: case for case in image_cases()}
    expected = {
        "JPEG truncated to 40%": "truncated JPEG",
        "PNG truncated to 40%": "truncated PNG",
        "zero-byte PNG": "image file is empty (0 bytes)",
        "PNG with a flipped byte in IDAT": "corrupt PNG (checksum error in its IDAT chunk",
        "a text file named .jpg": "not a valid PNG/JPEG",
    }
    for label, reason in expected.items():
        case = by_label[label]
        path = tmp_path / case.file_name
        path.write_bytes(case.data)
        with pytest.raises(InputError) as err:
            read_image(path)
        assert reason in str(err.value) and not message_problems(err.value, path), str(err.value)


def test_decoding_in_threads_keeps_other_output(tmp_path: Path, capfd) -> None:
    """Decoding serialises the fd-2 redirection; what other code writes meanwhile still reaches stderr."""
    from concurrent.futures import ThreadPoolExecutor
    import os

    cases = {case.label: case for case in image_cases()}
    good, bad = cases["valid JPEG"], cases["JPEG with flipped bytes in its scan"]
    (tmp_path / "good.jpg").write_bytes(good.data)
    (tmp_path / "bad.jpg").write_bytes(bad.data)

    def work(k: int) -> str:
        if k % 5 == 4:
            os.write(2, f"line {k} from another thread\n".encode())
            return "wrote"
        try:
            read_image(tmp_path / ("bad.jpg" if k % 2 else "good.jpg"))
            return "ok"
        except InputError:
            return "error"

    with ThreadPoolExecutor(4) as pool:
        outcomes = list(pool.map(work, range(40)))
    err = capfd.readouterr().err
    assert outcomes.count("wrote") == 8
    assert sorted(line for line in err.splitlines()) == sorted(f"line {k} from another thread" for k in range(4, 40, 5))
    assert "JPEG" not in err


# ------------------------------------------------------------------------------------------- cameras files


def test_fuzzed_cameras_files(tmp_path: Path, example_images) -> None:
    rng = random.Random(SEED + 1)
    names = [im.name for im in example_images]
    base = {"*": {"model": "PINHOLE", "params": [535.4, 539.2, 320.1, 247.6], "width": 640, "height": 480},
            names[0]: {"model": "OPENCV", "params": [535.4, 539.2, 320.1, 247.6, 0.01, 0.0, 0.0, 0.0]},
            names[1]: {"model": "SIMPLE_RADIAL", "params": [540.0, 320.0, 240.0, 0.01], "width": 640, "height": 480}}
    text = dump(base)
    counts: Counter = Counter()
    failures: list[str] = []
    for k in range(400):
        if k % 3 == 2:
            data, label = mutate_bytes(text.encode(), rng)
        else:
            doc, ops = mutate(json.loads(text), rng, rng.choice([1, 1, 2]))
            data, label = dump(doc).encode(), ", ".join(ops)
        path = tmp_path / f"cameras_{k:03d}.json"
        path.write_bytes(data)
        _try_read(lambda: resolve_cameras(example_images, CamerasConfig(cameras_file=path)), path, f"{k} {label}", counts, failures)
    assert not failures, _report(failures, counts)
    assert counts["InputError"] > 150 and counts["loaded"] > 20


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ('{"*": {"model": "PINHOLE", "params": [%s, 539.2, 320.1, 247.6]}}' % ("9" * 400), "finite numbers"),
        ('{"*": {"model": "PINHOLE", "params": [%s, 539.2, 320.1, 247.6]}}' % ("9" * 5000), "more than 4,300 digits"),
        ('{"*": {"model": "PINHOLE", "params": [1, 2, 3, 4]}, "*": {}}', "key '*' appears twice"),
        ('{"*": %s}' % deep(1000), "nested too deeply"),
        ('{"*": {"model": "%s", "params": [1, 2, 3]}}' % ("M" * 1000), "(1,000 characters)"),
        ('{"*": {"model": "PINHOLE", "params": [1, 2, 3, 4], "width": %s, "height": 480}}' % ("9" * 400),
         "is 999999999999... (400 digits)x480"),
    ],
)
def test_cameras_file_listed_failures(tmp_path: Path, example_images, text: str, reason: str) -> None:
    path = tmp_path / "cameras.json"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        resolve_cameras(example_images, CamerasConfig(cameras_file=path))
    assert reason in str(err.value) and not message_problems(err.value, path), str(err.value)


# ---------------------------------------------------------------------------------------- PoserNet graphs


def _posernet_text(tmp_path: Path) -> str:
    from prago_cli.geometry.rigid import Rigid3
    from prago_cli.geometry.rotations import random_rotation
    from prago_cli.lab.posernet_json import PoserCamera, PoserEdge, PoserGraph, relative_from_c2w, write_posernet_json

    rng = np.random.default_rng(3)
    K = np.array([[585.0, 0, 320], [0, 585.0, 240], [0, 0, 1]])
    cams = []
    for k in range(4):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = random_rotation(rng), rng.uniform(-2, 2, 3)
        cams.append(PoserCamera(f"c{k}", T, K.copy(), image_path=f"chess/seq-01/frame-{k:06d}.color.png"))
    dets = [np.c_[d, d + 50.0] for d in (np.round(rng.uniform(0, 300, (4, 2)), 1) for _ in range(4))]
    cov = np.ones((4, 4), dtype=np.int64) - np.eye(4, dtype=np.int64)
    edges = []
    for i in range(4):
        for j in range(i + 1, 4):
            gt = relative_from_c2w(cams[i].world_from_cam, cams[j].world_from_cam)
            est = Rigid3(gt.R, gt.t / np.linalg.norm(gt.t))
            edges.append(PoserEdge(i, j, np.array([[0, 1], [2, 2]]), gt, {"feature_5pt": est, "bb_centre_5pt": est},
                                   support={"num_inliers": 40}, status={"feature_5pt": "ok"}))
    path = tmp_path / "graphs.json"
    write_posernet_json(path, {"train": [PoserGraph(cams, dets, cov, edges, detection_seq=[1] * 4)]}, overwrite=True)
    return path.read_text()


def test_fuzzed_posernet_files(tmp_path: Path) -> None:
    from prago_cli.lab.posernet_json import iter_posernet_json

    rng = random.Random(SEED + 2)
    streamed = _posernet_text(tmp_path)
    whole = json.dumps(json.loads(streamed), indent=1)  # not the one-graph-per-line layout: parsed whole
    assert len(list(iter_posernet_json(tmp_path / "graphs.json"))) == 1
    counts: Counter = Counter()
    failures: list[str] = []
    for k in range(300):
        base = streamed if k % 2 else whole
        if k % 4 == 3:
            data, label = mutate_bytes(base.encode(), rng)
        else:
            doc, ops = mutate(json.loads(base), rng, rng.choice([1, 1, 2]))
            text = dump(doc)
            if k % 2:  # back to one graph per line, so that the streaming reader sees the mutation
                lines = streamed.splitlines()
                graph = doc.get("train") if isinstance(doc, dict) else None
                if isinstance(graph, list) and graph:
                    text = "\n".join([lines[0], lines[1], dump(graph[0]), *lines[3:]])
            data, label = text.encode(), ", ".join(ops)
        path = tmp_path / f"graphs_{k:03d}.json"
        path.write_bytes(data)
        _try_read(lambda: list(iter_posernet_json(path)), path, f"{k} {label}", counts, failures)
    assert not failures, _report(failures, counts)
    assert counts["InputError"] > 100 and counts["loaded"] > 20


def test_posernet_listed_failures(tmp_path: Path) -> None:
    from prago_cli.lab.posernet_json import iter_posernet_json

    graph = json.loads(_posernet_text(tmp_path))["train"][0]
    cases = {
        "duplicated key": dump(Pairs([("train", [graph]), ("train", [])])),
        "5000-digit integer": dump({"train": [graph]}).replace('"num_inliers": 40', '"num_inliers": ' + "9" * 5000),
        "nesting 1000 deep": dump({"train": [graph], "test": deep(1000)}),
        "400-digit matrix entry": dump({"train": [graph]}).replace("585.0", "9" * 400, 1),
        "50 MB camera id": dump({"train": [{**graph, "cameras": {"c" * (50 << 20): graph["cameras"]["c0"]}}]}),
        "image_size a string": dump({"train": [{**graph, "cameras": {**graph["cameras"],
                                                                     "c0": {**graph["cameras"]["c0"], "image_size": "big"}}}]}),
        "matches a list": dump({"train": [{**graph, "cameras": {**graph["cameras"],
                                                                "c1": {**graph["cameras"]["c1"], "matches": [1, 2]}}}]}),
        "relative_poses entry a list": dump({"train": [{**graph, "relative_poses": {"c0": [1]}}]}),
    }
    for label, text in cases.items():
        path = tmp_path / "bad.json"
        path.write_text(text)
        with pytest.raises(InputError) as err:
            list(iter_posernet_json(path))
        assert not message_problems(err.value, path), (label, str(err.value)[:300])


# ------------------------------------------------------------------------------------- ground-truth models


def test_fuzzed_colmap_models_as_ground_truth_and_as_cameras_file(tmp_path: Path, example_images) -> None:
    """Mutated text COLMAP models through ``evaluation.load_poses`` and through ``--cameras-file``."""
    from prago_cli.evaluation import load_poses

    rng = random.Random(SEED + 3)
    counts: Counter = Counter()
    failures: list[str] = []
    readers = {"load_poses": load_poses,
               "cameras file": lambda m: resolve_cameras(example_images, CamerasConfig(cameras_file=m))}
    for k in range(40):
        model = tmp_path / f"gt_{k:02d}"
        shutil.copytree(EXAMPLE / "gt", model)
        target = model / rng.choice(["cameras.txt", "images.txt"])
        data, label = mutate_bytes(target.read_bytes(), rng)
        target.write_bytes(data)
        for reader, read in readers.items():
            _try_read(lambda: read(model), model, f"{k} {reader} {target.name} {label}", counts, failures)
    assert not failures, _report(failures, counts)
    assert counts["InputError"] >= 20


# ---------------------------------------------------------------------- the failures listed in the issue


@pytest.mark.parametrize("label", list(listed_box_cases()))
def test_listed_box_file_failures_are_capped_one_line_input_errors(tmp_path: Path, example_images, label: str) -> None:
    path = tmp_path / "boxes.json"
    path.write_bytes(listed_box_cases()[label])
    with pytest.raises(InputError) as err:
        load_boxes(path, example_images, BoxesConfig())
    assert not message_problems(err.value, path), str(err.value)[:500]


@pytest.mark.parametrize(
    ("label", "reason"),
    [
        ("400-digit coordinate", "coordinate 999999999999... (400 digits) is too large for a float"),
        ("400-digit score", "score must be a finite number, got 999999999999... (400 digits)"),
        ("400-digit COCO width", "coordinate 999999999999... (400 digits) is too large for a float"),
        ("COCO x + w overflows", "is degenerate (non-finite coordinate)"),
        ("5000-digit integer", "malformed JSON: an integer has more than 4,300 digits"),
        ("nesting 1000 deep", "malformed JSON: the boxes file is nested too deeply to read"),
        ("top level nested 1000 deep", "nested too deeply"),
        ("duplicated key 'format'", "key 'format' appears twice in one object"),
        ("duplicated image name", "key '1341847981.726650.png' appears twice in one object"),
        ("duplicated key in a box", "key 'score' appears twice in one object"),
        ("COCO category_id list", "'category_id' must be an integer or a string, got [1]"),
        ("COCO category_id object", "'category_id' must be an integer or a string, got {'id': 1}"),
        ("COCO category_id NaN", "'category_id' must be an integer or a string, got NaN"),
        ("COCO category_id bool", "'category_id' must be an integer or a string, got true"),
        ("-1e309 coordinate", "is degenerate (non-finite coordinate)"),
        ("bool coordinate", "expected 4 or 5 numbers"),
    ],
)
def test_listed_box_file_failures_name_the_problem(tmp_path: Path, example_images, label: str, reason: str) -> None:
    path = tmp_path / "boxes.json"
    path.write_bytes(listed_box_cases()[label])
    with pytest.raises(InputError) as err:
        load_boxes(path, example_images, BoxesConfig())
    assert reason in str(err.value)


def test_a_50_mb_image_name_is_cut_to_its_start_and_size(tmp_path: Path, example_images) -> None:
    path = tmp_path / "boxes.json"
    name = "a" * (50 << 20)
    doc = {"format": "prago-boxes/1", "images": {name: [[1, 2, 30, 40, 0.5]]}}
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError) as err:
        load_boxes(path, example_images, BoxesConfig())
    text = str(err.value)
    assert not message_problems(err.value, path), text[:500]
    assert "'aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa...' (52,428,800 characters)" in text
    # as a warning (another name matches an image): cut the same way
    doc["images"].update({im.name: [[1, 2, 30, 40]] for im in example_images})
    path.write_text(json.dumps(doc))
    _, warnings = load_boxes(path, example_images, BoxesConfig())
    assert len(warnings) == 1 and "(52,428,800 characters)" in warnings[0] and len(warnings[0]) < 300


def test_raw_values_round_trip_through_the_generator() -> None:
    """The generator's own plumbing: Raw literals and repeated keys reach the text as written."""
    assert dump({"a": Raw("-1e309"), "b": Pairs([("k", 1), ("k", 2)])}) == '{"a": -1e309, "b": {"k": 1, "k": 2}}'
    assert dump([float("nan"), float("inf")]) == "[NaN, Infinity]"
