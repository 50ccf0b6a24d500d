"""Tests of the fuel model (nftorch.fuel, metrics.fuel_summary) and the scenario's aircraft type."""

from __future__ import annotations

import json
import re
import sys

import numpy as np
import pytest

from nftorch.errors import ConfigError, ScenarioError
from nftorch.scenario import DEFAULT_AIRCRAFT_TYPE, Aircraft, Scenario, load_scenario, paper3


def _typed(types) -> Scenario:
    """paper3 with the given types, one per aircraft (None: no type)."""
    doc = paper3().to_dict()
    for ac, t in zip(doc["aircraft"], types):
        if t is not None:
            ac["type"] = t
    return Scenario.from_dict(doc)


def _flat(speed_kt: float, n_samples: int, n_aircraft: int = 1) -> tuple[np.ndarray, np.ndarray]:
    return np.full((n_aircraft, n_samples), speed_kt), np.ones((n_aircraft, n_samples), bool)


# ------------------------------------------------------------------- the scenario's type (no OpenAP)
def test_aircraft_type_json_round_trip_and_default(tmp_path):
    s = _typed(["A321", None, "B738"])
    assert s.aircraft[0].type == "A321" and s.aircraft[1].type is None
    assert s.aircraft_types() == ("A321", DEFAULT_AIRCRAFT_TYPE, "B738") and DEFAULT_AIRCRAFT_TYPE == "A320"
    doc = s.to_dict()
    assert doc["aircraft"][0]["type"] == "A321" and "type" not in doc["aircraft"][1]
    assert Scenario.from_dict(json.loads(json.dumps(doc))) == s
    assert load_scenario(s.save(tmp_path / "typed.json")).aircraft_types() == ("A321", "A320", "B738")
    assert "type" not in paper3().to_dict()["aircraft"][0] and paper3().aircraft_types() == ("A320",) * 3


@pytest.mark.parametrize("bad", ["", "   ", 320, ["A320"]])
def test_aircraft_type_must_be_a_non_empty_string(bad):
    doc = paper3().to_dict()
    doc["aircraft"][1]["type"] = bad
    with pytest.raises(ScenarioError, match=r"aircraft 'AC2': type must be a non-empty string"):
        Scenario.from_dict(doc)
    with pytest.raises(ScenarioError, match="type must be"):
        Aircraft("A", 0.0, 0.0, 0.0, 450.0, 50.0, 0.0, 0.0, type=bad)


def test_missing_openap_names_the_extra(monkeypatch):
    from nftorch import fuel

    fuel._openap_fuel_flow.cache_clear()  # models built before would answer without importing OpenAP
    monkeypatch.setitem(sys.modules, "openap", None)  # import openap -> ImportError
    with pytest.raises(ConfigError, match=r"fuel burn needs OpenAP: .*pip install -e \"\.\[openap\]\""):
        fuel.fuel_flow_kg_s("A320", 450.0)
    fuel._openap_fuel_flow.cache_clear()


# ------------------------------------------------------------------- the fuel model (OpenAP)
def test_fuel_grows_with_flying_time_and_counts_flying_substeps_only():
    pytest.importorskip("openap")
    from nftorch.fuel import fuel_burnt_kg, fuel_flow_kg_s

    speeds, flying = _flat(450.0, 301, n_aircraft=3)  # 30 min at dt = 0.1
    flying[1, 101:] = False  # flies substeps 0..100: 10.1 min
    flying[2, :] = False  # never flies
    burnt = fuel_burnt_kg(speeds, flying, 0.1)
    rate = float(fuel_flow_kg_s("A320", 450.0))
    assert burnt[0] == pytest.approx(rate * 30 * 60, rel=1e-12)
    assert burnt[1] == pytest.approx(rate * 10.1 * 60, rel=1e-12) and burnt[2] == 0.0
    assert 1000.0 < burnt[0] < 1600.0  # an A320 burns ~2.4-3 t/h in cruise
    longer = fuel_burnt_kg(*_flat(450.0, 601), 0.1)
    assert longer[0] == pytest.approx(2 * burnt[0], rel=1e-12)


def test_direct_reference_is_the_flown_fuel_of_a_straight_flight_at_the_filed_speed():
    pytest.importorskip("openap")
    from nftorch.baseline import fly_straight
    from nftorch.fuel import direct_fuel_kg, fuel_burnt_kg
    from nftorch.metrics import fuel_summary

    # constant speed for 50 min = 375 nm at 450 kt
    assert fuel_burnt_kg(*_flat(450.0, 501), 0.1)[0] == pytest.approx(direct_fuel_kg(375.0, 450.0)[0], rel=1e-12)
    s = paper3()
    summary = fuel_summary(fly_straight(s, max_minutes=80), s)
    for name in s.ids:  # the last substep and the remaining Delta: within a sample
        assert summary.direct_fuel_kg[name] > 2000.0
        assert abs(summary.extra_fuel_fraction[name]) < 1e-4 and abs(summary.extra_fuel_kg[name]) < 0.5
    assert abs(summary.mean_extra_fuel_fraction) < 1e-4 and summary.types == dict.fromkeys(s.ids, "A320")


def test_fuel_summary_of_an_aircraft_that_has_not_arrived():
    pytest.importorskip("openap")
    from nftorch.baseline import fly_straight
    from nftorch.metrics import fuel_summary

    s = paper3()
    summary = fuel_summary(fly_straight(s, max_minutes=20), s)  # 400 nm need 53 min
    for name in s.ids:
        assert summary.fuel_kg[name] > 0.0 and summary.extra_fuel_kg[name] is None
        assert summary.extra_fuel_fraction[name] is None
    assert summary.mean_extra_fuel_fraction is None and summary.total_extra_fuel_kg is None
    json.dumps(summary.to_dict(), allow_nan=False)


def test_speed_changes_burn_what_openap_says():
    """Fuel per nm is least near M 0.79 (wave drag on); flying the same 300 nm slower or faster burns
    more, and at a given speed an accelerating substep burns more than a steady one, a decelerating less."""
    pytest.importorskip("openap")
    from nftorch.fuel import direct_fuel_kg, fuel_burnt_kg, fuel_flow_kg_s

    distance = 300.0
    per_speed = {}
    for v in (400.0, 454.0, 520.0):
        minutes = distance / v * 60
        n = round(minutes / 0.01)
        per_speed[v] = fuel_burnt_kg(*_flat(v, n + 1), minutes / n)[0]
        assert per_speed[v] == pytest.approx(direct_fuel_kg(distance, v)[0], rel=1e-9)
    assert per_speed[454.0] < per_speed[400.0] and per_speed[454.0] < per_speed[520.0]
    assert fuel_flow_kg_s(None, 400.0) < fuel_flow_kg_s(None, 454.0) < fuel_flow_kg_s(None, 520.0)
    # the same speeds flown at every substep; only the first substep's acceleration differs
    steady = np.full((1, 11), 460.0)
    accelerating, decelerating = steady.copy(), steady.copy()
    accelerating[0, 0], decelerating[0, 0] = 450.0, 470.0  # 10 kt in 6 s
    fly = np.ones_like(steady, bool)
    burnt = [fuel_burnt_kg(v, fly, 0.1)[0] for v in (decelerating, steady, accelerating)]
    assert burnt[0] < burnt[1] < burnt[2]
    # thrust = drag + m a: the extra is about m a v-dot worth of fuel, tens of kg/h per kt/s
    assert burnt[2] - burnt[1] > 0.5


def test_types_default_to_a320_and_change_the_burn():
    pytest.importorskip("openap")
    from nftorch.baseline import fly_straight
    from nftorch.fuel import DEFAULT_MASS_FRACTION, fuel_burnt_kg, reference_mass_kg
    from nftorch.metrics import fuel_summary

    speeds, flying = _flat(450.0, 101, n_aircraft=2)
    default = fuel_burnt_kg(speeds, flying, 0.1)
    assert (default == fuel_burnt_kg(speeds, flying, 0.1, [None, "a320"])).all()
    a321 = fuel_burnt_kg(speeds, flying, 0.1, ["A321", "B744"])
    assert default[0] < a321[0] < a321[1]
    assert reference_mass_kg() == pytest.approx(DEFAULT_MASS_FRACTION * 78000.0)  # OpenAP's A320 MTOW
    heavy = fuel_burnt_kg(speeds, flying, 0.1, mass_kg=[62400.0, 70000.0])
    assert heavy[0] == pytest.approx(default[0]) and heavy[1] > heavy[0]
    s = _typed(["A321", None, None])
    summary = fuel_summary(fly_straight(s, max_minutes=80), s, altitude_ft=[35000.0, 35000.0, 31000.0])
    assert summary.types == {"AC1": "A321", "AC2": "A320", "AC3": "A320"}
    assert summary.direct_fuel_kg["AC1"] > summary.direct_fuel_kg["AC2"] != summary.direct_fuel_kg["AC3"]
    assert summary.mass_kg["AC1"] == pytest.approx(reference_mass_kg("A321"))


@pytest.mark.parametrize("bad, why", [("A3X0", "no aircraft data"), ("A318", "no drag polar"),
                                      ("A3*", "ICAO type code")])
def test_unknown_type_is_a_clear_error(bad, why):
    pytest.importorskip("openap")
    from nftorch.baseline import fly_straight
    from nftorch.fuel import fuel_burnt_kg
    from nftorch.metrics import fuel_summary

    with pytest.raises(ScenarioError, match=rf"aircraft type '{re.escape(bad)}'.*{why}"):
        fuel_burnt_kg(*_flat(450.0, 11), 0.1, [bad])
    s = _typed([None, bad, None])
    with pytest.raises(ScenarioError, match=why):
        fuel_summary(fly_straight(s, max_minutes=5), s)
    if why != "ICAO type code":
        with pytest.raises(ScenarioError, match="known types: .*A320"):
            fuel_burnt_kg(*_flat(450.0, 11), 0.1, [bad])
