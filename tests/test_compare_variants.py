"""experiments/compare_variants.py: rows of two variants paired by encounter, per group."""

from __future__ import annotations

import json

import pytest

from experiment_scripts import load_experiment

cv = load_experiment("compare_variants")


def _row(encounter, planner="nftorch", los=0, closest=6.0, extra=0.01, fallback=0, plan=1.0, **kw):
    return {"encounter": encounter, "planner": planner, "los_pairs": los, "closest_approach_nm": closest,
            "mean_extra_path": extra, "fallback_steps": fallback, "plan_time_per_step_s": plan, "all_arrived": True,
            "max_envelope_excess_kt": 0.0, "max_accel_kt_s": 1.0, "max_bank_ratio": 1.0, **kw}


def _write(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def test_the_variants_are_paired_by_encounter_and_grouped_by_size(tmp_path, capsys):
    base = _write(tmp_path / "a.jsonl", [
        _row("traffic-40-s1", extra=0.010), _row("traffic-40-s2", extra=0.020, los=2, closest=4.5, fallback=3),
        _row("traffic-40-s3", extra=0.030), _row("traffic-40-s4", extra=0.020), _row("ring-48", extra=0.08, plan=3.0),
        _row("traffic-40-s1", planner="mvp-openap", extra=0.001, los=1),
        _row("traffic-40-s2", planner="mvp-openap", extra=0.003)])
    variant = _write(tmp_path / "b.jsonl", [
        _row("traffic-40-s1", extra=0.006), _row("traffic-40-s2", extra=0.010),
        _row("traffic-40-s3", extra=0.040, max_accel_kt_s=1.5), _row("traffic-40-s4", extra=0.020),  # a tie
        _row("ring-48", extra=0.07, plan=2.0),
        _row("traffic-50-s9", extra=0.5)])  # not in the base: left out
    out = tmp_path / "t.md"
    assert cv.main(["--base", str(base), "--variants", str(variant), "--names", "old,new", "--out", str(out)]) == 0
    lines = {line.split(" | ")[0].strip("| "): line for line in out.read_text().splitlines() if line.startswith("| ")}
    t40 = lines["traffic-40"].split(" | ")
    assert t40[1] == "4"
    assert t40[2] == "1 / 0 (ref 1)"  # encounters with a loss: base, variant (reference on the same encounters)
    assert t40[3] == "4.50 / 6.00"
    assert t40[4] == "2.00 / 1.90 (ref 0.20)"  # mean extra path in %
    assert t40[5] == "2 / 1"  # the variant lower in s1 and s2, higher in s3, a tie in s4
    assert t40[6] == "3 / 0"
    assert t40[8].startswith("yes / **no**")  # s3's 1.5 kt/s is beyond the limit
    assert "traffic-50" not in lines
    ring = lines["ring-48"].split(" | ")
    assert ring[4] == "8.00 / 7.00" and ring[7] == "3.00 / 2.00"
    assert "old / new" in capsys.readouterr().out


def test_a_base_without_the_planners_rows_is_refused(tmp_path):
    base = _write(tmp_path / "a.jsonl", [_row("traffic-40-s1", planner="mvp")])
    with pytest.raises(SystemExit):
        cv.main(["--base", str(base), "--variants", str(base)])
    with pytest.raises(SystemExit):
        cv.main(["--base", str(base), "--variants", str(tmp_path / "missing.jsonl")])
