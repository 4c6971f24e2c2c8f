"""Seeded generators of malformed inputs for the reader fuzz tests (``test_fuzz_inputs.py``, ``test_fuzz_cli.py``).

Box files start from the shipped example (``examples/tum_fr3_office/boxes.json``) and three small files
built here (prago boxes as objects, a COCO dataset, COCO results), then get structural mutations (keys
deleted, duplicated, renamed, retyped; values replaced by huge integers, NaN, infinities, ``-1e309``,
strings, lists, objects, booleans, nesting 1,000 deep; a couple of 50 MB names) or byte mutations
(truncation, flipped bytes, inserted garbage, invalid UTF-8). Texts are written by :func:`dump`, which
also emits what ``json.dumps`` cannot: raw number literals (:class:`Raw`) and repeated keys (:class:`Pairs`).
Every generator is deterministic for its seed.
"""

from __future__ import annotations

import json
import random
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from prago_cli.errors import InputError
from prago_cli.io.untrusted import MESSAGE_LIMIT

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "tum_fr3_office"
MAX_LINE = 400  # characters of a whole error line (path included) that the readers must stay under
BIG_NAME = 50 << 20  # characters of the two 50 MB names
HUGE = int("9" * 400)  # too large for a float


class Raw(str):
    """JSON text emitted as is (a number literal Python's json cannot write, deep nesting, ...)."""


class Pairs(list):
    """A JSON object as a list of ``(key, value)`` pairs: keys may repeat."""


def dump(value: Any) -> str:
    """JSON text of ``value`` (NaN and infinities as ``NaN`` / ``Infinity``, :class:`Raw` verbatim)."""
    if isinstance(value, Raw):
        return str(value)
    if isinstance(value, Pairs):
        return "{" + ", ".join(f"{json.dumps(str(k), ensure_ascii=False)}: {dump(v)}" for k, v in value) + "}"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(str(k), ensure_ascii=False)}: {dump(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(dump(v) for v in value) + "]"
    return json.dumps(value, ensure_ascii=False)


def message_problems(err: InputError, path: Path) -> list[str]:
    """What is wrong with the message of ``err`` for the file ``path`` (empty when it is fine)."""
    text = str(err)
    problems = []
    if err.path is None or Path(err.path) != Path(path):
        problems.append(f"names {err.path!r}, not the file {str(path)!r}")
    if not text.startswith(f"{err.path}: "):
        problems.append("does not start with the path")
    if len(text.splitlines()) != 1 or "\n" in text or "\r" in text:
        problems.append("is not one line")
    if len(text) > max(MAX_LINE, len(str(path)) + 2 + MESSAGE_LIMIT):
        problems.append(f"is {len(text):,} characters long")
    return problems


# ------------------------------------------------------------------------------------------ box files


def example_text() -> str:
    return (EXAMPLE / "boxes.json").read_text(encoding="utf-8")


def example_names() -> list[str]:
    return sorted(json.loads(example_text())["images"])


def base_documents() -> dict[str, Any]:
    """The four well-formed box files the mutations start from (all load against the example images)."""
    prago = json.loads(example_text())
    names = sorted(prago["images"])
    objects = {"format": "prago-boxes/1", "images": {}}
    dataset: dict[str, Any] = {"images": [], "annotations": [], "categories": [{"id": 1, "name": "thing"}]}
    results: list[dict[str, Any]] = []
    for k, name in enumerate(names):
        boxes = prago["images"][name][:6]
        objects["images"][name] = [
            {"bbox": b[:4], "score": b[4], "label": "cup" if j % 2 else "book", "instance": j} for j, b in enumerate(boxes)
        ]
        dataset["images"].append({"id": k + 1, "file_name": name, "width": 640, "height": 480})
        for j, b in enumerate(boxes):
            xywh = [b[0], b[1], b[2] - b[0], b[3] - b[1]]
            dataset["annotations"].append({"id": 100 * k + j, "image_id": k + 1, "bbox": xywh, "category_id": 1 + j % 3,
                                           "instance_id": j, "score": b[4]})
            if j < 3:
                results.append({"image_id": name, "bbox": xywh, "score": b[4], "category_id": 1 + j % 3})
    return {"prago": prago, "objects": objects, "coco_dataset": dataset, "coco_results": results}


def deep(depth: int, inner: str = "1") -> Raw:
    return Raw("[" * depth + inner + "]" * depth)


RAW_VALUES = [
    Raw("-1e309"), Raw("1e309"), Raw("1E+999999999"), Raw("-0.0"), Raw("5e-324"), Raw("NaN"), Raw("-Infinity"),
    Raw("9" * 400), Raw("-" + "9" * 400), Raw("9" * 5000), Raw("1" + "0" * 4300), Raw("0." + "0" * 5000 + "1"),
    deep(1000), deep(999), deep(50), Raw('{"a": 1, "a": 2}'), Raw('{"bbox": [1, 2, 30, 40], "bbox": [1, 2, 3, 4]}'),
]


def weird_values(rng: random.Random) -> list[Any]:
    return [
        HUGE, -HUGE, 2**63, 2**64 + 1, 10**308, -(10**308), float("nan"), float("inf"), float("-inf"), 1e308, -1e308,
        0, -1, 1.5, 5e-324, True, False, None, "", "a", "x" * rng.randint(61, 500), "1e3", "NaN", "line\nbreak",
        "\u2028sep", "\x00\x01", "é漢字🙂", [], {}, [1, 2], [1, 2, 3, 4], [1, 2, 3, 4, 5, 6], [HUGE] * 4,
        [float("nan")] * 4, [True, False, True, False], ["1", "2", "3", "4"], {"a": 1}, {"bbox": [0, 0, 5, 5]},
        [[[[]]]], [None] * 5, list(range(50)),
    ] + RAW_VALUES


def _positions(doc: Any) -> list[tuple[Any, Any]]:
    """Every ``(container, key)`` in ``doc`` (iterative: the documents stay shallow)."""
    out: list[tuple[Any, Any]] = []
    stack = [doc]
    while stack:
        node = stack.pop()
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for key, value in list(items):
            out.append((node, key))
            if isinstance(value, (dict, list)) and not isinstance(value, (Raw, Pairs)):
                stack.append(value)
    return out


def _mutate_once(doc: Any, rng: random.Random) -> tuple[Any, str]:
    """One structural mutation of ``doc`` (in place where possible); returns the new document and a label."""
    positions = _positions(doc)
    containers = [(c, k) for c, k in positions if isinstance(c[k], (dict, list))]
    if not positions or rng.random() < 0.04:
        return rng.choice(weird_values(rng) + [[doc], {"boxes": doc}]), "top-level replaced"
    parent, key = rng.choice(containers if containers and rng.random() < 0.4 else positions)
    op = rng.choice(["delete", "retype", "retype", "raw", "duplicate", "rename", "wrap", "swap", "grow", "number"])
    if op == "delete":
        del parent[key]
    elif op == "retype":
        parent[key] = rng.choice(weird_values(rng))
    elif op == "raw":
        parent[key] = rng.choice(RAW_VALUES)
    elif op == "duplicate" and isinstance(parent, dict):
        pairs = Pairs(parent.items())
        pairs.insert(rng.randrange(len(pairs) + 1), (key, rng.choice([parent[key], rng.choice(weird_values(rng))])))
        parent.clear()
        parent["__pairs__"] = pairs  # replaced by the pairs on output (see _resolve)
    elif op == "rename" and isinstance(parent, dict):
        new = rng.choice(["", "x" * rng.randint(100, 400), "a.png", "sub/" + str(key), str(key).upper(), "bbox", "score",
                          "label", "format", "images", "annotations", "file_name", "id", "line\nbreak", "🙂"])
        value = parent.pop(key)
        parent[new] = value
    elif op == "wrap":
        parent[key] = rng.choice([[parent[key]], {"value": parent[key]}])
    elif op == "swap":
        other_parent, other_key = rng.choice(positions)
        try:  # a copy of another part of the document (not of a value nested too deep to copy)
            parent[key] = json.loads(dump(_resolve(other_parent[other_key])))
        except (RecursionError, ValueError):
            parent[key] = None
    elif op == "grow" and isinstance(parent[key], list):
        parent[key] = parent[key] + rng.choice([[parent[key][:1]], [1], [None], parent[key][:2]])
    elif op == "number" and isinstance(parent[key], (int, float)) and not isinstance(parent[key], bool):
        parent[key] = rng.choice([-parent[key], parent[key] * 1e6, parent[key] + 1e9, 0, parent[key] * 10**300])
    else:
        parent[key] = rng.choice(weird_values(rng))
    return doc, op


def _resolve(value: Any) -> Any:
    """Turn the ``{"__pairs__": Pairs}`` placeholders of :func:`_mutate_once` into :class:`Pairs`."""
    if isinstance(value, dict):
        if set(value) == {"__pairs__"} and isinstance(value["__pairs__"], Pairs):
            return Pairs((k, _resolve(v)) for k, v in value["__pairs__"])
        return {k: _resolve(v) for k, v in value.items()}
    if isinstance(value, list) and not isinstance(value, Pairs):
        return [_resolve(v) for v in value]
    return value


def mutate(doc: Any, rng: random.Random, times: int) -> tuple[Any, list[str]]:
    """``times`` structural mutations of a parsed JSON document (any JSON, not only box files)."""
    ops = []
    for _ in range(times):
        doc, op = _mutate_once(doc, rng)
        ops.append(op)
    return _resolve(doc), ops


def mutate_bytes(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    """One byte-level mutation (truncation, flipped bytes, garbage, invalid UTF-8, ...)."""
    return _byte_mutation(data, rng)


_INVALID_UTF8 = [b"\xff", b"\xfe\xfe", b"\xc3\x28", b"\xed\xa0\x80", b"\xf8\x88\x80\x80\x80", b"\x80", b"\xe2\x82"]


def _byte_mutation(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    b = bytearray(data)
    op = rng.choice(["truncate", "flip", "insert", "utf8", "delete", "repeat", "digits", "encoding", "nul"])
    pos = rng.randrange(len(b) + 1)
    if op == "truncate":
        b = b[:pos]
    elif op == "flip":
        for _ in range(rng.randint(1, 8)):
            if b:
                b[rng.randrange(len(b))] ^= rng.randrange(1, 256)
    elif op == "insert":
        b[pos:pos] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 16)))
    elif op == "utf8":
        b[pos:pos] = rng.choice(_INVALID_UTF8)
    elif op == "delete":
        b[pos : pos + rng.randint(1, 200)] = b""
    elif op == "repeat":
        b[pos:pos] = b[pos : pos + rng.randint(1, 200)]
    elif op == "digits":
        digits = [k for k, c in enumerate(b) if 48 <= c <= 57]
        if digits:
            at = rng.choice(digits)
            b[at:at] = b"9" * rng.choice([400, 4300, 4301, 5000])
    elif op == "encoding":
        text = bytes(b).decode("utf-8", "replace")
        b = bytearray(rng.choice([text.encode("utf-16"), text.encode("utf-32"), b"\xef\xbb\xbf\xef\xbb\xbf" + b]))
    else:
        b[pos:pos] = b"\x00" * rng.randint(1, 4)
    return bytes(b), op


@dataclass(frozen=True)
class BoxCase:
    label: str  # e.g. "0012 structural coco_dataset: retype, raw"
    data: bytes


def box_cases(seed: int, structural: int, byte_level: int, big: bool = True) -> Iterator[BoxCase]:
    """``structural`` + ``byte_level`` mutated box files (plus two 50 MB names when ``big``)."""
    rng = random.Random(seed)
    bases = base_documents()
    texts = {name: dump(doc) for name, doc in bases.items()}
    texts["prago"] = example_text()  # the shipped file as it is (indented)
    names = list(bases)
    for k in range(structural):
        base = rng.choice(names)
        doc, ops = mutate(json.loads(texts[base]), rng, rng.choice([1, 1, 1, 2, 3]))
        yield BoxCase(f"{k:04d} structural {base}: {', '.join(ops)}", dump(doc).encode("utf-8"))
    for k in range(byte_level):
        base = rng.choice(names)
        data = texts[base].encode("utf-8")
        data, op = _byte_mutation(data, rng)
        if rng.random() < 0.3:
            data, op2 = _byte_mutation(data, rng)
            op += ", " + op2
        yield BoxCase(f"{structural + k:04d} bytes {base}: {op}", data)
    if big:
        for case in big_name_cases():
            yield case


def big_name_cases() -> list[BoxCase]:
    """A 50 MB image name in a prago file and a 50 MB ``file_name`` in a COCO dataset."""
    name = "a" * BIG_NAME
    prago = '{"format": "prago-boxes/1", "images": {"' + name + '": [[1, 2, 30, 40, 0.5]]}}'
    coco = ('{"images": [{"id": 1, "file_name": "' + name + '"}], '
            '"annotations": [{"image_id": 1, "bbox": [1, 2, 30, 40], "category_id": 1}]}')
    return [BoxCase("big prago: 50 MB image name", prago.encode()), BoxCase("big coco: 50 MB file_name", coco.encode())]


def listed_box_cases() -> dict[str, bytes]:
    """The failures of the hardening issue, each in an otherwise valid copy of the example file."""
    doc = json.loads(example_text())
    first = sorted(doc["images"])[0]

    def prago_with(box: Any) -> bytes:
        d = json.loads(example_text())
        d["images"][first][0] = box
        return dump(d).encode()

    def coco_with(**fields: Any) -> bytes:
        results = base_documents()["coco_results"]
        results[0].update(fields)
        return dump(results).encode()

    dup_format = dump(Pairs([("format", "prago-boxes/1"), ("format", "prago-boxes/1"), ("images", doc["images"])]))
    dup_image = dump({"format": "prago-boxes/1", "images": Pairs([(first, doc["images"][first]), *doc["images"].items()])})
    return {
        "400-digit coordinate": prago_with([Raw("9" * 400), 10, 200, 200, 0.5]),
        "400-digit score": prago_with([10, 10, 200, 200, Raw("9" * 400)]),
        "400-digit COCO width": coco_with(bbox=[10, 10, Raw("9" * 400), 20]),
        "COCO x + w overflows": coco_with(bbox=[10**308, 10, 10**308, 20]),
        "5000-digit integer": prago_with([10, 10, Raw("9" * 5000), 200]),
        "nesting 1000 deep": prago_with(deep(1000)),
        "top level nested 1000 deep": dump(deep(1000)).encode(),
        "duplicated key 'format'": dup_format.encode(),
        "duplicated image name": dup_image.encode(),
        "duplicated key in a box": prago_with(Raw('{"bbox": [10, 10, 200, 200], "score": 0.5, "score": 0.9}')),
        "COCO category_id list": coco_with(category_id=[1]),
        "COCO category_id object": coco_with(category_id={"id": 1}),
        "COCO category_id NaN": coco_with(category_id=float("nan")),
        "COCO category_id bool": coco_with(category_id=True),
        "-1e309 coordinate": prago_with([Raw("-1e309"), 10, 200, 200]),
        "bool coordinate": prago_with([True, 10, 200, 200]),
    }


# ------------------------------------------------------------------------------------------------ images


def _encode(ext: str, image: np.ndarray, params: list[int] | None = None) -> bytes:
    ok, data = cv2.imencode(ext, image, params or [])
    assert ok
    return data.tobytes()


def _png_chunk(kind: bytes, payload: bytes, crc: int | None = None) -> bytes:
    crc = zlib.crc32(kind + payload) if crc is None else crc
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)


def _exif_orientation_app1(orientation: int) -> bytes:
    ifd = struct.pack("<H", 1) + struct.pack("<HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack("<I", 0)
    payload = b"Exif\x00\x00" + b"II" + struct.pack("<HI", 42, 8) + ifd
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


@dataclass(frozen=True)
class ImageCase:
    label: str
    file_name: str
    data: bytes
    expect: str | None  # "ok", "error", or None (either is fine)


def image_cases(seed: int = 7) -> list[ImageCase]:
    """About 30 odd image files from a small crop of an example image (valid, damaged, odd formats)."""
    rng = random.Random(seed)
    source = cv2.imread(str(sorted((EXAMPLE / "images").glob("*.png"))[0]), cv2.IMREAD_COLOR)
    small = np.ascontiguousarray(source[100:196, 200:328])  # 128 x 96, real texture
    jpeg = _encode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 90])
    progressive = _encode(".jpg", small, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    png = _encode(".png", small)
    sos = jpeg.index(b"\xff\xda")
    iend = png.rindex(b"IEND") - 4
    idat = png.index(b"IDAT") - 4
    cases = [
        ImageCase("valid JPEG", "ok.jpg", jpeg, "ok"),
        ImageCase("valid PNG", "ok.png", png, "ok"),
    ]
    for fraction in (0.1, 0.4, 0.7, 0.95):
        cases.append(ImageCase(f"JPEG truncated to {fraction:.0%}", f"cut{int(fraction * 100)}.jpg",
                               jpeg[: int(len(jpeg) * fraction)], "error"))
        cases.append(ImageCase(f"PNG truncated to {fraction:.0%}", f"cut{int(fraction * 100)}.png",
                               png[: int(len(png) * fraction)], "error"))
    cases += [
        ImageCase("JPEG without its EOI marker", "no_eoi.jpg", jpeg[:-2], "error"),
        ImageCase("JPEG cut right after SOS", "header_only.jpg", jpeg[: sos + 4], "error"),
        ImageCase("progressive JPEG truncated to 60%", "cut_progressive.jpg", progressive[: len(progressive) * 6 // 10],
                  "error"),
        ImageCase("PNG without IEND", "no_iend.png", png[:iend], "error"),
        ImageCase("PNG signature only", "signature.png", png[:8], "error"),
        ImageCase("PNG signature and IHDR only", "ihdr_only.png", png[:33], "error"),
        ImageCase("zero-byte PNG", "empty.png", b"", "error"),
        ImageCase("zero-byte JPEG", "empty.jpg", b"", "error"),
        ImageCase("random bytes named .png", "random.png", bytes(rng.randrange(256) for _ in range(3000)), "error"),
        ImageCase("PNG signature then random bytes", "random_sig.png",
                  png[:8] + bytes(rng.randrange(256) for _ in range(3000)), "error"),
        ImageCase("JPEG SOI then random bytes", "random_soi.jpg",
                  b"\xff\xd8" + bytes(rng.randrange(256) for _ in range(3000)), "error"),
        ImageCase("a text file named .jpg", "notes.jpg", b"this is not an image\n" * 20, "error"),
        ImageCase("PNG with a flipped byte in IDAT", "crc.png",
                  png[: idat + 40] + bytes([png[idat + 40] ^ 0x5A]) + png[idat + 41 :], "error"),
        ImageCase("PNG with a bad chunk type", "chunk_type.png", png[:37] + b"I#AT" + png[41:], None),
        ImageCase("JPEG with flipped bytes in its scan", "flipped.jpg",
                  jpeg[: (sos + len(jpeg)) // 2] + b"\x13\x37\xc0\xde" + jpeg[(sos + len(jpeg)) // 2 + 4 :], None),
        ImageCase("JPEG with a stray marker in its scan", "stray_marker.jpg",
                  jpeg[: (sos + len(jpeg)) // 2] + b"\xff\xd0" + jpeg[(sos + len(jpeg)) // 2 :], "error"),
        ImageCase("JPEG missing 100 bytes of its scan", "gap.jpg",
                  jpeg[: (sos + len(jpeg)) // 2] + jpeg[(sos + len(jpeg)) // 2 + 100 :], "error"),
        ImageCase("PNG with trailing garbage after IEND", "trailing.png", png + b"garbage after the end", "ok"),
        ImageCase("JPEG with trailing data after EOI", "trailing.jpg", jpeg + b"\x00" * 64 + b"appended video", "ok"),
        ImageCase("PNG with an ancillary chunk whose CRC is wrong", "bad_text_crc.png",
                  png[:33] + _png_chunk(b"tEXt", b"Comment\x00hello", crc=0) + png[33:], "ok"),
        ImageCase("JPEG with an unknown JFIF revision", "jfif_rev.jpg", jpeg[:11] + b"\x09" + jpeg[12:], "ok")
        if jpeg[6:11] == b"JFIF\x00" else ImageCase("valid JPEG (no JFIF header)", "jfif_rev.jpg", jpeg, "ok"),
        ImageCase("1x1 PNG", "one.png", _encode(".png", small[:1, :1]), "ok"),
        ImageCase("1x1 JPEG", "one.jpg", _encode(".jpg", small[:1, :1]), "ok"),
        ImageCase("16-bit PNG", "deep.png", _encode(".png", small.astype(np.uint16) * 257), "ok"),
        ImageCase("grey JPEG", "grey.jpg", _encode(".jpg", cv2.cvtColor(small, cv2.COLOR_BGR2GRAY)), "ok"),
        ImageCase("grey PNG with alpha", "alpha.png", _encode(".png", cv2.cvtColor(small, cv2.COLOR_BGR2BGRA)), "ok"),
        ImageCase("JPEG with EXIF orientation 6", "exif.jpg", jpeg[:2] + _exif_orientation_app1(6) + jpeg[2:], "ok"),
        ImageCase("a BMP named .png", "bmp.png", _encode(".bmp", small), "ok"),
        ImageCase("PNG claiming 100000 x 100000 pixels", "huge.png",
                  png[:16] + _png_chunk(b"IHDR", struct.pack(">II", 100000, 100000) + png[24:29])[8:] + png[33:], "error"),
    ]
    cmyk = _cmyk_jpeg(small)
    if cmyk is not None:
        cases.append(ImageCase("CMYK JPEG", "cmyk.jpg", cmyk, "ok"))
    return cases


def _cmyk_jpeg(image: np.ndarray) -> bytes | None:
    """A CMYK (Adobe) JPEG, written by Pillow when it is installed (OpenCV writes only grey and colour)."""
    try:
        from io import BytesIO

        from PIL import Image
    except ImportError:
        return None
    out = BytesIO()
    Image.fromarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB)).convert("CMYK").save(out, format="JPEG")
    return out.getvalue()
