"""The reading of experiments/recorded_levels.py (flattened snapshots against one flight level at a time)
from hand-made rows."""

import pytest
from experiment_scripts import load_experiment


def _run(level: int, way: str, los: int, closest: float, aircraft: list[tuple]) -> dict:
    return {"snapshot": "switzerland-20180801T1200Z", "level": level, "way": way, "n_aircraft": len(aircraft),
            "los_pairs": los, "closest_nm": closest, "all_arrived": all(a[1] for a in aircraft),
            "aircraft": [{"id": i, "arrived": arrived, "time_ratio": ratio, "extra_path": extra}
                         for i, arrived, ratio, extra in aircraft]}


def test_an_hour_is_the_union_of_its_levels():
    mod = load_experiment("recorded_levels")
    rows = [_run(340, "nftorch", 0, 12.0, [("A", True, 1.05, 0.01), ("B", True, None, 0.03)]),
            _run(370, "nftorch", 1, 4.5, [("C", True, 1.42, 0.05), ("D", False, None, None)]),
            _run(370, "straight", 0, 3.0, [("C", True, 1.0, 0.0)])]
    hour = mod.by_hour(rows, "nftorch")["12:00"]
    assert hour["n_aircraft"] == 4 and hour["not_home"] == 1
    assert hour["los_pairs"] == 1 and hour["closest_nm"] == 4.5
    assert hour["max_time_ratio"] == 1.42  # the worst aircraft of any level
    assert hour["mean_extra_path"] == pytest.approx(0.03)  # over the aircraft of every level that have one
    assert mod.by_hour(rows, "straight")["12:00"]["n_aircraft"] == 1


def test_the_census_counts_pairs_at_least_the_threshold_apart():
    mod = load_experiment("recorded_levels")
    census = [{"snapshot": "s1", "way": "straight", "vertical_ft": 975.0},
              {"snapshot": "s1", "way": "straight", "vertical_ft": 50.0},
              {"snapshot": "s2", "way": "straight", "vertical_ft": 3000.0},
              {"snapshot": "s2", "way": "field alone", "vertical_ft": 0.0}]
    assert mod.census_summary(census, "straight", 900.0) == (3, 2, 2)
    assert mod.census_summary(census, "field alone", 900.0) == (1, 0, 1)


def test_snapshot_names_give_their_time_and_anything_else_is_refused():
    mod = load_experiment("recorded_levels")
    assert mod.snapshot_time("switzerland-20180801T1200Z") == "2018-08-01T12:00"
    assert mod.hour_of("my-recording-20190302T0730Z") == "07:30"
    with pytest.raises(SystemExit, match="not a snapshot name"):
        mod.snapshot_time("traffic-10-s1000")


def test_the_flattened_benchmark_rows_are_read_by_hour_and_the_benchmark_s_level_rows_left_out(tmp_path):
    import json

    mod = load_experiment("recorded_levels")
    rows = [{"encounter": "switzerland-20180801T1200Z", "planner": "nftorch", "max_time_ratio": 1.41},
            {"encounter": "fl340/switzerland-20180801T1200Z", "planner": "nftorch", "max_time_ratio": 1.08},
            {"encounter": "switzerland-20180801T1200Z", "planner": "mvp", "max_time_ratio": 5.79},
            {"encounter": "traffic-2-s1000", "planner": "nftorch", "max_time_ratio": 1.0}]
    path = tmp_path / "results.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert {h: r["max_time_ratio"] for h, r in mod.benchmark_rows(path).items()} == {"12:00": 1.41}
