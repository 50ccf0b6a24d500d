"""The traffic benchmark's report (experiments/traffic_benchmark.py --report-only) from hand-made rows."""

import json

import pytest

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


# ---------------------------------------------------------------- issue 33: fuel, flyable MVP, the density family
def _dense_row(encounter: str, planner: str, closest: float, **fields) -> dict:
    n = int(encounter.split("-")[1])
    return {**_row(encounter, planner, 0.02), "n_aircraft": n, "n_arrived": n,
            "los_pairs": 3 if closest < 5.0 else 0, "closest_approach_nm": closest, **fields}


def _write(tmp_path, rows) -> None:
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))


def _dense_report(bench, tmp_path, planners: str) -> str:
    assert bench.main(["--report-only", "--family", "dense", "--planners", planners, "--sizes", "", "--rings", "",
                       "--recorded", "", "--dense-sizes", "40,50", "--dense-seeds-per-size", "2",
                       "--dense-rings", "40", "--out", str(tmp_path)]) == 0
    return (tmp_path / "table.md").read_text()


def _line(md: str, *cells: str) -> str:
    """The one table line of ``md`` that starts with ``cells``."""
    start = "| " + " | ".join(cells) + " |"
    found = [line for line in md.splitlines() if line.startswith(start)]
    assert len(found) == 1, (start, found)
    return found[0]


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def test_intrusion_severity_is_the_depth_into_5_nm_and_zero_outside():
    bench = load_experiment("traffic_benchmark")
    assert [bench.intrusion_severity(c) for c in (7.0, 5.0, 4.0, 0.0)] == [0.0, 0.0, 0.2, 1.0]
    rows = [_dense_row(f"traffic-40-s700{k}", "nftorch", c) for k, c in enumerate((6.0, 4.0, 2.5))]
    a = bench.aggregate(rows)
    assert abs(a["severity_mean"] - (0.0 + 0.2 + 0.5) / 3) < 1e-12 and abs(a["severity_max"] - 0.5) < 1e-12
    assert a["closest_median_nm"] == 4.0 and a["los_encounters"] == 2 and a["los_pairs"] == 6


def test_the_density_family_gets_its_own_table_grouped_by_n_with_the_targets(tmp_path):
    bench = load_experiment("traffic_benchmark")
    audit = {"max_accel_kt_s": 0.97, "max_bank_ratio": 0.81, "max_envelope_excess_kt": 60.0}
    rows = [_dense_row("traffic-40-s7000", "nftorch", 4.0, plan_time_per_step_s=2.0, fallback_steps=1),
            _dense_row("traffic-40-s7001", "nftorch", 5.5, plan_time_per_step_s=4.0, fallback_steps=0),
            _dense_row("traffic-50-s7000", "nftorch", 5.2, plan_time_per_step_s=3.0, fallback_steps=2),
            _dense_row("ring-40", "nftorch", 5.1, plan_time_per_step_s=5.0, fallback_steps=0),
            _dense_row("traffic-40-s7000", "mvp-openap", 5.0, **audit),
            _dense_row("traffic-40-s7001", "mvp-openap", 5.0, **audit),
            _dense_row("traffic-50-s7000", "mvp-openap", 3.0, **audit),
            _dense_row("traffic-40-s1000", "nftorch", 1.0)]  # a benchmark encounter: not in the family
    _write(tmp_path, rows)
    md = _dense_report(bench, tmp_path, "nftorch,mvp-openap")
    dense = md.split("## Density family")[1]
    assert "## By aircraft count" not in md  # no benchmark rows: no benchmark tables
    assert _line(dense, "traffic-40", "nftorch", "1 / 2", "3", "4.00 / 4.75", "0.100 / 0.200")
    assert _line(dense, "traffic-50", "nftorch", "0 / 1")
    assert _line(dense, "ring-40", "nftorch", "0 / 1")  # a ring is its own group, not traffic-40
    assert _line(dense, "traffic-40", "mvp-openap", "0 / 2").endswith("| 0.97 | 0.81 | 60.0 |")
    assert "| 3.00 | 1 |" in _line(dense, "traffic-40", "nftorch")  # plan time median, fallback steps
    assert "- traffic-40: nftorch 1 of 2; on the 2 both flew, nftorch 1, mvp-openap 0: not met (a loss at N <= 60, " \
           "more than mvp-openap)" in dense
    assert "- traffic-50: nftorch 0 of 1; on the 1 both flew, nftorch 0, mvp-openap 1: met" in dense
    assert "- ring-40: nftorch 0 of 1: open (no mvp-openap rows to compare)" in dense
    summary = json.loads((tmp_path / "summary.json").read_text())["summary_dense"]
    assert {g: {p: a["encounters"] for p, a in by.items()} for g, by in summary.items()} == {
        "traffic-40": {"nftorch": 2, "mvp-openap": 2}, "traffic-50": {"nftorch": 1, "mvp-openap": 1},
        "ring-40": {"nftorch": 1}}
    assert (tmp_path / "dense.png").read_bytes()[:4] == b"\x89PNG"
    assert not (tmp_path / "extra_path_delay.png").exists()  # the benchmark's figures are left alone


def test_the_tables_say_which_mvp_row_is_flyable(tmp_path):
    bench = load_experiment("traffic_benchmark")
    rows = [_row("traffic-2-s1000", p, 0.01) for p in ("mvp", "mvp-openap")]  # rows without a vehicle field
    _write(tmp_path, rows)
    assert bench.main(["--report-only", "--planners", "mvp,mvp-openap", "--sizes", "2", "--seeds-per-size", "1",
                       "--rings", "", "--recorded", "", "--dense-sizes", "", "--dense-rings", "",
                       "--out", str(tmp_path)]) == 0
    md = (tmp_path / "table.md").read_text()
    assert _line(md, "mvp", "1").endswith("| not flyable: no performance model |")
    assert _line(md, "mvp-openap", "1").endswith("| flyable: OpenAP A321 |")
    assert "`mvp` (BlueSky `PERF ENVELOPE`" in md and "`mvp-openap` (BlueSky `PERF OPENAP`" in md
    assert bench.MVP_PERF == {"mvp": "ENVELOPE", "mvp-openap": "OPENAP"}


def test_rows_from_before_the_fuel_and_audit_fields_show_blanks(tmp_path):
    from pathlib import Path

    bench = load_experiment("traffic_benchmark")
    committed = Path(__file__).resolve().parents[1] / "experiments" / "results" / "traffic" / "results.jsonl"
    new_fields = ("mean_extra_fuel_fraction", "max_extra_fuel_fraction", "total_extra_fuel_kg", "fuel_type",
                  "fuel_altitude_ft", "max_accel_kt_s", "max_bank_ratio", "max_envelope_excess_kt", "vehicle")
    old = [{k: v for k, v in r.items() if k not in new_fields} for r in bench.load_rows(committed)  # as written before
           if r["encounter"] in ("traffic-2-s1000", "ring-24") and r["planner"] in ("nftorch", "mvp")]
    assert len(old) == 4
    ring = next(r for r in old if r["encounter"] == "ring-24" and r["planner"] == "nftorch")
    fuelled = {**_row("traffic-2-s1001", "nftorch", 0.01), "mean_extra_fuel_fraction": 0.004,
               "total_extra_fuel_kg": 12.0, "fuel_type": "A321", "fuel_altitude_ft": 33000.0}
    _write(tmp_path, old + [fuelled])
    assert bench.main(["--report-only", "--planners", "nftorch,mvp", "--sizes", "2", "--seeds-per-size", "2",
                       "--rings", "24", "--recorded", "", "--dense-sizes", "", "--dense-rings", "24",
                       "--out", str(tmp_path)]) == 0
    md = (tmp_path / "table.md").read_text()
    first = md.split("##")[0]
    column = _cells(_line(first, "resolver")).index("extra fuel mean / total")
    assert _cells(_line(first, "mvp", "2"))[column] == ""  # old rows: blank
    assert _cells(_line(first, "nftorch", "3"))[column] == "0.40% / 12 kg (1 enc.)"  # one of the three has fuel
    assert "A321 at FL330" in md
    dense = md.split("## Density family")[1]
    assert _line(dense, "ring-24", "nftorch", "0 / 1").endswith(  # no fuel, no audit
        f"|  | {ring['plan_time_per_step_s']:.2f} | {ring['fallback_steps']} |  |  |  |")
    summary = json.loads((tmp_path / "summary.json").read_text())["summary"]["mvp"]
    assert summary["fuel_encounters"] == 0 and summary["audit_encounters"] == 0


def test_fuel_is_taken_for_the_bluesky_mappings_type_and_level_whoever_flew():
    import dataclasses

    pytest.importorskip("openap")
    from nftorch import resolve_scenario
    from nftorch.baseline import fly_straight
    from nftorch.metrics import fuel_summary

    bench = load_experiment("traffic_benchmark")
    scenario = resolve_scenario("paper3")
    traj = fly_straight(scenario, max_minutes=30.0)  # nobody home yet: a total over no aircraft
    home = fly_straight(scenario, max_minutes=120.0)
    fields = bench.fuel_fields(home, scenario)
    assert fields["fuel_type"] == "A321" and fields["fuel_altitude_ft"] == 33000.0
    a321 = dataclasses.replace(scenario, aircraft=tuple(dataclasses.replace(a, type="A321") for a in scenario.aircraft))
    want = fuel_summary(home, a321, altitude_ft=33000.0)
    assert fields["total_extra_fuel_kg"] == want.total_extra_fuel_kg
    assert fields["mean_extra_fuel_fraction"] == want.mean_extra_fuel_fraction
    default = fuel_summary(home, scenario)  # the A320 at FL350 would give other numbers
    assert abs(default.total_extra_fuel_kg - want.total_extra_fuel_kg) > 1e-9
    assert bench.fuel_fields(traj, scenario)["total_extra_fuel_kg"] is None


def test_quick_keeps_the_options_given_and_the_dense_family_flies_n_40():
    bench = load_experiment("traffic_benchmark")
    common = load_experiment("common")

    def quick(*argv):
        return bench.quick_budget(common.parse_args(bench.Args, list(argv)), list(argv))

    plain = quick("--quick")
    assert plain.dense_sizes == "" and plain.sizes == "2,3" and "mvp" not in plain.planners.split(",")
    dense = quick("--quick", "--family", "dense")
    assert (dense.dense_sizes, dense.dense_seeds_per_size, dense.dense_rings, dense.max_minutes) == ("40", 1, "", 30.0)
    given = quick("--quick", "--family", "dense", "--planners", "nftorch,mvp-openap", "--max-minutes", "90")
    assert given.planners == "nftorch,mvp-openap" and given.max_minutes == 90.0 and given.samples == 16


@pytest.mark.slow
def test_a_quick_run_of_the_density_family_writes_its_table(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    out = tmp_path / "dense"
    proc = subprocess.run([sys.executable, "experiments/traffic_benchmark.py", "--quick", "--family", "dense",
                           "--planners", "nftorch", "--out", str(out)], cwd=repo, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    md = (out / "table.md").read_text()
    assert "## Density family" in md and "| traffic-40 | nftorch | " in md and "## By aircraft count" not in md
    row = json.loads((out / "results.jsonl").read_text().splitlines()[0])
    assert row["encounter"] == "traffic-40-s7000" and row["vehicle"].startswith("nftorch: envelope")
    assert {"max_accel_kt_s", "max_bank_ratio", "max_envelope_excess_kt", "total_extra_fuel_kg"} <= set(row)
    assert (out / "dense.png").read_bytes()[:4] == b"\x89PNG"


def _flow_row(encounter: str, planner: str, conflicts: int, losses: int, extra: float, events=()) -> dict:
    row = _row(encounter, planner, extra)
    row["sector"] = {"conflicts": conflicts, "losses": losses, "flight_hours": 10.0,
                     "conflicts_per_hour": conflicts / 10.0, "losses_per_hour": losses / 10.0,
                     "ipr": (conflicts - losses) / conflicts if conflicts else None, "severity_mean": None,
                     "severity_max": None, "window_min": [30.0, 210.0], "interval_min": 0.1, "lookahead_min": 5.0,
                     "losses_non_cooperative": sum(e["both_non_cooperative"] for e in events),
                     "los_events": list(events)}
    return row


def test_the_flows_block_pools_rates_over_flight_hours_and_takes_dep_against_the_unresolved_flows(tmp_path):
    bench = load_experiment("traffic_benchmark")
    f1, f2 = "flow-5-s100", "flow-5-s101"
    loss = {"pair": ["F1", "F2"], "severity": 0.2, "both_non_cooperative": False}
    rows = [_flow_row(f1, "straight", 10, 8, 0.0), _flow_row(f2, "straight", 30, 20, 0.0),
            _flow_row(f1, "nftorch", 12, 0, 0.010), _flow_row(f2, "nftorch", 28, 1, 0.012, [loss]),
            _flow_row(f1, "mvp-openap", 20, 1, 0.004, [loss]), _flow_row(f2, "mvp-openap", 40, 2, 0.006, [loss, loss])]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert bench.main(["--report-only", "--family", "flows", "--planners", "straight,nftorch,mvp-openap",
                       "--flow-densities", "5", "--flow-seeds-per-density", "2", "--flow-non-cooperative", "0",
                       "--sizes", "", "--rings", "", "--recorded", "", "--dense-sizes", "", "--dense-rings", "",
                       "--out", str(tmp_path)]) == 0
    flows = json.loads((tmp_path / "summary.json").read_text())["summary_flows"]["D = 5"]
    assert flows["nftorch"]["conflicts_per_hour"] == pytest.approx(40 / 20.0)  # over the flows' 20 flight hours
    assert flows["nftorch"]["ipr"] == pytest.approx(39 / 40)  # pooled, not the mean of 1.0 and 27/28
    assert flows["nftorch"]["dep"] == pytest.approx(40 / 40 - 1.0)
    assert flows["mvp-openap"]["dep"] == pytest.approx(60 / 40 - 1.0)
    assert flows["nftorch"]["los_flows"] == 1 and flows["mvp-openap"]["los_flows"] == 2
    md = (tmp_path / "table.md").read_text()
    assert "## Flows (issue 36" in md
    target = next(line for line in md.splitlines() if line.startswith("- D = 5"))
    assert "0 LoS: not met (1 LoS)" in target
    assert "DEP <= mvp-openap's: met" in target
    assert "extra path <= mvp-openap's + 0.2 pt: not met (1.10 vs 0.50 %)" in target
    assert (tmp_path / "flows.png").exists()


def test_a_loss_between_two_non_cooperative_aircraft_is_shown_apart(tmp_path):
    bench = load_experiment("traffic_benchmark")
    name = "flow-5-s100-nc20"
    free = {"pair": ["F1", "F2"], "severity": 0.1, "both_non_cooperative": True}
    rows = [_flow_row(name, "straight", 5, 5, 0.0), _flow_row(name, "nftorch", 4, 1, 0.01, [free])]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert bench.main(["--report-only", "--family", "flows", "--planners", "straight,nftorch",
                       "--flow-densities", "5", "--flow-seeds-per-density", "1", "--flow-non-cooperative", "0.2",
                       "--sizes", "", "--rings", "", "--recorded", "", "--dense-sizes", "", "--dense-rings", "",
                       "--out", str(tmp_path)]) == 0
    md = (tmp_path / "table.md").read_text()
    assert "| D = 5, 20 % non-coop. | nftorch |" in md
    assert "(1 between two non-coop.)" in md


def test_a_flows_report_does_not_name_recorded_snapshots_it_never_flies(tmp_path, capsys):
    bench = load_experiment("traffic_benchmark")
    rows = [_flow_row("flow-5-s100", "straight", 5, 5, 0.0), _flow_row("flow-5-s100", "nftorch", 4, 0, 0.01)]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert bench.main(["--report-only", "--family", "flows", "--planners", "straight,nftorch",
                       "--flow-densities", "5", "--flow-seeds-per-density", "1", "--flow-non-cooperative", "0",
                       "--out", str(tmp_path)]) == 0  # --recorded left at its default
    assert "no recorded snapshots" not in capsys.readouterr().out
    assert bench.main(["--report-only", "--family", "benchmark", "--planners", "nftorch", "--sizes", "",
                       "--rings", "", "--recorded-levels", "", "--out", str(tmp_path)]) == 0
    assert "no recorded snapshots of switzerland" in capsys.readouterr().out  # a family that flies them names them


def test_super_conflicts_get_their_own_table_with_nftorch_over_its_planner_seeds(tmp_path):
    bench = load_experiment("traffic_benchmark")
    assert bench.super_names(bench.Args(super_sizes="8,16", super_seeds=2)) == [
        "super-8", "super-8-p1", "super-16", "super-16-p1"]
    assert bench.planner_seed("super-16-p1") == 1 and bench.planner_seed("super-16") == 0
    assert bench.scenario_source("super-16-p1", tmp_path) == "super-16"
    assert not bench.is_recorded("super-16-p1")
    rows = [_dense_row("super-16", "nftorch", 5.5), _dense_row("super-16-p1", "nftorch", 4.0),
            _dense_row("super-16", "mvp-openap", 5.1)]
    _write(tmp_path, rows)
    assert bench.main(["--report-only", "--family", "super", "--planners", "nftorch,mvp-openap", "--super-sizes", "16",
                       "--out", str(tmp_path)]) == 0
    md = (tmp_path / "table.md").read_text()
    assert "## BlueSky's super conflict" in md
    assert _cells(_line(md, "super-16", "nftorch"))[2] == "1 / 2"  # both planner seeds, one lost separation
    assert _cells(_line(md, "super-16", "mvp-openap"))[2] == "0 / 1"  # deterministic: flown once
    summary = json.loads((tmp_path / "summary.json").read_text())["summary_super"]["super-16"]
    assert summary["nftorch"]["encounters"] == 2 and summary["mvp-openap"]["encounters"] == 1
    assert (tmp_path / "super.png").exists()


def test_a_deterministic_resolver_is_not_flown_again_on_a_planner_seed_variant(tmp_path, monkeypatch):
    bench = load_experiment("traffic_benchmark")
    flown = []

    def fake(name, planner, args, tracks_dir):
        flown.append((name, planner))
        return _dense_row(name, planner, 6.0)

    monkeypatch.setattr(bench, "run_one", fake)
    monkeypatch.setattr(bench, "ProcessPoolExecutor", _InlinePool)
    assert bench.main(["--family", "super", "--planners", "straight,nftorch", "--super-sizes", "8",
                       "--super-seeds", "2", "--out", str(tmp_path)]) == 0
    assert sorted(flown) == [("super-8", "nftorch"), ("super-8", "straight"), ("super-8-p1", "nftorch")]


class _InlinePool:
    """A ProcessPoolExecutor stand-in that runs each job at once in this process."""

    def __init__(self, *args, **kwargs):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def submit(self, fn, *args):
        from concurrent.futures import Future

        fut = Future()
        fut.set_result(fn(*args))
        return fut


def test_the_flow_targets_do_not_count_a_loss_between_two_non_cooperative_aircraft(tmp_path):
    bench = load_experiment("traffic_benchmark")
    name = "flow-5-s100-nc20"
    free = {"pair": ["F1", "F2"], "severity": 0.1, "both_non_cooperative": True}
    mine = {"pair": ["F1", "F3"], "severity": 0.1, "both_non_cooperative": False}
    rows = [_flow_row(name, "straight", 5, 5, 0.0), _flow_row(name, "nftorch", 4, 1, 0.01, [free])]
    args = ["--report-only", "--family", "flows", "--planners", "straight,nftorch", "--flow-densities", "5",
            "--flow-seeds-per-density", "1", "--flow-non-cooperative", "0.2", "--out", str(tmp_path)]
    _write(tmp_path, rows)
    assert bench.main(args) == 0
    target = next(line for line in (tmp_path / "table.md").read_text().splitlines() if line.startswith("- D = 5"))
    assert "0 LoS: met (0 LoS, 1 between two non-coop. not counted)" in target
    assert "IPR 1.0 on the conflicts a resolver can act on: met" in target
    rows[1] = _flow_row(name, "nftorch", 4, 2, 0.01, [free, mine])
    _write(tmp_path, rows)
    assert bench.main(args) == 0
    target = next(line for line in (tmp_path / "table.md").read_text().splitlines() if line.startswith("- D = 5"))
    assert "0 LoS: not met (1 LoS, 1 between two non-coop. not counted)" in target


def test_the_nftorch_rows_search_with_the_rounds_asked_for():
    bench = load_experiment("traffic_benchmark")
    default = bench.planner_config("nftorch", bench.Args(), 0)
    from nftorch import MPCConfig

    assert default.search == MPCConfig().search  # the default resolver unless asked otherwise
    small = bench.planner_config("nftorch", bench.Args(samples=60, search_rounds=2), 3)
    assert (small.search.samples, small.search.rounds, small.seed) == (60, 2, 3)
