"""One number formatter and one markdown-table writer (nftorch.tables), used by the command line, the
campaign report, the benchmark and the experiments; no other place writes a table by hand."""

from __future__ import annotations

import importlib
import math
import re
from pathlib import Path

import pytest

from experiment_scripts import load_experiment
from nftorch import cli, tables

REPO = Path(__file__).resolve().parents[1]
report = importlib.import_module("nftorch.campaign.report")  # the package exports a function of that name


def test_fmt():
    assert tables.fmt(3.14159) == "3.1" and tables.fmt(3.14159, ".3f") == "3.142" and tables.fmt(7, "d") == "7"
    for missing in (None, math.nan, math.inf, -math.inf):
        assert tables.fmt(missing) == "n/a" and tables.fmt(missing, ".2f", "-") == "-"


def test_markdown_table_as_written():
    assert tables.markdown_table(["a", "b|c"], [[1, "x\ny"], ["", 2.5]]) == (
        "| a | b\\|c |\n|---|---|\n| 1 | x y |\n|  | 2.5 |")
    assert tables.markdown_table(["name", "s"], [["x", "0.1"]], align=["", "right"]) == (
        "| name | s |\n|---|---:|\n| x | 0.1 |")
    with pytest.raises(ValueError, match="2 alignments for 3 columns"):
        tables.markdown_table(["a", "b", "c"], [], align=["", "right"])


def test_everyone_uses_the_one_formatter_and_writer():
    common = load_experiment("common")
    assert cli._fmt is tables.fmt and common.fmt is tables.fmt and report.fmt is tables.fmt
    assert common.markdown_table is tables.markdown_table and report.markdown_table is tables.markdown_table


def test_no_table_is_written_by_hand():
    """A separator row or a ``" | ".join`` outside nftorch/tables.py is a second table writer."""
    hand = re.compile(r"""["']\|-{3}|["'] \| ["']\.join""")
    sources = sorted((REPO / "nftorch").rglob("*.py")) + sorted((REPO / "experiments").glob("*.py"))
    found = [f"{p.relative_to(REPO)}:{i}" for p in sources if p.name != "tables.py"
             for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1) if hand.search(line)]
    assert not found, found


def test_campaign_report_tables():
    doc = report.summarize([], [], None)
    md = report.format_markdown(doc)
    assert "| quantity | mean | p50 | p90 | p95 | p99 | max |\n|---|---|---|---|---|---|---|\n" \
           "| mean delay (min) | n/a |  |  |  |  |  |" in md
    rows = [{"id": "e1", "n_aircraft": 3, "los_pairs": 0, "closest_approach_nm": 6.0, "all_arrived": True,
             "max_delay_min": 1.25, "mean_delay_min": 1.0, "max_extra_path": 0.0125, "mean_extra_path": 0.01,
             "trajectory": None}]
    md = report.format_markdown(report.summarize(rows, [], None))
    assert "| 3 | 1 | 0 | 0 | 1.00 | 1.25 | 1.00 | 1.25 |" in md
    assert "| e1 | 3 | 0 | 6.00 | True | 1.25 | 1.25 |  |" in md
