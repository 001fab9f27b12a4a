"""``cmmi-bench table NAME``: every table in every format, published rows complete."""

from __future__ import annotations

import csv
import io
import json
import re
import shutil
import subprocess

import pytest
import typer
from typer.testing import CliRunner

from cmmi_bench.cli.common import OutputFormat
from cmmi_bench.cli.table import table as table_command
from cmmi_bench.core.errors import InputError
from cmmi_bench.paper.catalog import TABLES
from cmmi_bench.paper.published import load_published

app = typer.Typer()
app.command()(table_command)
runner = CliRunner()


def run_table(*args: str) -> str:
    result = runner.invoke(app, list(args), catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.stdout


def _unescaped(text: str, char: str) -> int:
    return len(re.findall(r"(?<!\\)" + re.escape(char), text))


def check_latex(text: str, n_columns: int, n_rows: int) -> None:
    """booktabs structure: one tabular with n_columns, rules in order, every row n_columns cells, braces balanced."""
    assert text.startswith(r"\begin{table}") and text.rstrip().endswith(r"\end{table}")
    spec = re.search(r"\\begin\{tabular\}\{([lcr]+)\}", text)
    assert spec and len(spec.group(1)) == n_columns
    assert text.index(r"\toprule") < text.index(r"\midrule") < text.index(r"\bottomrule")
    body = text[text.index(r"\toprule") : text.index(r"\bottomrule")]
    rows = [r.strip() for r in body.split("\\\\") if _unescaped(r, "&")]
    assert all(_unescaped(r, "&") == n_columns - 1 for r in rows), rows
    assert len(rows) == n_rows + 1  # the header
    assert _unescaped(text, "{") == _unescaped(text, "}")


def compile_latex(text: str, tmp_path) -> None:
    """Compile with pdflatex when one is installed (the structure check runs either way)."""
    engine = shutil.which("pdflatex")
    if engine is None:
        return
    doc = "\\documentclass{article}\n\\usepackage{booktabs,pifont}\n\\begin{document}\n" + text + "\n\\end{document}\n"
    (tmp_path / "t.tex").write_text(doc, encoding="utf-8")
    proc = subprocess.run(
        [engine, "-interaction=nonstopmode", "-halt-on-error", "t.tex"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout[-2000:]


@pytest.mark.parametrize("name", list(TABLES))
def test_every_format(name, tmp_path):
    spec = TABLES[name]
    published = load_published(name)
    methods = [r.method for r in published]
    n_columns = 1 + len(spec.attributes) + len(spec.metrics)

    tidy = json.loads(run_table(name, "--format", "json"))
    assert [r["method"] for r in tidy["rows"]] == methods
    for row, pub in zip(tidy["rows"], published):
        assert {m.key: row[m.key] for m in spec.metrics} == pub.values and row["source"] == "paper"

    rows = list(csv.DictReader(io.StringIO(run_table(name, "--format", "csv"))))
    assert [r["method"] for r in rows] == methods
    assert [float(r[spec.metrics[-1].key]) if r[spec.metrics[-1].key] else None for r in rows] == [
        p.values[spec.metrics[-1].key] for p in published
    ]

    markdown = run_table(name, "--format", "markdown")
    table_lines = [line for line in markdown.splitlines() if line.startswith("|")]
    width = len(spec.metrics) + len(spec.attributes) + 1 if not spec.transposed else len(published) + 1
    assert all(_unescaped(line, "|") == width + 1 for line in table_lines), table_lines
    assert table_lines[1] == "|" + "---|" * width

    latex = run_table(name, "--format", "latex")
    if spec.transposed:
        check_latex(latex, len(published) + 1, len(spec.attributes) + len(spec.metrics))
    else:
        check_latex(latex, n_columns, len(published))
        for group in spec.groups:
            if group.heading:
                assert f"\\multicolumn{{{n_columns}}}{{c}}{{\\textbf{{\\emph{{{group.heading}}}}}}} \\\\" in latex
    compile_latex(latex, tmp_path)

    rich = run_table(name)
    assert spec.title.split()[0] in rich


def test_marks_reach_every_format():
    """Ours' 92.2 PDMS is the best VLA-based result, WAM-Flow's 90.3 the second."""
    latex = run_table("navsim-v1", "--format", "latex")
    assert r"\textbf{92.2}" in latex and r"\underline{90.3}" in latex
    assert r"\textbf{90.3}" not in latex and r"\underline{90.3}" in latex
    assert (
        "GoalFlow~\\cite{xing2025goalflow}~[CVPR2025] & - & - & 3×Cam + LiDAR & 98.4 & 98.3 & 94.6 & 100 & 85.0 & 90.3"
        in latex
    )
    markdown = run_table("navsim-v1", "--format", "markdown")
    assert "**92.2**" in markdown and "<ins>90.3</ins>" in markdown
    assert "| *VLA-Based End-to-End Manner* |" in markdown


def test_transposed_tables_print_methods_as_columns():
    markdown = run_table("nuscenes-seg", "--format", "markdown").splitlines()
    assert markdown[2] == "| Method | PointPillars | CenterPoint | MVP | BEVFusion | Ours |"
    assert "| Walkway ↑ | 53.1 | 57.5 | 57.0 | <ins>67.6</ins> | **82.1** |" in markdown


def test_unknown_table_is_refused():
    with pytest.raises(InputError, match="navsim-v1"):
        runner.invoke(app, ["navsim-v3"], catch_exceptions=False)


def test_render_keeps_plain_callers_working(capsys):
    from cmmi_bench.cli.render import render_table

    render_table("t", ["metric", "value"], [("pdms", 81.9), ("x", None)], OutputFormat.latex)
    out = capsys.readouterr().out
    assert "pdms & 81.9" in out and r"\begin{tabular}{ll}" in out
