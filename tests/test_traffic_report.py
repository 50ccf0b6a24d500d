"""The traffic benchmark's report (experiments/traffic_benchmark.py --report-only) from hand-made rows."""

import json

from experiment_scripts import load_experiment


def _row(encounter: str, planner: str, extra: float) -> dict:
    return {"encounter": encounter, "planner": planner, "n_aircraft": 2, "los_pairs": 0,
            "closest_approach_nm": 6.0, "all_arrived": True, "n_arrived": 2, "mean_delay_min": 0.0,
            "max_delay_min": 0.0, "mean_extra_path": extra, "max_extra_path": extra, "envelope_violation": 0.0,
            "max_turn_rate_deg_min": 0.0, "max_bank_deg": 0.0, "wall_time_s": 1.0, "max_time_ratio": 1.0}


def test_a_resolver_flown_on_a_subset_keeps_the_others_whole_and_gets_a_common_table(tmp_path):
    bench = load_experiment("traffic_benchmark")
    names = [f"traffic-2-s{s}" for s in (1000, 1001, 1002)]
    rows = [_row(n, "nftorch", 0.01 * (k + 1)) for k, n in enumerate(names)] + [_row(names[0], "paper", 0.5)]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert bench.main(["--report-only", "--planners", "nftorch,paper", "--sizes", "2", "--seeds-per-size", "3",
                       "--rings", "", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["summary"]["nftorch"]["encounters"] == 3  # not cut to the paper preset's one
    assert summary["summary"]["paper"]["encounters"] == 1
    common = summary["summary_common"]
    assert common["nftorch"]["encounters"] == common["paper"]["encounters"] == 1
    assert abs(common["nftorch"]["extra_median"] - 0.01) < 1e-12
    md = (tmp_path / "table.md").read_text()
    assert "## On the 1 encounters every resolver has flown" in md


def test_resolvers_on_the_same_encounters_get_one_table(tmp_path):
    bench = load_experiment("traffic_benchmark")
    names = [f"traffic-2-s{s}" for s in (1000, 1001)]
    rows = [_row(n, p, 0.01) for n in names for p in ("nftorch", "paper")]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert bench.main(["--report-only", "--planners", "nftorch,paper", "--sizes", "2", "--seeds-per-size", "2",
                       "--rings", "", "--out", str(tmp_path)]) == 0
    assert "every resolver has flown" not in (tmp_path / "table.md").read_text()


def test_a_time_ratio_backfilled_from_a_track_is_kept_in_the_rows(tmp_path):
    import numpy as np

    bench = load_experiment("traffic_benchmark")
    legacy = _row("traffic-2-s1000", "nftorch", 0.01)
    del legacy["max_time_ratio"]  # a row written before the field existed
    (tmp_path / "results.jsonl").write_text(json.dumps(legacy) + "\n")
    track = tmp_path / "tracks" / "nftorch" / "traffic-2-s1000.npz"
    track.parent.mkdir(parents=True)
    active = np.ones((2, 61), dtype=bool)
    active[:, 40:] = False  # both home at minute 40
    np.savez_compressed(track, positions_nm=np.zeros((2, 61, 2), np.float32), active=active)
    args = ["--report-only", "--planners", "nftorch", "--sizes", "2", "--seeds-per-size", "1", "--rings", "",
            "--out", str(tmp_path)]
    assert bench.main(args) == 0
    kept = json.loads((tmp_path / "results.jsonl").read_text().splitlines()[0])
    assert kept["time_ratio_from_track"] and kept["max_time_ratio"] > 0
    track.unlink()  # another machine, without the tracks: the ratio is still there
    assert bench.main(args) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["summary"]["nftorch"]["max_time_ratio"] == kept["max_time_ratio"]


def test_a_report_without_tracks_leaves_the_track_figure_alone(tmp_path):
    bench = load_experiment("traffic_benchmark")
    (tmp_path / "results.jsonl").write_text(json.dumps(_row("traffic-2-s1000", "nftorch", 0.01)) + "\n")
    figure = tmp_path / "tracks_nftorch.png"
    figure.write_bytes(b"the committed figure")
    assert bench.main(["--report-only", "--planners", "nftorch", "--sizes", "2", "--seeds-per-size", "1",
                       "--rings", "", "--out", str(tmp_path)]) == 0
    assert figure.read_bytes() == b"the committed figure"


def test_the_track_figure_needs_only_the_tracks_it_shows(tmp_path, capsys):
    import numpy as np

    bench = load_experiment("traffic_benchmark")
    names = [f"traffic-2-s{s}" for s in (1000, 1001, 1002)]
    rows = [_row(n, "nftorch", extra) for n, extra in zip(names, (0.01, 0.03, 0.02))]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    columns = bench.featured(rows)
    assert [(n, t["encounter"], w["encounter"]) for n, t, w in columns] == [(2, names[2], names[1])]
    figure = tmp_path / "tracks_nftorch.png"
    figure.write_bytes(b"the committed figure")
    args = ["--report-only", "--planners", "nftorch", "--sizes", "2", "--seeds-per-size", "3", "--rings", "",
            "--out", str(tmp_path)]
    for name in names[1:]:  # the typical and the worst encounter; none of names[0]
        track = tmp_path / "tracks" / "nftorch" / f"{name}.npz"
        track.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(track, positions_nm=np.zeros((2, 61, 2), np.float32), active=np.ones((2, 61), bool))
        assert bench.main(args) == 0
        if name == names[1]:  # the typical one is still missing: named, and the figure kept
            assert figure.read_bytes() == b"the committed figure"
            assert names[2] in capsys.readouterr().out
    assert figure.read_bytes().startswith(b"\x89PNG")


def test_a_track_of_another_run_than_its_row_is_named_in_the_title(tmp_path):
    import numpy as np

    bench = load_experiment("traffic_benchmark")
    row = _row("traffic-2-s1000", "nftorch", 0.0603)
    track = tmp_path / "t.npz"
    np.savez_compressed(track, positions_nm=np.zeros((2, 3, 2), np.float32), active=np.ones((2, 3), bool))
    assert bench._rerun_note(track, row) == ""  # a track that does not say (written before the field)
    np.savez_compressed(track, positions_nm=np.zeros((2, 3, 2), np.float32), active=np.ones((2, 3), bool),
                        mean_extra_path=0.0603)
    assert bench._rerun_note(track, row) == ""
    np.savez_compressed(track, positions_nm=np.zeros((2, 3, 2), np.float32), active=np.ones((2, 3), bool),
                        mean_extra_path=0.0459)
    assert "a rerun, 4.6% extra" in bench._rerun_note(track, row)


def test_recorded_snapshots_are_read_from_the_manifest_and_reported_apart(tmp_path):
    bench = load_experiment("traffic_benchmark")
    folder = tmp_path / "recorded"
    folder.mkdir()
    scenario = {"name": "rec-1000Z", "workspace_radius_nm": 300.0, "aircraft": [
        {"id": f"A{k}", "x_nm": 10.0 * k, "y_nm": 0.0, "heading_deg": 90.0, "speed_kt": 450.0,
         "dest_x_nm": 10.0 * k + 60.0, "dest_y_nm": 0.0} for k in range(7)]}
    (folder / "rec-1000Z.json").write_text(json.dumps(scenario))
    (folder / "manifest.json").write_text(json.dumps({"source": "sample", "at": "all", "names": ["rec-1000Z"]}))
    assert bench.scenario_source("rec-1000Z", tmp_path) == str(folder / "rec-1000Z.json")
    assert bench.scenario_source("traffic-2-s1000", tmp_path) == "traffic-2-s1000"
    recorded = {**_row("rec-1000Z", "nftorch", 0.02), "n_aircraft": 7, "n_arrived": 7}
    rows = [_row("traffic-2-s1000", "nftorch", 0.01), recorded]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert bench.main(["--report-only", "--planners", "nftorch", "--sizes", "2", "--seeds-per-size", "1",
                       "--rings", "", "--recorded", "sample", "--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["summary"]["nftorch"]["encounters"] == 2
    md = (tmp_path / "table.md").read_text()
    recorded_table = md.split("## Recorded snapshots")[1].split("##")[0]
    assert "| nftorch | 1 |" in recorded_table
    by_size = md.split("## By aircraft count")[1]
    assert "| 2 |" in by_size and "| 7 |" not in by_size  # the recorded snapshot is not an N of the family


def test_recorded_traffic_by_level_joins_the_benchmark_and_the_flattened_snapshots_are_reported_apart(tmp_path):
    bench = load_experiment("traffic_benchmark")
    scenario = {"name": "rec-1000Z", "workspace_radius_nm": 300.0, "aircraft": [
        {"id": f"A{k}", "x_nm": 10.0 * k, "y_nm": 0.0, "heading_deg": 90.0, "speed_kt": 450.0,
         "dest_x_nm": 10.0 * k + 60.0, "dest_y_nm": 0.0} for k in range(3)]}
    for folder, key in ((tmp_path / "recorded", {}), (tmp_path / "recorded" / "fl350", {"layer": [350, 350]})):
        folder.mkdir(parents=True)
        (folder / "rec-1000Z.json").write_text(json.dumps(scenario))
        (folder / "manifest.json").write_text(json.dumps({"source": "sample", "at": "all", **key,
                                                          "names": ["rec-1000Z"]}))
    level = bench.level_name(350, "rec-1000Z")
    assert bench.level_of(level) == 350 and bench.level_of("rec-1000Z") is None
    assert bench.is_flattened("rec-1000Z") and not bench.is_flattened(level)
    assert not bench.is_flattened("traffic-2-s1000")
    assert bench.scenario_source(level, tmp_path) == str(tmp_path / "recorded" / "fl350" / "rec-1000Z.json")
    rows = [_row("traffic-2-s1000", "nftorch", 0.01), {**_row(level, "nftorch", 0.0), "n_aircraft": 3},
            {**_row("rec-1000Z", "nftorch", 0.02), "n_aircraft": 3, "max_time_ratio": 1.41}]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert bench.main(["--report-only", "--planners", "nftorch", "--sizes", "2", "--seeds-per-size", "1",
                       "--rings", "", "--recorded", "sample", "--recorded-levels", "350,360",
                       "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    headline = summary["summary"]["nftorch"]
    assert headline["encounters"] == 2 and headline["max_time_ratio"] == 1.0  # synthetic + by level
    families = summary["summary_families"]
    assert {f: families[f]["nftorch"]["encounters"] for f in families} == {
        "synthetic": 1, "recorded_by_level": 1, "recorded_flattened": 1}
    md = (tmp_path / "table.md").read_text()
    first = md.split("##")[0]
    assert "| nftorch | 2 |" in first and "1.00 (0)" in first
    assert "| nftorch | 1 |" in md.split("## Recorded traffic by flight level")[1].split("##")[0]
    assert "1.41 (1)" in md.split("## Recorded snapshots, flattened")[1].split("##")[0]
