"""Campaigns (issue 17): SPEC parsing, seeds, determinism across engines, resume after SIGKILL,
failing encounters, the store, Clopper-Pearson bounds, the report and the CLI.

Encounters run on a tiny budget (8 samples, horizon 2, 6 simulated minutes: two MPC steps), so
no aircraft arrives; the rows are compared, not judged.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cli_helpers import one_error_line
from nftorch import MPCConfig, ring
from nftorch.campaign import clopper_pearson, parse_spec, rerun_encounter, run_campaign, upper_bound
from nftorch.campaign.config import CampaignConfig, planner_from_dict, planner_to_dict
from nftorch.campaign.engine import make_engine
from nftorch.campaign.outcome import VOLATILE_FIELDS
from nftorch.campaign.report import format_bound, format_markdown, summarize
from nftorch.campaign.runner import row_differences
from nftorch.campaign.stats import beta_quantile, regularized_incomplete_beta
from nftorch.campaign.store import RESULTS, ResultStore, read_rows
from nftorch import cli
from nftorch.cli import main
from nftorch.errors import ConfigError

TINY = MPCConfig().with_options(samples=8, horizon=2, max_minutes=6.0)
TINY_JSON = {"samples": 8, "horizon": 2, "max_minutes": 6.0}


def _comparable(rows: dict) -> dict:
    return {k: {f: v for f, v in r.items() if f not in VOLATILE_FIELDS} for k, r in rows.items()}


# ----------------------------------------------------------------------------------- SPEC
def test_family_spec_one_encounter_per_seed_cycling_aircraft_counts():
    encs = parse_spec("random-2..4:0-5", campaign_seed=0)
    assert [e.id for e in encs] == ["random-2-s0", "random-3-s1", "random-4-s2",
                                    "random-2-s3", "random-3-s4", "random-4-s5"]
    assert all(e.source == e.id for e in encs)
    assert len({e.seed for e in encs}) == 6
    # a seed names the same encounter, with the same planner seed, in any range that holds it
    sub = {e.id: e.seed for e in parse_spec("random-2..4:3-4")}
    assert sub == {e.id: e.seed for e in encs[3:5]}
    assert parse_spec("random-2..4:3-4", campaign_seed=1)[0].seed != encs[3].seed
    assert [e.id for e in parse_spec("traffic-2..30:0-2")] == ["traffic-2-s0", "traffic-3-s1", "traffic-4-s2"]
    assert len(parse_spec("traffic-2..30:0-9999")) == 10000
    assert [e.id for e in parse_spec("ring-8..10")] == ["ring-8", "ring-9", "ring-10"]
    assert [e.id for e in parse_spec("ring-8")] == ["ring-8"]
    assert [e.id for e in parse_spec("random-5:7")] == ["random-5-s7"]
    assert [e.id for e in parse_spec("paper3")] == ["paper3"]


def test_directory_and_list_file_specs(tmp_path):
    scen = tmp_path / "scen"
    scen.mkdir()
    ring(2).save(scen / "b.json")
    ring(3).save(scen / "a.json")
    (scen / "notes.txt").write_text("not a scenario\n")
    encs = parse_spec(str(scen))
    assert [e.id for e in encs] == ["a.json", "b.json"]
    assert encs[0].source == os.path.abspath(scen / "a.json")
    listing = tmp_path / "list.txt"
    listing.write_text("# a campaign\nrandom-4-s7\n\nscen/a.json   # relative to the list file\npaper3\n")
    encs = parse_spec(str(listing))
    assert [e.id for e in encs] == ["random-4-s7", "scen/a.json", "paper3"]
    assert encs[1].source == os.path.abspath(scen / "a.json")
    assert [e.id for e in parse_spec(str(scen / "b.json"))] == ["b.json"]


@pytest.mark.parametrize("spec, words", [
    ("bogus-2..3:0-1", ["unknown family", "bogus"]),
    ("ring-8..10:0-3", ["no seed"]),
    ("random-2..12", ["seed range"]),
    ("random-2..12:9-3", ["empty"]),
    ("random-5..2:0-3", ["aircraft range"]),
    ("no/such/place", ["not a family range"]),
])
def test_bad_specs_are_config_errors(spec, words):
    with pytest.raises(ConfigError) as err:
        parse_spec(spec)
    for w in words:
        assert w in str(err.value)


def test_duplicate_list_entries_are_refused(tmp_path):
    listing = tmp_path / "list.txt"
    listing.write_text("ring-4\nring-4\n")
    with pytest.raises(ConfigError, match="appears twice"):
        parse_spec(str(listing))


def test_planner_json_round_trip():
    cfg = MPCConfig().with_options(samples=8, horizon=2, max_minutes=6.0, seed=5)
    back = planner_from_dict(planner_to_dict(cfg), seed=5)
    assert back == cfg
    assert planner_from_dict({"refine": {"steps": 2}}).refine.steps == 2
    with pytest.raises(ConfigError, match="unknown field"):
        planner_from_dict({"sample": 3})


@pytest.fixture(scope="module")
def short_pair():
    """``(scenario, RunResult)``: two aircraft that arrive within 15 minutes, on a tiny budget."""
    from nftorch import MPCPlanner, Scenario
    from nftorch.scenario import Aircraft

    sc = Scenario("short-pair", 100.0, (Aircraft("AC1", -30.0, 20.0, 0.0, 450.0, 30.0, 20.0, 0.0),
                                        Aircraft("AC2", 30.0, -20.0, 180.0, 470.0, -30.0, -20.0, 180.0)))
    return sc, MPCPlanner(MPCConfig().with_options(samples=8, horizon=2, max_minutes=15.0, seed=0)).run(sc, progress=False)


def test_a_rows_delay_is_the_benchmarks_delay_of_the_same_run(short_pair):
    # one definition: arrival time minus (direct - Delta) / initial speed (nftorch.metrics.delays_min)
    from nftorch.campaign.outcome import result_row
    from nftorch.campaign.spec import Encounter
    from nftorch.metrics import encounter_summary

    sc, result = short_pair
    assert result.metrics.all_arrived
    row = result_row(Encounter(sc.name, sc.name, 0), result, 0.0)
    bench = encounter_summary(result.trajectory, result.metrics, (450.0, 470.0), result.config.model.arrival_radius_nm)
    assert row["max_delay_min"] is not None and math.isfinite(row["max_delay_min"])  # finite values compared
    assert (row["mean_delay_min"], row["max_delay_min"]) == (bench.mean_delay_min, bench.max_delay_min)


def test_a_rows_flyability_figures_are_its_metrics(short_pair):
    from nftorch.campaign.outcome import FLYABILITY_FIELDS, ROW_FIELDS, result_row
    from nftorch.campaign.spec import Encounter

    sc, result = short_pair
    row = result_row(Encounter(sc.name, sc.name, 0), result, 0.0)
    assert set(FLYABILITY_FIELDS) <= set(ROW_FIELDS) and list(row) == list(ROW_FIELDS)
    m = result.metrics
    for key in FLYABILITY_FIELDS:
        assert row[key] is not None and math.isfinite(row[key]) and row[key] == getattr(m, key), key
    assert row["min_speed_kt"] <= 450.0 <= row["max_speed_kt"] and row["max_accel_kt_s"] > 0


def test_a_rows_fuel_is_the_fuel_summary_of_its_run(short_pair):
    pytest.importorskip("openap")
    from nftorch.campaign.outcome import FUEL_FIELDS, ROW_FIELDS, result_row
    from nftorch.campaign.spec import Encounter
    from nftorch.metrics import fuel_summary

    sc, result = short_pair
    row = result_row(Encounter(sc.name, sc.name, 0), result, 0.0)
    fuel = fuel_summary(result.trajectory, sc)
    assert set(FUEL_FIELDS) <= set(ROW_FIELDS)
    for key in FUEL_FIELDS:
        assert row[key] == getattr(fuel, key), key
    if result.metrics.all_arrived:
        assert row["total_extra_fuel_kg"] is not None


# ---------------------------------------------------------------------- Clopper-Pearson
def test_clopper_pearson_known_values():
    # one-sided, k = 0: closed form 1 - 0.05^(1/n); the bisection agrees with it
    assert upper_bound(0, 3000) == pytest.approx(9.98e-4, abs=5e-7)
    assert beta_quantile(0.95, 1, 3000) == pytest.approx(1 - 0.05 ** (1 / 3000), rel=1e-9)
    # two-sided 95 % intervals (values of scipy.stats.beta.ppf)
    lo, hi = clopper_pearson(1, 10)
    assert (lo, hi) == (pytest.approx(0.0025286, abs=1e-6), pytest.approx(0.4450161, abs=1e-6))
    lo, hi = clopper_pearson(5, 20)
    assert (lo, hi) == (pytest.approx(0.0865715, abs=1e-6), pytest.approx(0.4910459, abs=1e-6))
    assert clopper_pearson(0, 3000) == (0.0, pytest.approx(1.2288708e-3, abs=1e-9))
    assert clopper_pearson(20, 20) == (pytest.approx(0.8315665, abs=1e-6), 1.0)
    assert upper_bound(1, 10) == pytest.approx(0.3941633, abs=1e-6)
    assert regularized_incomplete_beta(0.3, 2.0, 5.0) == pytest.approx(0.579825, abs=1e-6)
    assert format_bound(upper_bound(0, 3000)) == "1.0e-3"
    with pytest.raises(ConfigError):
        clopper_pearson(4, 3)


def test_report_states_the_bound_and_the_worst_encounters():
    rows = [{"id": f"traffic-{2 + i % 29}-s{i}", "n_aircraft": 2 + i % 29, "los_pairs": 0, "all_arrived": True,
             "arrived": 2 + i % 29, "closest_approach_nm": 6.0 + i % 7, "mean_delay_min": 0.1 * (i % 5),
             "max_delay_min": 0.2 * (i % 5), "mean_extra_path": 0.01, "max_extra_path": 0.02 + 1e-5 * i,
             "fallback_steps": 0, "error": None, "wall_time_s": 1.0, "session": 0, "finished_utc": 3600.0}
            for i in range(3000)]
    rows[17]["error"] = "ScenarioError: bad file"
    doc = summarize(rows, [{"session": 0, "started_utc": 0.0}], None)
    assert doc["los"]["count"] == 0 and doc["los"]["n"] == 2999 and doc["failed"] == 1
    assert doc["encounters_per_hour"] == pytest.approx(3000.0)
    assert set(doc["by_aircraft"]) == {str(n) for n in range(2, 31)}
    assert doc["worst"]["max_extra_path"][0]["id"] == "traffic-14-s2999"
    md = format_markdown(doc, "runs/c")
    assert "0 in 2999 (0.00 %); below 1.0e-3 at 95 %" in md
    assert "nftorch campaign --rerun ID --out runs/c" in md and "traffic-14-s2999" in md


def test_report_flyability_block_counts_what_was_measured_and_says_na_for_the_rest():
    base = {"n_aircraft": 2, "los_pairs": 0, "all_arrived": True, "arrived": 2, "closest_approach_nm": 9.0,
            "fallback_steps": 0, "error": None, "envelope_violation_fraction": 0.0}
    old = [dict(base, id=f"old-{i}") for i in range(3)]  # written before the flyability fields
    old[0]["envelope_violation_fraction"] = 0.02
    doc = summarize(old)
    f = doc["flyability"]
    assert f["leaving_envelope"] == {"count": 1, "n": 3, "rate": pytest.approx(1 / 3)}
    assert f["max_accel_kt_s"] is None and f["over_accel_limit"]["n"] == 0
    md = format_markdown(doc)
    assert "## Flyability" in md and "leaving the speed envelope (some sample outside it): 1 in 3 (33.33 %)" in md
    assert "- largest acceleration: n/a (not measured)" in md and "slowest speed: n/a (not measured)" in md

    fly = {"min_speed_kt": 380.0, "max_speed_kt": 480.0, "max_envelope_excess_kt": 0.0, "max_accel_kt_s": 0.8,
           "max_turn_rate_deg_min": 60.0, "max_bank_ratio": 0.7}
    new = [dict(base, id="new-a", **dict(fly, max_envelope_excess_kt=0.3)),  # outside, within the tolerance
           dict(base, id="new-b", **dict(fly, min_speed_kt=21.7, max_envelope_excess_kt=344.3, max_accel_kt_s=58.0,
                                         max_turn_rate_deg_min=528.0, max_bank_ratio=1.0 + 1e-12)),
           dict(base, id="new-c", **dict(fly, max_speed_kt=541.0, max_envelope_excess_kt=1.0, max_bank_ratio=1.2,
                                         max_accel_kt_s=1.0 + 7.6e-14))]  # a saturated speed change, to rounding
    f = summarize(old + new)["flyability"]
    assert f["beyond_envelope_tolerance"] == {"count": 2, "n": 3, "rate": pytest.approx(2 / 3)}
    assert f["over_accel_limit"]["count"] == 1 and f["beyond_bank_limit"]["count"] == 1  # 1 + 1e-12 is the limit
    assert f["max_accel_kt_s"]["id"] == "new-b"  # 1 kt/s to rounding is the limit, not beyond it
    assert f["slowest_kt"] == {"value": 21.7, "id": "new-b"} and f["fastest_kt"] == {"value": 541.0, "id": "new-c"}
    assert f["max_accel_kt_s"] == {"value": 58.0, "id": "new-b"} and f["max_bank_ratio"]["id"] == "new-c"
    md = format_markdown(summarize(old + new))
    assert "more than 0.5 kt outside the envelope: 2 in 3 measured (of 6 completed) (66.67 %)" in md
    assert "slowest speed: 21.7 kt (new-b); fastest: 541.0 kt (new-c)" in md
    assert "largest heading rate: 528.0 deg/min (new-b)" in md


def test_the_committed_campaign_report_only_gains_the_flyability_block():
    # experiments/results/campaign/traffic-2-30's rows predate the flyability fields: its report keeps
    # every line and adds the block, with the envelope count from envelope_violation_fraction
    from nftorch.campaign.store import read_config, read_sessions

    directory = Path(__file__).resolve().parents[1] / "experiments/results/campaign/traffic-2-30"
    rows = list(read_rows(directory).values())
    doc = summarize(rows, read_sessions(directory), read_config(directory).to_dict())
    md = format_markdown(doc, directory).splitlines()
    without = format_markdown({k: v for k, v in doc.items() if k != "flyability"}, directory).splitlines()
    block = md[md.index("## Flyability"):md.index("## Worst encounters")]
    assert md[:md.index("## Flyability")] + md[md.index("## Worst encounters"):] == without
    assert "- leaving the speed envelope (some sample outside it): 99 in 2000 (4.95 %)" in block
    assert sum("n/a (not measured)" in line for line in block) == 7  # every line but the envelope count
    # and report.md as committed, but for lines the report has reworded since, is today's without the block
    committed = (directory / "report.md").read_text().splitlines()
    assert len(committed) == len(without) and sum(a != b for a, b in zip(committed, without)) <= 2


# -------------------------------------------------------------------------------- store
def _config(**kw) -> CampaignConfig:
    base = dict(spec="ring-2..3", seed=0, planner=planner_to_dict(TINY), encounter_count=2, digest="d")
    return CampaignConfig(**{**base, **kw})


def test_store_truncates_a_partial_line_and_never_duplicates(tmp_path):
    with ResultStore(tmp_path, _config()) as store:
        assert store.append({"id": "ring-2", "x": 1})
        assert not store.append({"id": "ring-2", "x": 2})
    with open(tmp_path / RESULTS, "ab") as f:
        f.write(b'{"id":"ring-3","x":')  # a row cut short by a kill
    assert list(read_rows(tmp_path)) == ["ring-2"]
    with ResultStore(tmp_path, _config()) as store:
        assert store.truncated_bytes > 0 and "ring-2" in store and "ring-3" not in store
        assert store.append({"id": "ring-3", "x": 3})
    lines = (tmp_path / RESULTS).read_bytes().splitlines()
    assert [json.loads(line)["id"] for line in lines] == ["ring-2", "ring-3"]
    assert json.loads(lines[0])["x"] == 1


def test_store_refuses_another_config_and_a_second_writer(tmp_path):
    with ResultStore(tmp_path, _config()):
        with pytest.raises(ConfigError, match="another campaign"):
            ResultStore(tmp_path, _config())
    with pytest.raises(ConfigError, match="planner.search.samples"):
        ResultStore(tmp_path, _config(planner=planner_to_dict(MPCConfig().with_options(samples=9, horizon=2, max_minutes=6.0))))
    with pytest.raises(ConfigError, match="encounters"):
        ResultStore(tmp_path, _config(digest="other"))


# ------------------------------------------------------------- running: local, Ray, rerun
@pytest.fixture(scope="module")
def listed(tmp_path_factory):
    """A list file of five encounters, two of them failing (a malformed and a missing file)."""
    root = tmp_path_factory.mktemp("listed")
    (root / "bad.json").write_text('{"name": "bad", "aircraft": 3}\n')
    listing = root / "encounters.txt"
    listing.write_text("random-2-s0\nbad.json\nrandom-3-s1\nmissing.json\nring-2\n")
    return listing


@pytest.fixture(scope="module")
def local_runs(listed, tmp_path_factory):
    """The campaign of ``listed`` on 1 and on 2 local workers: ``{workers: (dir, summary)}``."""
    out = {}
    for w in (1, 2):
        d = tmp_path_factory.mktemp(f"w{w}")
        out[w] = d, run_campaign(str(listed), d, planner=TINY, seed=3, workers=w, progress=False)
    return out


def test_failing_encounters_record_their_error_and_the_rest_completes(local_runs):
    d, summary = local_runs[1]
    rows = read_rows(d)
    assert set(rows) == {"random-2-s0", "bad.json", "random-3-s1", "missing.json", "ring-2"}
    assert summary.ran == 5 and summary.failed == 2
    assert rows["bad.json"]["error"].startswith("ScenarioError:") and "bad.json" in rows["bad.json"]["error"]
    assert "no such file" in rows["missing.json"]["error"]
    for key in ("random-2-s0", "random-3-s1", "ring-2"):
        r = rows[key]
        assert r["error"] is None and r["mpc_steps"] == 2 and r["n_aircraft"] in (2, 3)
        assert r["closest_approach_nm"] > 0 and r["all_arrived"] is False
        assert (d / r["trajectory"] / "trajectory.csv").is_file()  # a non-arrival keeps its trajectory
    report = (d / "report.md").read_text()
    assert "2 failed" in report and "bad.json" in report
    assert json.loads((d / "report.json").read_text())["failed"] == 2


def test_rows_identical_on_1_and_2_workers_and_when_rerun_alone(local_runs):
    rows1, rows2 = read_rows(local_runs[1][0]), read_rows(local_runs[2][0])
    assert _comparable(rows1) == _comparable(rows2)
    assert rows1["random-3-s1"]["closest_approach_nm"] > 0  # a finite value compared, not None == None
    row, stored, _ = rerun_encounter(local_runs[1][0], "random-3-s1")
    assert stored == rows1["random-3-s1"]
    assert row_differences(row, stored) == []


def test_ray_engine_gives_the_same_rows(listed, local_runs, tmp_path):
    pytest.importorskip("ray")
    summary = run_campaign(str(listed), tmp_path, planner=TINY, seed=3, workers=2, engine="ray", progress=False)
    assert summary.engine == "ray" and summary.ran == 5
    assert _comparable(read_rows(tmp_path)) == _comparable(read_rows(local_runs[1][0]))


def test_ray_engine_without_ray_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ConfigError, match=r'\.\[ray\]'):
        make_engine("ray", 2)


def test_resume_after_sigkill_loses_nothing_and_duplicates_nothing(tmp_path):
    out = tmp_path / "camp"
    planner_file = tmp_path / "planner.json"
    planner_file.write_text(json.dumps(TINY_JSON))
    script = ("import sys; from nftorch.campaign import run_campaign; "
              "from nftorch.campaign.config import load_planner_file; "
              "run_campaign('random-2..3:0-5', sys.argv[1], planner=load_planner_file(sys.argv[2]), progress=False)")
    cmd = [sys.executable, "-c", script, str(out), str(planner_file)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    results = out / RESULTS
    try:
        deadline = time.monotonic() + 600  # a safety net for a hung child, not a timing assertion
        while not (results.exists() and results.read_bytes().count(b"\n") >= 1):
            if proc.poll() is not None:
                pytest.fail(f"campaign exited early ({proc.returncode}): {proc.stderr.read().decode()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail("no row after 600 s")
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the campaign and its worker processes
        proc.wait()
        proc.stderr.close()
    before = results.read_bytes().count(b"\n")
    assert 1 <= before < 6, "the kill should land mid-campaign"
    with open(results, "ab") as f:
        f.write(b'{"id":"random-3-s5","los_pairs":')  # and as if the kill had cut a write short
    summary = run_campaign("random-2..3:0-5", out, planner=TINY, progress=False, report=False)
    assert summary.skipped == before and summary.ran == 6 - before
    lines = results.read_bytes().splitlines()
    ids = [json.loads(line)["id"] for line in lines]  # every line parses
    assert sorted(ids) == sorted(f"random-{2 + s % 2}-s{s}" for s in range(6))  # each exactly once
    assert len({json.loads(line)["session"] for line in lines}) == 2


#: the subcommands are entries of nftorch/cli.py's COMMANDS, a file several changes share
needs_subcommand = pytest.mark.skipif("campaign" not in cli.COMMANDS,
                                      reason="nftorch/cli.py has no campaign entry in this tree")


@needs_subcommand
def test_cli_campaign_errors_and_report(local_runs, capsys):
    assert main(["campaign", "--out", str(local_runs[1][0])]) == 2
    one_error_line(capsys.readouterr().err, "--encounters")
    assert main(["campaign", "--encounters", "random-2..3:0-1", "--out", str(local_runs[1][0]),
                 "--samples", "8"]) == 2
    one_error_line(capsys.readouterr().err, "different campaign", "encounters")
    assert main(["campaign-report", str(local_runs[2][0]), "--no-figures"]) == 0
    assert "LoS 0/3" in capsys.readouterr().out


@pytest.mark.slow
def test_campaign_bench_runs_on_a_tiny_budget(tmp_path):
    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "experiments/campaign_bench.py", "--throughput-spec", "random-2:0-1",
                           "--samples", "2", "--max-minutes", "3", "--overhead-spec", "random-2:0-2", "--no-ray",
                           "--out", str(tmp_path)], cwd=repo, capture_output=True, text=True, timeout=900,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    doc = json.loads((tmp_path / "bench.json").read_text())
    assert [r["workers"] for r in doc["throughput"]] == [1, 2]
    assert "encounters/hour" in (tmp_path / "bench.md").read_text()


def test_report_writes_the_rows_as_parquet_with_pyarrow(local_runs):
    pq = pytest.importorskip("pyarrow.parquet")
    d, _ = local_runs[1]
    rows = read_rows(d)
    table = pq.read_table(d / "results.parquet").to_pylist()
    assert sorted(r["id"] for r in table) == sorted(rows)
    by_id = {r["id"]: r for r in table}
    for key, row in rows.items():
        assert by_id[key]["error"] == row["error"] and by_id[key]["n_aircraft"] == row.get("n_aircraft")


def test_stop_after_starts_no_more_encounters_keeps_those_in_flight_and_resumes(listed, local_runs, tmp_path,
                                                                                monkeypatch):
    import nftorch.campaign.runner as runner_mod

    ticks = iter(range(10**6))
    # the deadline is 60 s after the first reading; every later reading is 25 s on: three "free" checks
    monkeypatch.setattr(runner_mod, "_now", lambda: 25.0 * next(ticks))
    first = run_campaign(str(listed), tmp_path, planner=TINY, seed=3, workers=1, progress=False, stop_after_min=1.0)
    rows = read_rows(tmp_path)
    assert not first.complete and 0 < first.ran < 5 and len(rows) == first.ran
    assert "encounters" in (tmp_path / "report.md").read_text()  # the report covers the rows so far
    monkeypatch.setattr(runner_mod, "_now", time.monotonic)
    second = run_campaign(str(listed), tmp_path, planner=TINY, seed=3, workers=1, progress=False)
    assert second.complete and second.skipped == first.ran and second.ran == 5 - first.ran
    assert _comparable(read_rows(tmp_path)) == _comparable(read_rows(local_runs[1][0]))


def test_stop_after_is_validated(tmp_path):
    with pytest.raises(ConfigError, match="stop_after_min"):
        run_campaign("random-2-s0", tmp_path, planner=TINY, stop_after_min=-1.0, progress=False)


def test_cli_stop_after_zero_runs_nothing_and_says_how_to_go_on(tmp_path, capsys):
    assert main(["campaign", "--encounters", "random-2:0-1", "--out", str(tmp_path), "--samples", "8",
                 "--max-minutes", "6", "--stop-after", "0", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "0 run now" in out and "2 encounters to go" in out and "rerun the same command" in out
    assert read_rows(tmp_path) == {}


def _stored_under(stored: CampaignConfig, config: MPCConfig) -> CampaignConfig:
    """A stored campaign's config with its planner replaced by ``config``."""
    return CampaignConfig(spec=stored.spec, seed=stored.seed, planner=planner_to_dict(config),
                          encounter_count=stored.encounter_count, digest=stored.digest)


def test_the_committed_campaign_resumes_under_the_planner_that_flew_it():
    # experiments/results/campaign/traffic-2-30 is issue 17's campaign of the default planner on the vehicle
    # before issue 33 (ModelConfig.legacy()). A change of the planner (or a new planner field) makes the
    # directory refuse to resume and its report describe another planner: restart it, or, for a field
    # without effect on it, record the field in campaign.json. Today's default differs in its vehicle and in
    # its search: the float64 check of cleared plans (search.verify, which a file written before it reads as
    # off), 60 samples in 2 rounds instead of 300 in 6, and the escalation (read as off): the campaign is being
    # flown again under it (traffic-2-30-flyable, issue 33).
    from nftorch.campaign.store import read_config
    from nftorch.planner import SearchConfig
    from nftorch.simulation import ModelConfig

    directory = Path(__file__).resolve().parents[1] / "experiments/results/campaign/traffic-2-30"
    stored = read_config(directory)
    assert stored is not None and not stored.faults

    then = SearchConfig(samples=300, rounds=6, verify=0, escalate_rounds=0)  # the search it was flown with
    assert stored.differences(_stored_under(stored, MPCConfig(model=ModelConfig.legacy(), search=then))) == []
    changed = stored.differences(_stored_under(stored, MPCConfig()))
    search = {"planner.search.verify", "planner.search.samples", "planner.search.rounds", "planner.search.escalate_rounds"}
    assert search <= set(changed)
    assert all(d.startswith("planner.model.") for d in changed if d not in search)


def test_the_campaign_under_way_resumes_under_todays_default_planner():
    # experiments/results/campaign/traffic-2-30-flyable is the 2,000-encounter campaign flown again under today's
    # default (issue 33; started 2026-12-25, resumed sitting by sitting). A change of the default planner makes the
    # directory refuse to resume: then finish it under the planner that started it, or start another directory.
    from nftorch.campaign.store import read_config

    directory = Path(__file__).resolve().parents[1] / "experiments/results/campaign/traffic-2-30-flyable"
    stored = read_config(directory)
    assert stored is not None and stored.spec == "traffic-2..30:0-1999" and stored.encounter_count == 2000
    assert stored.differences(_stored_under(stored, MPCConfig())) == []
