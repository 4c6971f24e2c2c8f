"""Helpers for the input readers: strict JSON parsing and short, one-line messages about untrusted values.

Every reader turns a malformed file into one :class:`~prago_cli.errors.InputError` line that names the file
and the problem. The values it quotes come from the file, so they are shown bounded:

* :func:`show_str` quotes a string, cutting a long one to its start and its size
  (``'aaaa...' (52,428,800 characters)``);
* :func:`show_value` renders any parsed JSON value in at most ``limit`` characters, without recursion
  deeper than a few levels (a list nested 1,000 deep costs nothing);
* :func:`one_line` is the last guard on a whole message: control characters escaped, at most
  :data:`MESSAGE_LIMIT` characters.

:func:`parse_json` is ``json.loads`` with the failures Python's parser raises besides
``JSONDecodeError`` turned into one line too: an integer of more than 4,300 digits (``ValueError``, Python's
integer-string limit), nesting deeper than the recursion limit (``RecursionError``). A key that appears
twice in one object is an error (``json`` silently keeps the last one), reported with the key.
:func:`finite_float` converts a parsed number, refusing integers too large for a float.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

from prago_cli.errors import InputError

MESSAGE_LIMIT = 300  # characters of a message, path excluded
_STR_HEAD = 40  # characters shown of a long string
_STR_SHOWN_WHOLE = 60  # strings up to this length are shown whole
_VALUE_LIMIT = 60
_MAX_DEPTH = 3  # show_value: deeper lists and objects become [...] / {...}


class DuplicateKeyError(ValueError):
    """A JSON object names the same key twice."""

    def __init__(self, key: str):
        super().__init__(key)
        self.key = key


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj = dict(pairs)
    if len(obj) != len(pairs):
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise DuplicateKeyError(key)
            seen.add(key)
    return obj


def parse_json(text: str, path: Path | str | None, what: str = "JSON", first_lineno: int = 1) -> Any:
    """``json.loads(text)`` with duplicated keys refused; every parse failure is an :class:`InputError`.

    ``what`` names the document in messages ("the boxes file", ...); ``first_lineno`` is the line of the
    file that ``text`` starts on (for a file read line by line).
    """
    try:
        return json.loads(text, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as err:
        line = err.lineno + first_lineno - 1
        raise InputError(f"malformed JSON at line {line:,}, column {err.colno:,}: {err.msg}", path=path) from None
    except DuplicateKeyError as err:
        where = f" (line {first_lineno:,})" if first_lineno != 1 else ""
        raise InputError(
            f"malformed JSON{where}: key {show_str(err.key)} appears twice in one object", path=path
        ) from None
    except RecursionError:
        raise InputError(f"malformed JSON: {what} is nested too deeply to read", path=path) from None
    except ValueError as err:  # Python's integer-string limit (4,300 digits), raised by int() inside json
        limit = getattr(sys, "get_int_max_str_digits", lambda: 4300)()
        detail = f"an integer has more than {limit:,} digits" if "digits" in str(err) else first_line(str(err))
        raise InputError(f"malformed JSON: {detail}", path=path) from None


def decode_utf8(data: bytes, path: Path | str | None, what: str) -> str:
    """``data`` as UTF-8 text (a leading BOM is dropped); InputError with the offset of the first bad byte."""
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise InputError(f"{what} is not UTF-8 text (invalid byte at offset {err.start:,})", path=path) from None


def finite_float(value: Any) -> float | None:
    """``value`` as a finite float, or None (not a number, a boolean, NaN, infinite, or out of float range)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None


def is_number(value: Any) -> bool:
    """An int or a float, booleans excluded (any size: see :func:`finite_float`)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def show_str(text: str) -> str:
    """``repr(text)``, or for a long string its start and size: ``'aaaa...' (52,428,800 characters)``."""
    if len(text) <= _STR_SHOWN_WHOLE:
        quoted = repr(text)
        if len(quoted) <= 2 * _STR_SHOWN_WHOLE:
            return quoted
    head = text[:_STR_HEAD]
    quoted = repr(head)
    while len(quoted) > _STR_SHOWN_WHOLE and len(head) > 1:  # escapes (\x00, \U0001f600) make repr longer
        head = head[: len(head) // 2]
        quoted = repr(head)
    return f"{quoted[:-1]}...{quoted[-1]} ({len(text):,} characters)"


def show_value(value: Any, limit: int = _VALUE_LIMIT) -> str:
    """A JSON-like rendering of a parsed value in about ``limit`` characters (long strings and numbers cut)."""
    out: list[str] = []
    size = 0

    class _Full(Exception):
        pass

    def emit(text: str) -> None:
        nonlocal size
        out.append(text)
        size += len(text)
        if size > limit:
            raise _Full

    def walk(v: Any, depth: int) -> None:
        if isinstance(v, str):
            emit(show_str(v))
        elif v is None or isinstance(v, bool):
            emit(json.dumps(v))
        elif isinstance(v, int):
            emit(_show_int(v))
        elif isinstance(v, float):
            emit(repr(v) if math.isfinite(v) else {"nan": "NaN", "inf": "Infinity", "-inf": "-Infinity"}[repr(v)])
        elif isinstance(v, (list, tuple)):
            if depth >= _MAX_DEPTH:
                emit("[...]" if v else "[]")
                return
            emit("[")
            for k, item in enumerate(v):
                if k:
                    emit(", ")
                walk(item, depth + 1)
            emit("]")
        elif isinstance(v, dict):
            if depth >= _MAX_DEPTH:
                emit("{...}" if v else "{}")
                return
            emit("{")
            for k, (key, item) in enumerate(v.items()):
                if k:
                    emit(", ")
                emit(show_str(str(key)) + ": ")
                walk(item, depth + 1)
            emit("}")
        else:
            emit(type(v).__name__)

    try:
        walk(value, 0)
    except _Full:
        text = "".join(out)
        return text[:limit] + "..."
    return "".join(out)


def _show_int(value: int) -> str:
    if value.bit_length() <= 64:
        return str(value)
    digits = str(abs(value))  # at most 4,300 digits: JSON cannot hold more (see parse_json)
    sign = "-" if value < 0 else ""
    return f"{sign}{digits[:12]}... ({len(digits):,} digits)"


def kind(value: Any) -> str:
    """``an object``, ``a list``, ``a string``, ``a boolean``, ``null`` or ``a number``."""
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null"}.get(
        type(value), "a number"
    )


def first_line(text: str) -> str:
    """The first non-empty line of ``text`` (an external library's message), bounded."""
    for line in str(text)[:4096].splitlines():
        if line.strip():
            return one_line(line.strip(), 160)
    return ""


def one_line(message: str, limit: int = MESSAGE_LIMIT) -> str:
    """``message`` with unprintable characters (newlines, ...) escaped, cut to ``limit`` characters if longer."""
    if len(message) <= limit and message.isprintable():
        return message
    cleaned = "".join(c if c.isprintable() else repr(c)[1:-1] for c in message[:limit])
    if len(cleaned) <= limit and len(message) <= limit:
        return cleaned
    return f"{cleaned[: limit - 45]}... ({len(message):,} characters in all)"


def input_error(message: str, path: Path | str | None = None) -> InputError:
    """An :class:`InputError` whose message passed through :func:`one_line`."""
    return InputError(one_line(message), path=path)
