"""A campaign row of a scenario with entries carries the Delft sector metrics and DEP (issue 36)."""

from __future__ import annotations

import pytest

from nftorch import MPCConfig, MPCPlanner, Scenario
from nftorch.baseline import fly_straight
from nftorch.campaign.outcome import result_row
from nftorch.campaign.report import format_markdown, summarize
from nftorch.campaign.spec import Encounter
from nftorch.scenario import Aircraft
from nftorch.sector_metrics import flown_sector_metrics


@pytest.fixture(scope="module")
def entering_run():
    """Three aircraft crossing at the centre, the third entering 1 min late, on a tiny budget."""
    sc = Scenario("entering-three", 100.0, (
        Aircraft("A", -40.0, 0.0, 0.0, 450.0, 40.0, 0.0, 0.0),
        Aircraft("B", 0.0, -40.0, 90.0, 450.0, 0.0, 40.0, 90.0),
        Aircraft("C", 40.0, 2.0, 180.0, 450.0, -40.0, 2.0, 180.0, enter_min=1.0)))
    config = MPCConfig().with_options(samples=8, horizon=2, max_minutes=20.0, seed=0)
    return sc, MPCPlanner(config).run(sc, progress=False)


def test_a_row_with_entries_has_the_sector_metrics_of_its_run_and_dep_against_straight_flight(entering_run):
    sc, result = entering_run
    row = result_row(Encounter(sc.name, sc.name, 0), result, 0.0)
    s = row["sector"]
    flown = flown_sector_metrics(result, window_min=None)
    straight = flown_sector_metrics(fly_straight(sc, max_minutes=60.0), sc)
    assert (s["conflicts"], s["losses"]) == (flown.conflicts, flown.losses)
    assert s["flight_hours"] == pytest.approx(flown.flight_hours)
    assert s["unresolved_conflicts"] == straight.conflicts >= 2  # the crossing is in conflict unresolved
    assert s["dep"] == pytest.approx(flown.conflicts / straight.conflicts - 1.0)
    assert s["window_min"] is None  # not a built-in flow: the whole run
    doc = summarize([row])
    assert doc["sector"]["scenarios"] == 1 and doc["sector"]["unresolved_conflicts"] == straight.conflicts
    md = format_markdown(doc)
    assert "## Sector metrics (scenarios with entries)" in md and "| entering-three | 3 |" in md


def test_a_closed_encounter_has_no_sector_metrics_and_no_section():
    sc = Scenario("closed", 100.0, (Aircraft("A", -30.0, 20.0, 0.0, 450.0, 30.0, 20.0, 0.0),
                                    Aircraft("B", 30.0, -20.0, 180.0, 470.0, -30.0, -20.0, 180.0)))
    result = MPCPlanner(MPCConfig().with_options(samples=8, horizon=2, max_minutes=6.0, seed=0)).run(sc, progress=False)
    row = result_row(Encounter(sc.name, sc.name, 0), result, 0.0)
    assert row["sector"] is None
    assert "Sector metrics" not in format_markdown(summarize([row]))
