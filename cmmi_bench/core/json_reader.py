"""Large JSON files read fast, to exactly the values :func:`json.load` gives.

Python's ``json`` spends most of a large file's time allocating objects under the cyclic garbage
collector, which runs again and again over millions of young dicts and lists; a val-sized
nuScenes results file (120 MB) takes seconds. :func:`load_json` decodes with msgspec (a C
extension, wheels on PyPI) with the collector paused, and keeps ``json.load``'s values and
errors exactly:

* msgspec's floats are correctly rounded, like Python's (``tests/core/test_json_reader.py``
  compares the bits on real and generated files); its integers are unbounded, duplicate keys
  keep the last value, as ``json`` does.
* ``NaN`` is not JSON, yet Python writes it (the devkit's results carry NaN velocities): where
  the file holds no ``null`` and no ``Infinity``, each ``NaN`` is decoded as ``null`` and turned
  back into ``float("nan")``. The substitute is ``null`` and a newline, which is whitespace
  between values but invalid inside a string: a ``NaN`` within a string makes the fast decode
  fail instead of changing the string.
* Anything else the fast path does not take (non-ASCII bytes, whose decoding depends on the
  locale, as ``open`` does; ``Infinity``; ``null`` next to ``NaN``; whatever msgspec refuses:
  invalid JSON, lone surrogates, numbers out of range) goes to ``json.load`` itself, which returns
  its value or raises its error as before.

Examples
--------
>>> import tempfile
>>> from pathlib import Path
>>> path = Path(tempfile.mkdtemp()) / "a.json"
>>> _ = path.write_text('{"v": [NaN, 1.5], "s": "NaN"}')
>>> load_json(path)
{'v': [nan, 1.5], 's': 'NaN'}
"""

from __future__ import annotations

import gc
import json
from collections.abc import Iterator
from contextlib import contextmanager
from os import PathLike
from pathlib import Path
from typing import Any

import msgspec

_NAN = float("nan")
_NONE_TYPE = type(None)
#: What each NaN token becomes: valid between values, invalid inside a string (a raw control character).
_NAN_SUBSTITUTE = b"null\n"


@contextmanager
def collector_paused() -> Iterator[None]:
    """Pause the cyclic garbage collector (reference counting still frees everything) while building a large tree."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def load_json(path: str | PathLike[str]) -> Any:
    """What ``json.load(open(path))`` returns, or the exception it raises (the module docstring says how it is
    faster)."""
    path = Path(path)
    raw = path.read_bytes()
    with collector_paused():
        value = _decode(raw)
    if value is _NOT_FAST:
        with path.open() as fh:
            return json.load(fh)
    return value


_NOT_FAST = object()


def _decode(raw: bytes) -> Any:
    """The decoded value, or ``_NOT_FAST`` where ``json.load`` must decide."""
    if not raw.isascii():
        return _NOT_FAST
    has_nan = b"NaN" in raw
    if b"Infinity" in raw or (has_nan and b"null" in raw):
        return _NOT_FAST
    try:
        value = msgspec.json.decode(raw.replace(b"NaN", _NAN_SUBSTITUTE) if has_nan else raw)
    except msgspec.DecodeError:
        return _NOT_FAST
    if has_nan:  # the file held no null: every None was a NaN
        value = _nan_for_none(value)
    return value


def _nan_for_none(value: Any) -> Any:
    """``value`` with every ``None`` in it (at any depth) replaced by NaN, in place where it is a container.

    Lists of scalars (box coordinates: most of a results file) are checked with C-level scans
    (the set of their element types) instead of a Python loop over their numbers.
    """
    if value is None:
        return _NAN
    stack = [value]
    while stack:
        node = stack.pop()
        if type(node) is dict:
            for key, item in node.items():
                kind = type(item)
                if kind is list:
                    kinds = set(map(type, item))
                    if _NONE_TYPE in kinds:
                        item[:] = [_NAN if x is None else x for x in item]
                    if dict in kinds or list in kinds:
                        stack.append(item)
                elif kind is dict:
                    stack.append(item)
                elif item is None:
                    node[key] = _NAN
        else:  # a list holding containers (or the top-level list)
            for index, item in enumerate(node):
                if type(item) is dict or type(item) is list:
                    stack.append(item)
                elif item is None:
                    node[index] = _NAN
    return value
