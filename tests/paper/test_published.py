"""The published-row data files: schema, and every number, name and mark against the paper's LaTeX.

The paper is read here with its own small parser (independent of the package, which never
reads the .tex): each table environment is found by its ``\\label``, its body rows split on
``\\\\`` and unescaped ``&``, and every cell compared with the data file.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from cmmi_bench.core.errors import InputError
from cmmi_bench.paper.assemble import assemble_table
from cmmi_bench.paper.catalog import TABLES, AttributeKind, TableSpec
from cmmi_bench.paper.marking import Rank
from cmmi_bench.paper.published import data_path, load_published

PAPER = Path(__file__).resolve().parents[3] / "shared" / "paper" / "cmmi_paper.tex"

#: Row counts of the paper's tables, counted by hand from the PDF layout.
PAPER_ROW_COUNTS = {
    "navsim-v1": 12,
    "navsim-v2": 5,
    "bench2drive": 8,
    "nuscenes-plan": 10,
    "nuscenes-det": 6,
    "av2-det": 7,
    "nuscenes-seg": 5,
    "av2-seg": 4,
    "abl-manner": 5,
    "abl-interaction": 5,
    "abl-plan-loss": 3,
    "abl-backbone": 3,
    "abl-refine": 5,
}

#: Cells where the paper's own bold/underline departs from its majority rule (dense ranking:
#: ties share a mark and the next distinct value is still second). (table, method, column) ->
#: (the paper's mark, the recomputed mark). See the module docstring of cmmi_bench.paper.marking.
PAPER_MARK_DEVIATIONS = {
    # three rows tie at 0.00 for the best RL; LeapAD's 0.20 is the second value, not underlined
    ("bench2drive", "LeapAD", "rl"): (None, Rank.second),
    # OmniDrive and Ours tie at 0.14 for the best L2 1s; SpaceDrive's 0.15 is not underlined
    ("nuscenes-plan", "SpaceDrive", "l2_1s"): (None, Rank.second),
    # SpaceDrive's 0.32 is the second-best L2 Avg. among VLM/VLA rows, not underlined
    ("nuscenes-plan", "SpaceDrive", "l2_avg"): (None, Rank.second),
    # RDA-Driver's 0.32 collision Avg. is underlined though SpaceDrive's 0.23 is second (and underlined)
    ("nuscenes-plan", "RDA-Driver", "collision_avg"): (Rank.second, None),
    # SpaceDrive and Ours tie at 1.27 for the best intersection Avg.; OmniDrive's 3.00 is not underlined
    ("nuscenes-plan", "OmniDrive", "intersection_avg"): (None, Rank.second),
    # Bicyclist: FSDv2's 45.9 is second-best, the paper underlines Ours' 45.1
    ("av2-det", "FSDv2", "bicyclist"): (None, Rank.second),
    ("av2-det", "Ours", "bicyclist"): (Rank.second, None),
    # Bollard: BEVFusion's 48.3 is second-best, the paper underlines Ours' 46.5
    ("av2-seg", "BEVFusion", "bollard"): (None, Rank.second),
    ("av2-seg", "Ours", "bollard"): (Rank.second, None),
}


@pytest.fixture(scope="module")
def paper_tex() -> str:
    if not PAPER.is_file():
        pytest.fail(
            f"the paper is missing at {PAPER}; deselect the tests that need it with -m 'not parity'", pytrace=False
        )
    text = PAPER.read_text(encoding="utf-8")
    return "\n".join(re.sub(r"(?<!\\)%.*", "", line) for line in text.splitlines())  # drop LaTeX comments


def _split(text: str, sep: str) -> list[str]:
    return re.split(r"(?<!\\)" + re.escape(sep), text)


def _unwrap(cell: str) -> str:
    cell = re.sub(r"\\rowcolor\{[^}]*\}", "", cell).strip()
    m = re.fullmatch(r"\\multicolumn\{\d+\}\{[^}]*\}\{(.*)\}", cell, re.S)
    return m.group(1).strip() if m else cell


def _mark(cell: str) -> tuple[str, Rank | None]:
    for macro, rank in ((r"\textbf", Rank.best), (r"\underline", Rank.second)):
        m = re.fullmatch(re.escape(macro) + r"\{(.*)\}", cell.strip())
        if m:
            return m.group(1).strip(), rank
    return cell.strip(), None


def _table_env(tex: str, label: str) -> str:
    for m in re.finditer(r"\\begin\{table\*?\}(.*?)\\end\{table\*?\}", tex, re.S):
        if f"\\label{{{label}}}" in m.group(1):
            return m.group(1)
    raise AssertionError(f"no table labelled {label} in the paper")


def _body_rows(env: str) -> list[list[str]]:
    body = env[env.index(r"\midrule") :]
    rows = []
    for line in body.split("\\\\"):
        line = re.sub(r"\\(mid|bottom)rule\s*(\[[^\]]*\])?", "", line).strip()
        if re.search(r"(?<!\\)&", line):
            rows.append([_unwrap(c) for c in _split(line, "&")])
    return rows


def _check_number(text: str, value: float | int | None, decimals: int, where: str) -> None:
    if text == "-":
        assert value is None, where
        return
    assert value is not None and float(text) == value, f"{where}: paper {text}, data {value}"
    if "." in text:
        assert isinstance(value, float) and len(text.split(".")[1]) == decimals, f"{where}: paper prints {text}"
    else:
        assert isinstance(value, int), (
            f"{where}: the paper prints the integer {text}; the data file should hold it as one"
        )


def _check_attribute(spec: TableSpec, key: str, text: str, value: object, where: str) -> None:
    attribute = next(a for a in spec.attributes if a.key == key)
    if attribute.kind is AttributeKind.check:
        assert value is {r"\ding{51}": True, r"\ding{55}": False, "": False, "-": False}[text], where
        shown = r"\ding{51}" if value else {"✗": r"\ding{55}", "-": "-", "": ""}[attribute.false_mark]
        assert shown == text, f"{where}: the paper prints {text!r} for False"
    else:
        assert value == (None if text == "-" else text.replace(r"\&", "&")), where


def _method_parts(cell: str) -> tuple[str, str | None, str | None]:
    m = re.fullmatch(r"(.*?)(?:~\\cite\{([^}]*)\})?(?:~\{\\color\{gray\}\[([^\]]*)\]\})?", cell.strip(), re.S)
    assert m is not None
    return m.group(1).strip(), m.group(2), m.group(3)


def _paper_cells(tex: str, spec: TableSpec) -> list[dict]:
    """Per paper row: method (or None), citation, venue, attribute texts, metric (text, mark)."""
    env = _table_env(tex, spec.label)
    rows = _body_rows(env)
    out = []
    if spec.transposed:
        header = re.search(r"Method\s*&(.*?)\\\\\s*\\midrule", env, re.S).group(1)
        header = re.sub(
            r"\\begin\{tabular\}\[c\]\{@\{\}c@\{\}\}(.*?)\\\\\s*(\\cite\{[^}]*\})\\end\{tabular\}", r"\1~\2", header
        )
        methods = [_method_parts(c) for c in _split(header, "&")]
        by_name = {r[0]: r[1:] for r in rows}
        metric_rows = [r for r in rows if r[0] != "Modality"]
        assert len(metric_rows) == len(spec.metrics)
        for j, (method, cite, venue) in enumerate(methods):
            out.append(
                {
                    "method": method,
                    "citation": cite,
                    "venue": venue,
                    "attributes": {"modality": by_name["Modality"][j]} if "Modality" in by_name else {},
                    "metrics": [_mark(r[1 + j]) for r in metric_rows],
                }
            )
        return out
    for cells in rows:
        lead, metrics = cells[: -len(spec.metrics)], cells[-len(spec.metrics) :]
        has_method = len(lead) == len(spec.attributes) + 1
        assert has_method or len(lead) == len(spec.attributes), f"{spec.name}: row {cells}"
        method, cite, venue = _method_parts(lead[0]) if has_method else (None, None, None)
        attributes = dict(zip((a.key for a in spec.attributes), lead[1:] if has_method else lead))
        out.append(
            {
                "method": method,
                "citation": cite,
                "venue": venue,
                "attributes": attributes,
                "metrics": [_mark(c) for c in metrics],
            }
        )
    return out


@pytest.mark.parametrize("name", list(TABLES))
def test_data_file_matches_the_paper(paper_tex, name):
    spec = TABLES[name]
    published = load_published(name)
    paper = _paper_cells(paper_tex, spec)
    assert len(published) == len(paper) == PAPER_ROW_COUNTS[name]
    for i, (row, cells) in enumerate(zip(published, paper)):
        where = f"{name} row {i} ({row.method})"
        if cells["method"] is not None:
            assert (row.method, row.citation, row.venue) == (cells["method"], cells["citation"], cells["venue"]), where
        for key, text in cells["attributes"].items():
            _check_attribute(spec, key, text, row.attributes[key], f"{where} {key}")
        assert [m.key for m in spec.metrics] == list(row.values)
        for metric, (text, _) in zip(spec.metrics, cells["metrics"]):
            _check_number(text, row.values[metric.key], metric.decimals, f"{where} {metric.key}")


@pytest.mark.parametrize("name", list(TABLES))
def test_recomputed_marks_match_the_paper(paper_tex, name):
    spec = TABLES[name]
    table = assemble_table(name)
    paper = _paper_cells(paper_tex, spec)
    deviations = {}
    for i, (row, cells) in enumerate(zip(table.published, paper)):
        for metric, (_, paper_mark) in zip(spec.metrics, cells["metrics"]):
            ours = table.rank(i, metric.key)
            if ours != paper_mark:
                deviations[(name, row.method, metric.key)] = (paper_mark, ours)
    assert deviations == {k: v for k, v in PAPER_MARK_DEVIATIONS.items() if k[0] == name}
    if not spec.marked_groups:
        assert not table.ranks and all(mark is None for cells in paper for _, mark in cells["metrics"])


def test_every_paper_table_is_in_the_catalog(paper_tex):
    labels = set(re.findall(r"\\begin\{table\*?\}.*?\\label\{([^}]*)\}", paper_tex, re.S))
    assert labels == {spec.label for spec in TABLES.values()}


def test_ablation_variants_are_unique_per_table():
    for name, spec in TABLES.items():
        variants = [r.variant for r in load_published(name)]
        if spec.variant_key is None:
            assert set(variants) == {None}
        else:
            assert len(set(variants)) == len(variants), name


def _broken_copy(tmp_path: Path, name: str, edit) -> Path:
    doc = json.loads(data_path(name).read_text(encoding="utf-8"))
    edit(doc)
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda d: d["rows"][1]["values"].__setitem__("pdms", "90.3"), "values.pdms"),
        (lambda d: d["rows"][1]["values"].pop("ep"), "values"),
        (lambda d: d["rows"][0].__setitem__("group", "vlm"), "group"),
        (lambda d: d["rows"][0]["attributes"].__setitem__("input", 3), "attributes.input"),
        (lambda d: d["rows"][0].__setitem__("variant", "full"), "variant"),
        (lambda d: d.__setitem__("table", "navsim-v2"), "table"),
    ],
)
def test_schema_errors_name_the_file_row_and_field(tmp_path, edit, field):
    path = _broken_copy(tmp_path, "navsim-v1", edit)
    with pytest.raises(InputError) as info:
        load_published("navsim-v1", path)
    assert info.value.path == str(path) and info.value.field == field


def test_the_full_model_rows_agree_across_tables():
    """The paper repeats its full model's (and BEVFusion's) numbers across tables; the data files must agree."""
    rows = {name: {r.variant or r.method: r.values for r in load_published(name)} for name in TABLES}
    navsim = rows["navsim-v1"]["Ours"]
    for name, key in (("abl-plan-loss", "full"), ("abl-backbone", "janus-1.5b"), ("abl-refine", "full")):
        assert rows[name][key] == navsim, name
    for name in ("abl-manner", "abl-interaction"):
        full = rows[name]["full"]
        assert (full["pdms"], full["epdms"]) == (navsim["pdms"], rows["navsim-v2"]["Ours"]["epdms"])
        assert (full["map"], full["nds"], full["miou"]) == (
            rows["nuscenes-det"]["Ours"]["test_map"],
            rows["nuscenes-det"]["Ours"]["test_nds"],
            rows["nuscenes-seg"]["Ours"]["mean"],
        )
    bevfusion = rows["abl-manner"]["bevfusion"]
    assert (bevfusion["map"], bevfusion["nds"], bevfusion["miou"]) == (
        rows["nuscenes-det"]["BEVFusion"]["test_map"],
        rows["nuscenes-det"]["BEVFusion"]["test_nds"],
        rows["nuscenes-seg"]["BEVFusion"]["mean"],
    )
