"""Typed exceptions raised at the API edge.

Every error a user can cause by handing the toolkit bad input is an :class:`InputError`
that names the file, the record and the field, and says what was expected. The CLI turns
any :class:`CmmiBenchError` into one line on stderr and the error's ``exit_code``.
"""

from __future__ import annotations

import functools
from os import PathLike


class CmmiBenchError(Exception):
    """Base class of every error the toolkit raises on purpose."""

    exit_code: int = 1


class InputError(CmmiBenchError, ValueError):
    """Bad input data: a missing file, a malformed record, a value out of range.

    Parameters
    ----------
    path
        The file (or folder) that holds the bad input.
    field
        The offending field or column, or ``None`` when the whole file is at fault.
    expected
        What a valid value looks like, in words.
    record
        Which record inside the file (a token, a row index, a key), if known.
    got
        A short description of what was found instead.

    Examples
    --------
    >>> str(InputError("ds/samples.parquet", "ego_rotation", "a unit quaternion", record="tok1", got="norm 2.0"))
    "ds/samples.parquet: record 'tok1': field 'ego_rotation': expected a unit quaternion, got norm 2.0"
    """

    exit_code = 2

    def __init__(
        self,
        path: str | PathLike[str] | None,
        field: str | None,
        expected: str,
        *,
        record: str | int | None = None,
        got: str | None = None,
    ) -> None:
        self.path = None if path is None else str(path)
        self.field = field
        self.expected = expected
        self.record = record
        self.got = got
        parts = [self.path or "<input>"]
        if record is not None:
            parts.append(f"record {record!r}")
        if field is not None:
            parts.append(f"field {field!r}")
        message = ": ".join(parts) + f": expected {expected}"
        if got is not None:
            message += f", got {got}"
        super().__init__(message)

    def __reduce__(self) -> tuple[object, ...]:
        # by its fields, not its message: worker processes and Ray tasks hand it back to the driver
        return functools.partial(type(self), record=self.record, got=self.got), (self.path, self.field, self.expected)


class MissingExtra(CmmiBenchError):
    """An optional dependency group (``pip install 'cmmi-bench[EXTRA]'``) is not installed."""

    exit_code = 2

    def __init__(self, extra: str, package: str, what: str) -> None:
        super().__init__(
            f"{what} needs the optional extra {extra!r}: pip install 'cmmi-bench[{extra}]' ({package} is not installed)"
        )
        self.extra = extra
        self.package = package
        self.what = what

    def __reduce__(self) -> tuple[object, ...]:
        return type(self), (self.extra, self.package, self.what)
