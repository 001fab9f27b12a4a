"""The paper's published rows: one JSON data file per table, ``cmmi_bench/paper/published/NAME.json``.

A data file is::

    {
      "table": "navsim-v1",                 # the catalog name
      "paper_label": "table_navsim-v1",      # the table's \\label in the paper
      "paper_caption": "...",                # the paper's caption, as typed there
      "rows": [                              # in the paper's order
        {"method": "GoalFlow", "citation": "xing2025goalflow", "venue": "CVPR2025",
         "group": "traditional",             # a group of the table spec
         "variant": null,                    # ablation tables: the run.json variant / backbone of the row
         "attributes": {"input": "3×Cam + LiDAR", ...},   # every descriptor column (text, bool or null)
         "values": {"nc": 98.4, ...}}        # every metric column: a number or null (the paper's "-")
      ]
    }

The numbers were typed in from the paper's LaTeX; they are what the paper prints (an integer
where it prints one, such as Comf. ``100``). The bold / underline marks are not stored: they
are recomputed (:mod:`cmmi_bench.paper.marking`).

Examples
--------
>>> rows = load_published("bench2drive")
>>> [(r.method, r.values["ds"]) for r in rows if r.method.startswith("VLR")]
[('VLR-Driver', 75.01)]
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from cmmi_bench.core.errors import InputError
from cmmi_bench.paper.catalog import AttributeKind, TableSpec, table_spec

_ROW_KEYS = ("method", "citation", "venue", "group", "variant", "attributes", "values")


@dataclass(frozen=True, slots=True)
class PublishedRow:
    """One row of a paper table: the method, its citation key and venue as the paper prints them
    (``None`` where it prints none), its group, descriptor ``attributes`` and metric ``values``."""

    method: str
    citation: str | None
    venue: str | None
    group: str
    variant: str | None
    attributes: dict[str, str | bool | None]
    values: dict[str, float | int | None]


def data_path(name: str) -> Path:
    """The data file of table ``name`` inside the installed package."""
    return Path(str(resources.files("cmmi_bench.paper") / "published" / f"{name}.json"))


def read_data_file(path: Path, what: str) -> dict[str, Any]:
    """The JSON document of a package data file (published rows or figure points), or an
    :class:`InputError` saying it is missing (``what`` names it) or not valid JSON."""
    try:
        document: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
        return document
    except FileNotFoundError:
        raise InputError(path, None, what) from None
    except json.JSONDecodeError as exc:
        raise InputError(path, None, "valid JSON", got=str(exc)) from None


def load_published(name: str, path: str | Path | None = None) -> tuple[PublishedRow, ...]:
    """The published rows of table ``name``, checked against its :class:`TableSpec`.

    Parameters
    ----------
    path : a data file to read instead of the packaged one (for checking a new file).

    Raises
    ------
    InputError
        Naming the file, the row and the field, when the file does not match the table spec.
    """
    spec = table_spec(name)
    path = data_path(name) if path is None else Path(path)
    doc = read_data_file(path, f"the published-rows data file of table {name!r}")
    if doc.get("table") != name or doc.get("paper_label") != spec.label:
        raise InputError(
            path,
            "table",
            f"table {name!r} with paper_label {spec.label!r}",
            got=f"{doc.get('table')!r}, {doc.get('paper_label')!r}",
        )
    rows = doc.get("rows")
    if not isinstance(rows, list) or not rows:
        raise InputError(path, "rows", "a non-empty list of rows")
    return tuple(_check_row(spec, path, i, row) for i, row in enumerate(rows))


def _check_row(spec: TableSpec, path: Path, index: int, row: Any) -> PublishedRow:
    if not isinstance(row, dict) or tuple(sorted(row)) != tuple(sorted(_ROW_KEYS)):
        raise InputError(path, None, f"a row object with exactly the keys {', '.join(_ROW_KEYS)}", record=index)
    where = f"{index} ({row['method']})"
    for key in ("method", "group"):
        if not isinstance(row[key], str) or not row[key]:
            raise InputError(path, key, "a non-empty string", record=where)
    for key in ("citation", "venue", "variant"):
        if row[key] is not None and not isinstance(row[key], str):
            raise InputError(path, key, "a string or null", record=where)
    if row["group"] not in {g.key for g in spec.groups}:
        raise InputError(path, "group", f"one of {[g.key for g in spec.groups]}", record=where, got=repr(row["group"]))
    if (spec.variant_key is None) != (row["variant"] is None):
        raise InputError(path, "variant", "a variant name on every ablation-table row and none elsewhere", record=where)
    attributes, values = row["attributes"], row["values"]
    if not isinstance(attributes, dict) or list(attributes) != [a.key for a in spec.attributes]:
        raise InputError(
            path,
            "attributes",
            f"the keys {[a.key for a in spec.attributes]} in order",
            record=where,
            got=str(list(attributes) if isinstance(attributes, dict) else attributes),
        )
    for a in spec.attributes:
        v = attributes[a.key]
        ok = isinstance(v, bool) if a.kind is AttributeKind.check else (v is None or isinstance(v, str))
        if not ok:
            raise InputError(
                path,
                f"attributes.{a.key}",
                "true/false" if a.kind is AttributeKind.check else "a string or null",
                record=where,
                got=repr(v),
            )
    if not isinstance(values, dict) or list(values) != [m.key for m in spec.metrics]:
        raise InputError(
            path,
            "values",
            f"the keys {[m.key for m in spec.metrics]} in order",
            record=where,
            got=str(list(values) if isinstance(values, dict) else values),
        )
    for key, v in values.items():
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise InputError(path, f"values.{key}", "a number or null (the paper's '-')", record=where, got=repr(v))
    return PublishedRow(
        row["method"], row["citation"], row["venue"], row["group"], row["variant"], dict(attributes), dict(values)
    )
