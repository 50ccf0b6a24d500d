"""Tests of nftorch.scenario: built-ins, (de)serialisation, validation, resolution, fuzzing."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import random

import pytest
import torch

from nftorch.errors import ScenarioError
from nftorch.scenario import (
    BUILTIN_SCENARIOS, MAX_FILE_BYTES, Aircraft, Scenario, load_scenario, paper3, paper6,
    random_encounter, resolve_scenario, ring,
)


def _doc() -> dict:
    return paper3().to_dict()


def _pos(ac):
    return (ac.x_nm, ac.y_nm)


# --------------------------------------------------------------------------- built-ins
def test_paper3_geometry():
    s = paper3()
    assert s.name == "paper3" and s.ids == ("AC1", "AC2", "AC3") and s.n_aircraft == 3
    assert s.workspace_radius_nm == 300.0 and s.speed_limits_kt == (366.0, 540.0)
    a1 = s.aircraft[0]
    assert (a1.x_nm, a1.y_nm, a1.heading_deg, a1.dest_x_nm, a1.dest_y_nm) == (0.0, 200.0, 270.0, 0.0, -200.0)
    for ac, bearing in zip(s.aircraft, (90.0, 210.0, 330.0)):
        b = math.radians(bearing)
        assert ac.x_nm == pytest.approx(200 * math.cos(b), abs=1e-8)
        assert ac.y_nm == pytest.approx(200 * math.sin(b), abs=1e-8)
        assert (ac.dest_x_nm, ac.dest_y_nm) == (-ac.x_nm, -ac.y_nm)
        assert ac.heading_deg == (bearing + 180.0) % 360.0 == ac.dest_heading_deg
        assert ac.speed_kt == 454.0 and ac.radius_nm == 2.5
    assert [ac.heading_deg for ac in s.aircraft] == [270.0, 30.0, 150.0]
    assert s.direct_distance_nm() == pytest.approx((400.0,) * 3)


def test_paper6_reverse_flights():
    s3, s6 = paper3(), paper6()
    assert s6.name == "paper6" and s6.ids == tuple(f"AC{k}" for k in range(1, 7))
    assert s6.aircraft[:3] == s3.aircraft
    for fwd, rev in zip(s3.aircraft, s6.aircraft[3:]):
        assert _pos(rev) == (fwd.dest_x_nm, fwd.dest_y_nm)
        assert (rev.dest_x_nm, rev.dest_y_nm) == _pos(fwd)
        assert rev.heading_deg == (fwd.heading_deg + 180.0) % 360.0 == rev.dest_heading_deg
        assert rev.speed_kt == fwd.speed_kt
    assert s6.aircraft[3].heading_deg == 90.0


def test_ring8_geometry():
    s = ring(8)
    assert s.name == "ring-8" and s.n_aircraft == 8
    for k, ac in enumerate(s.aircraft):
        b = math.radians(90.0 + 45.0 * k)
        assert _pos(ac) == pytest.approx((200 * math.cos(b), 200 * math.sin(b)), abs=1e-8)
        assert (ac.dest_x_nm, ac.dest_y_nm) == (-ac.x_nm, -ac.y_nm)
        # heading points at the centre
        assert math.radians(ac.heading_deg) == pytest.approx(math.atan2(-ac.y_nm, -ac.x_nm) % (2 * math.pi))
    gaps = {round(math.dist(_pos(a), _pos(b)), 6) for a, b in zip(s.aircraft, s.aircraft[1:] + s.aircraft[:1])}
    assert len(gaps) == 1
    assert ring(1).n_aircraft == 1
    assert ring(4, radius_nm=100.0, speed_kt=400.0, workspace_radius_nm=150.0).aircraft[0].speed_kt == 400.0


@pytest.mark.parametrize("n", [0, -1, 1.5, True, "3", 5000])
def test_ring_bad_n(n):
    with pytest.raises(ScenarioError):
        ring(n)


def test_ring_too_dense_is_caught():
    with pytest.raises(ScenarioError, match="overlap"):
        ring(300)


def test_random_encounter_reproducible_and_valid():
    assert random_encounter(5, 7) == random_encounter(5, 7)
    assert random_encounter(5, 7) != random_encounter(5, 8)
    assert random_encounter(5, 7).name == "random-5-s7"
    for n in range(2, 11):
        for seed in range(25):
            s = random_encounter(n, seed)
            assert s.n_aircraft == n
            for i, a in enumerate(s.aircraft):
                assert 150.0 <= math.hypot(a.x_nm, a.y_nm) <= 250.0
                assert 420.0 <= a.speed_kt <= 480.0
                assert a.heading_deg == a.dest_heading_deg
                assert math.radians(a.heading_deg) == pytest.approx(
                    math.atan2(a.dest_y_nm - a.y_nm, a.dest_x_nm - a.x_nm) % (2 * math.pi))
                # the route passes near the centre (within the 40 nm reflection disc)
                ux, uy = a.dest_x_nm - a.x_nm, a.dest_y_nm - a.y_nm
                cross = abs(a.x_nm * uy - a.y_nm * ux) / math.hypot(ux, uy)
                assert cross <= 40.0 + 1e-9
                for b in s.aircraft[i + 1:]:
                    assert math.dist(_pos(a), _pos(b)) >= 20.0
                    assert math.dist((a.dest_x_nm, a.dest_y_nm), (b.dest_x_nm, b.dest_y_nm)) >= 20.0


def test_random_encounter_bad_args():
    for args in [(0, 1), (3, -1), (True, 1), (3, 1.5)]:
        with pytest.raises(ScenarioError):
            random_encounter(*args)
    with pytest.raises(ScenarioError, match="could not place"):
        random_encounter(200, 0, min_separation_nm=60.0, max_attempts=500)


# --------------------------------------------------------------------------- helpers
def test_tensor_helpers():
    s = paper3()
    x0 = s.initial_state()
    assert x0.shape == (3, 4) and x0.dtype == torch.float64
    assert x0[0].tolist() == pytest.approx([0.0, 200.0, 1.5 * math.pi, 454.0])
    d = s.destinations(torch.float32)
    assert d.shape == (3, 3) and d.dtype == torch.float32
    assert d[0].tolist() == pytest.approx([0.0, -200.0, 1.5 * math.pi])
    r = s.radii(device="cpu")
    assert r.shape == (3,) and r.tolist() == [2.5, 2.5, 2.5]
    assert s.with_name("x").name == "x" and s.with_name("x").aircraft == s.aircraft


# --------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("factory", [paper3, paper6, lambda: ring(8), lambda: random_encounter(6, 3)])
def test_round_trip(factory, tmp_path):
    s = factory()
    assert Scenario.from_dict(s.to_dict()) == s
    assert Scenario.from_dict(json.loads(json.dumps(s.to_dict()))) == s
    p = s.save(tmp_path / "s.json")
    assert load_scenario(p) == s
    assert json.loads(p.read_text()) == s.to_dict()
    assert p.read_text().startswith('{\n  "name"')
    assert [f.name for f in tmp_path.iterdir()] == ["s.json"]  # no temp left behind
    s.with_name("other").save(p)  # overwrite atomically
    assert load_scenario(p).name == "other"


def test_save_creates_missing_dirs_and_reports_unwritable_paths(tmp_path):
    path = paper3().save(tmp_path / "nodir" / "s.json")
    assert load_scenario(path) == paper3()
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ScenarioError, match="afile"):
        paper3().save(tmp_path / "afile" / "s.json")


def test_defaults_applied():
    d = _doc()
    del d["speed_limits_kt"]
    for a in d["aircraft"]:
        del a["dest_heading_deg"], a["radius_nm"]
    d["aircraft"][0]["heading_deg"] = 12.5  # bearing default ignores the initial heading
    s = Scenario.from_dict(d)
    assert s.speed_limits_kt == (366.0, 540.0)
    assert [a.radius_nm for a in s.aircraft] == [2.5] * 3
    assert [a.dest_heading_deg for a in s.aircraft] == pytest.approx([270.0, 30.0, 150.0])
    assert s.aircraft[0].heading_deg == 12.5
    # start == destination: allowed, dest heading defaults to the initial heading
    d["aircraft"][0].update(dest_x_nm=0.0, dest_y_nm=200.0)
    assert Scenario.from_dict(d).aircraft[0].dest_heading_deg == 12.5


def test_allowed_edge_cases():
    d = _doc()
    for a in d["aircraft"]:
        a["dest_x_nm"], a["dest_y_nm"] = 0.0, 0.0  # coinciding destinations are fine
    d["aircraft"][1]["heading_deg"] = -1234.5  # headings kept as given
    d["workspace_radius_nm"] = 300  # ints are numbers
    s = Scenario.from_dict(d)
    assert s.aircraft[1].heading_deg == -1234.5 and isinstance(s.workspace_radius_nm, float)
    # direct construction coerces lists to tuples and ints to floats
    s2 = Scenario("x", 300, list(paper3().aircraft), [366, 540])
    assert s2.aircraft == paper3().aircraft and s2.speed_limits_kt == (366.0, 540.0)
    hash(s2)


# --------------------------------------------------------------------------- validation
def _set(path, value):
    def mutate(d):
        target = d
        for k in path[:-1]:
            target = target[k]
        target[path[-1]] = value
    return mutate


def _delete(path):
    def mutate(d):
        target = d
        for k in path[:-1]:
            target = target[k]
        del target[path[-1]]
    return mutate


AC0 = ("aircraft", 0)
AC2 = ("aircraft", 2)
INVALID = [
    # (mutation, text the message must contain)
    (_delete(("name",)), "name"),
    (_delete(("workspace_radius_nm",)), "workspace_radius_nm"),
    (_delete(("aircraft",)), "aircraft"),
    (_delete(AC2 + ("x_nm",)), "AC3"),
    (_delete(AC2 + ("id",)), "aircraft[2]"),
    (_set(("extra",), 1), "extra"),
    (_set(AC2 + ("colour",), "red"), "colour"),
    (_set(("name",), 3), "name"),
    (_set(("workspace_radius_nm",), "300"), "workspace_radius_nm"),
    (_set(("workspace_radius_nm",), True), "workspace_radius_nm"),
    (_set(("workspace_radius_nm",), 0.0), "workspace_radius_nm"),
    (_set(("workspace_radius_nm",), -300.0), "workspace_radius_nm"),
    (_set(("workspace_radius_nm",), float("nan")), "workspace_radius_nm"),
    (_set(("workspace_radius_nm",), float("inf")), "workspace_radius_nm"),
    (_set(("workspace_radius_nm",), 1e6), "workspace_radius_nm"),
    (_set(("workspace_radius_nm",), 10**400), "workspace_radius_nm"),
    (_set(("speed_limits_kt",), [366.0]), "speed_limits_kt"),
    (_set(("speed_limits_kt",), [540.0, 366.0]), "speed_limits_kt"),
    (_set(("speed_limits_kt",), [0.0, 366.0]), "speed_limits_kt"),
    (_set(("speed_limits_kt",), [366.0, 1e9]), "speed_limits_kt"),
    (_set(("speed_limits_kt",), "366,540"), "speed_limits_kt"),
    (_set(("speed_limits_kt",), [366.0, None]), "speed_limits_kt"),
    (_set(("aircraft",), []), "aircraft"),
    (_set(("aircraft",), {"AC1": {}}), "aircraft"),
    (_set(("aircraft", 1), "AC2"), "aircraft[1]"),
    (_set(AC2 + ("id",), ""), "aircraft[2]"),
    (_set(AC2 + ("id",), 3), "aircraft[2]"),
    (_set(AC2 + ("id",), "AC1"), "AC1"),
    (_set(AC2 + ("x_nm",), "310"), "AC3"),
    (_set(AC2 + ("y_nm",), True), "AC3"),
    (_set(AC2 + ("heading_deg",), float("nan")), "AC3"),
    (_set(AC2 + ("heading_deg",), None), "AC3"),
    (_set(AC2 + ("dest_heading_deg",), float("-inf")), "AC3"),
    (_set(AC2 + ("speed_kt",), 0.0), "AC3"),
    (_set(AC2 + ("speed_kt",), -454.0), "AC3"),
    (_set(AC2 + ("speed_kt",), 6000.0), "AC3"),
    (_set(AC2 + ("radius_nm",), 0.0), "AC3"),
    (_set(AC2 + ("radius_nm",), -2.5), "AC3"),
    (_set(AC2 + ("x_nm",), 310.0), "AC3"),
    (_set(AC2 + ("dest_x_nm",), 298.0), "AC3"),  # centre inside, protected disc not
    (_set(AC2 + ("dest_y_nm",), [1.0]), "AC3"),
    (_set(AC2 + ("y_nm",), 290.0), "AC3"),
]


@pytest.mark.parametrize("mutate,needle", INVALID)
def test_invalid_documents(mutate, needle):
    d = _doc()
    mutate(d)
    with pytest.raises(ScenarioError) as info:
        Scenario.from_dict(d)
    msg = str(info.value)
    assert needle in msg and "\n" not in msg


def test_overlap_names_both():
    d = _doc()
    d["aircraft"][2].update(x_nm=1.0, y_nm=197.0)
    with pytest.raises(ScenarioError, match="'AC1' and 'AC3'.*overlap"):
        Scenario.from_dict(d)
    d["aircraft"][2].update(x_nm=0.0, y_nm=195.0)  # exactly touching (r_i + r_j = 5) is refused
    with pytest.raises(ScenarioError, match="overlap"):
        Scenario.from_dict(d)


@pytest.mark.parametrize("root", [None, [], "paper3", 3, True])
def test_non_dict_root(root):
    with pytest.raises(ScenarioError, match="object"):
        Scenario.from_dict(root)


def test_direct_construction_validated():
    a = paper3().aircraft[0]
    with pytest.raises(ScenarioError, match="id"):
        Aircraft("", 0, 0, 0, 400, 0, 0, 0)
    with pytest.raises(ScenarioError, match="'X'.*speed_kt"):
        Aircraft("X", 0, 0, 0, True, 0, 0, 0)
    with pytest.raises(ScenarioError, match="'X'.*x_nm"):
        Aircraft("X", float("nan"), 0, 0, 400, 0, 0, 0)
    with pytest.raises(ScenarioError, match="'X'.*radius_nm"):
        Aircraft("X", 0, 0, 0, 400, 0, 0, 0, radius_nm=-1)
    with pytest.raises(ScenarioError, match="duplicate"):
        Scenario("s", 300.0, (a, a))
    with pytest.raises(ScenarioError, match="aircraft\\[1\\]"):
        Scenario("s", 300.0, (a, "AC2"))
    with pytest.raises(ScenarioError, match="workspace"):
        Scenario("s", 100.0, (a,))
    with pytest.raises(ScenarioError, match="name"):
        Scenario(None, 300.0, (a,))
    with pytest.raises(ScenarioError, match="speed_limits_kt"):
        Scenario("s", 300.0, (a,), (400.0, 400.0))


# --------------------------------------------------------------------------- files
def test_load_errors(tmp_path):
    with pytest.raises(ScenarioError, match="not found") as info:
        load_scenario(tmp_path / "missing.json")
    assert "missing.json" in str(info.value)
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path)  # a directory
    p = tmp_path / "bad.json"
    text = json.dumps(_doc())
    for bad in (text[: len(text) // 2], "", "{", "[" * 100000, '{"name": 1e99999999999}',
                '{"a": ' + "9" * 5000 + "}"):
        p.write_text(bad)
        with pytest.raises(ScenarioError) as info:
            load_scenario(p)
        assert "bad.json" in str(info.value)
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ScenarioError, match="bad.json"):
        load_scenario(p)
    p.write_text(text.replace('"name": "paper3"', '"name": "paper3", "name": "x"'))
    with pytest.raises(ScenarioError, match="duplicate key 'name'"):
        load_scenario(p)
    d = _doc()
    d["aircraft"][0]["speed_kt"] = -1.0
    p.write_text(json.dumps(d))
    with pytest.raises(ScenarioError, match="bad.json.*AC1.*speed_kt"):
        load_scenario(p)


def test_load_rejects_huge_file(tmp_path):
    p = tmp_path / "huge.json"
    with open(p, "wb") as f:
        f.truncate(MAX_FILE_BYTES + 10)
    with pytest.raises(ScenarioError, match="huge.json.*larger"):
        load_scenario(p)


# --------------------------------------------------------------------------- resolve
def test_resolve(tmp_path, monkeypatch):
    s = paper3()
    assert resolve_scenario(s) is s
    assert set(BUILTIN_SCENARIOS) == {"paper3", "paper6"}
    assert resolve_scenario("paper3") == s
    assert resolve_scenario("paper6") == paper6()
    assert resolve_scenario("ring-8") == ring(8)
    assert resolve_scenario("random-5-s7") == random_encounter(5, 7)
    p = ring(5).with_name("mine").save(tmp_path / "mine.json")
    assert resolve_scenario(p).name == "mine"
    assert resolve_scenario(str(p)).name == "mine"
    monkeypatch.chdir(tmp_path)
    assert resolve_scenario("mine.json").name == "mine"
    for bad in ("paper7", "ring-x", "ring-0", "random-5", "", "nope.json"):
        with pytest.raises(ScenarioError) as info:
            resolve_scenario(bad)
        if bad in ("paper7", "ring-x", "random-5", "nope.json"):
            assert "paper3" in str(info.value) and "ring-N" in str(info.value)
    with pytest.raises(ScenarioError):
        resolve_scenario(42)


# --------------------------------------------------------------------------- fuzz
_JUNK = [None, True, False, "abc", "", "454", [], [1.0, 2.0], {}, {"x": 1}, float("nan"), float("inf"),
         float("-inf"), 1e300, -1e300, 10**400, -1, 0, 0.0, -0.0, 1e-300, 5e3, 1e5, 301.0, "AC1", "AC2"]
_EXTRA_KEYS = ["foo", "", "ID", "x", "speed", "dest_heading", "radius"]


def _corrupt(rng: random.Random) -> object:
    d = _doc()
    for _ in range(rng.randint(1, 3)):
        containers = [d] + ([d["aircraft"]] if isinstance(d.get("aircraft"), list) else [])
        if isinstance(d.get("aircraft"), list):
            containers += [a for a in d["aircraft"] if isinstance(a, dict)]
        if isinstance(d.get("speed_limits_kt"), list):
            containers.append(d["speed_limits_kt"])
        c = rng.choice(containers)
        op = rng.choice(["drop", "add", "replace", "replace", "replace", "scale"])
        keys = list(c.keys()) if isinstance(c, dict) else list(range(len(c)))
        if op == "drop" and keys:
            del c[rng.choice(keys)]
        elif op == "add":
            if isinstance(c, dict):
                c[rng.choice(_EXTRA_KEYS)] = rng.choice(_JUNK)
            else:
                c.append(copy.deepcopy(rng.choice(_JUNK + [_doc()["aircraft"][0]])))
        elif op == "replace" and keys:
            c[rng.choice(keys)] = copy.deepcopy(rng.choice(_JUNK))
        elif op == "scale" and keys:
            k = rng.choice(keys)
            if isinstance(c[k], float):
                c[k] *= rng.choice([-1.0, 0.0, 1.5, 1e3, 1e-3])
    if rng.random() < 0.05:
        return rng.choice([None, [d], "x", 1])
    return d


def test_fuzz_only_scenario_errors(tmp_path):
    rng = random.Random(1234)
    accepted = 0
    for i in range(600):  # issue 7: at least 500 malformed documents
        doc = _corrupt(rng)
        text = json.dumps(doc)
        if i % 3 == 0:  # through the file path, sometimes truncated
            if rng.random() < 0.3:
                text = text[: rng.randrange(len(text) + 1)]
            p = tmp_path / f"f{i}.json"
            p.write_text(text)
            run = lambda: load_scenario(p)  # noqa: E731
        else:
            run = lambda: Scenario.from_dict(json.loads(text))  # noqa: E731
        try:
            s = run()
        except ScenarioError as e:
            assert str(e) and "\n" not in str(e)
        else:
            accepted += 1
            assert isinstance(s, Scenario) and Scenario.from_dict(s.to_dict()) == s
    assert accepted < 100


# ---- traffic-N-sSEED: the benchmark's encounter family
def test_traffic_encounter_distribution():
    from nftorch.scenario import traffic_encounter

    for n, seed in ((2, 0), (12, 3), (40, 7)):
        sc = traffic_encounter(n, seed)
        assert sc.name == f"traffic-{n}-s{seed}" and sc.n_aircraft == n
        assert resolve_scenario(sc.name) == sc  # by name, deterministic
        starts = np.array([[a.x_nm, a.y_nm] for a in sc.aircraft])
        dests = np.array([[a.dest_x_nm, a.dest_y_nm] for a in sc.aircraft])
        r_start, r_dest = np.hypot(*starts.T), np.hypot(*dests.T)
        assert ((r_start >= 195 - 1e-9) & (r_start <= 285 + 1e-9)).all()
        assert ((r_dest >= 210 - 1e-9) & (r_dest <= 270 + 1e-9)).all()
        assert all(400 <= a.speed_kt <= 500 for a in sc.aircraft)
        pts = np.concatenate([starts, dests])
        d = np.hypot(*(pts[:, None] - pts[None]).transpose(2, 0, 1))
        same = np.arange(2 * n)
        d[same, same] = np.inf
        d[same[:n], same[n:]] = d[same[n:], same[:n]] = np.inf  # an aircraft's own start and destination
        assert d.min() >= 20.0
        # every route passes within R/5 + R/8 = 97.5 nm of the centre (the common crossing area)
        for s, e in zip(starts, dests):
            u = (e - s) / np.hypot(*(e - s))
            closest = s - (s @ u) * u
            assert np.hypot(*closest) <= 97.5 + 1e-9
        for a in sc.aircraft:  # heading = bearing to the destination = destination heading
            bearing = math.degrees(math.atan2(a.dest_y_nm - a.y_nm, a.dest_x_nm - a.x_nm)) % 360
            assert a.heading_deg == pytest.approx(bearing) and a.dest_heading_deg == pytest.approx(bearing)
    assert traffic_encounter(8, 1) != traffic_encounter(8, 2)
