"""MCAP file access: the completeness check, corrupt-file errors, the messages of a log-time
window and the map attachments of a file.

Corrupt or truncated input is an :class:`~cmmi_bench.core.errors.InputError` naming the file.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import polars as pl
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Schema

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.mcap_layout import MAP_ATTACHMENT_MEDIA_TYPE
from cmmi_bench.core.schema import MapElement
from cmmi_bench.core.tables import frame_to_map

MCAP_MAGIC = b"\x89MCAP0\r\n"


def check_complete(path: Path) -> None:
    """:class:`InputError` unless ``path`` is a readable file with the MCAP magic bytes at its start and its end."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(len(MCAP_MAGIC))
            fh.seek(max(size - len(MCAP_MAGIC), 0))
            tail = fh.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise InputError(path, None, "a readable MCAP file", got=str(exc)) from None
    if head != MCAP_MAGIC:
        raise InputError(path, None, "an MCAP file (starting with the MCAP magic bytes)", got=repr(head))
    if size < 2 * len(MCAP_MAGIC) or tail != MCAP_MAGIC:
        raise InputError(path, None, "a complete MCAP file ending with the MCAP magic bytes", got="a truncated file")


def corrupt_file_error(path: Path, exc: BaseException) -> InputError:
    """The :class:`InputError` of a corrupt ``path``, naming the reader's exception."""
    return InputError(path, None, "a well-formed MCAP file", got=f"{type(exc).__name__}: {exc}"[:300])


# The mcap readers signal corrupt input with McapError, struct.error (short reads) and the
# decompressors' own exception types (zstandard.ZstdError, lz4's RuntimeError, ...), which
# have no common base below Exception; while reading a file, all of them mean bad input.
READ_ERRORS: tuple[type[BaseException], ...] = (McapError, struct.error, Exception)

#: A log-time range (first, last) in ns, both included, or ``None``: the whole file.
LogTimeWindow = tuple[int, int] | None


def iter_messages(
    path: Path, topics: Sequence[str] | None, window: LogTimeWindow = None
) -> Iterator[tuple[Schema | None, Channel, Any]]:
    """Messages of ``topics`` (``None``: all) in file order, chunk CRCs checked; corrupt data is an InputError."""
    start, end = (None, None) if window is None else window
    try:
        with open(path, "rb") as fh:
            reader = SeekingReader(fh, validate_crcs=True)
            # file order, not log-time order: callers sort what they keep, and the merge costs more than the read
            messages = reader.iter_messages(
                topics=None if topics is None else list(topics), starting_at=start, ending_at=end, log_time_order=False
            )
            yield from messages
    except InputError:
        raise
    except READ_ERRORS as exc:
        raise corrupt_file_error(path, exc) from None


def map_attachments(path: Path) -> dict[str, list[MapElement]]:
    """The map elements of ``path``'s map attachments (Parquet map tables, as ``export-mcap`` writes them), by map
    id."""
    maps: dict[str, list[MapElement]] = {}
    try:
        with open(path, "rb") as fh:
            for att in SeekingReader(fh).iter_attachments():
                if att.media_type == MAP_ATTACHMENT_MEDIA_TYPE:
                    elements = frame_to_map(pl.read_parquet(io.BytesIO(att.data)))
                    for e in elements:
                        maps.setdefault(e.map_id, []).append(e)
    except READ_ERRORS as exc:
        raise corrupt_file_error(path, exc) from None
    return maps
