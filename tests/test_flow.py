"""The steady-state synthetic flow (nftorch.flow): its density, its distribution, its entry rule."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nftorch.errors import ScenarioError
from nftorch.rollout import Trajectory
from nftorch.scenario import Scenario, resolve_scenario
from nftorch.sector_metrics import sector_metrics
from nftorch.flow import SECTOR_RADIUS_NM, flow_scenario_dict, mean_chord_nm, measurement_window, sample_flow

S = SECTOR_RADIUS_NM


def flow_encounter(*args, **kwargs) -> Scenario:
    return Scenario.from_dict(flow_scenario_dict(*args, **kwargs))


def _nominal(f, step_min: float = 0.25):
    """In-air mask ``(T, N)`` and positions ``(T, N, 2)`` of the nominal tracks over the window."""
    grid = np.arange(*f.window_min, step_min)
    on = (f.enter_min[None, :] <= grid[:, None]) & (f.exit_min()[None, :] > grid[:, None])
    flown = (grid[:, None] - f.enter_min[None, :]) * f.speed_kt[None, :] / 60.0
    h = np.radians(f.heading_deg)
    pos = f.start_nm[None] + np.stack((np.cos(h), np.sin(h)), -1)[None] * flown[..., None]
    return on, pos


def test_the_flow_holds_its_density_uniformly_over_the_sector():
    in_air, inner, centre = [], [], []
    for seed in range(4):
        f = sample_flow(20.0, seed)
        on, pos = _nominal(f)
        r = np.hypot(pos[..., 0], pos[..., 1])[on]
        assert r.max() <= S + 1e-9
        in_air.append(on.sum(1).mean() / f.target_in_air)
        inner.append((r < S / math.sqrt(2.0)).mean())  # the inner half of the area
        centre.append((r < S / 2.0).mean())  # the inner quarter
    assert f.target_in_air == pytest.approx(20.0 * math.pi * S * S / 1e4)  # 62.8 aircraft
    assert np.mean(in_air) == pytest.approx(1.0, abs=0.06)
    assert np.mean(inner) == pytest.approx(0.5, abs=0.03)
    assert np.mean(centre) == pytest.approx(0.25, abs=0.03)


def test_bearings_chords_and_speeds_follow_the_documented_distribution():
    f = sample_flow(30.0, 5)
    assert f.n_aircraft > 800
    bearing = np.degrees(np.arctan2(f.start_nm[:, 1], f.start_nm[:, 0])) % 360.0
    assert np.histogram(bearing, bins=4, range=(0, 360))[0].min() > 0.2 * f.n_aircraft
    assert np.allclose(np.hypot(*f.start_nm.T), S) and np.allclose(np.hypot(*f.dest_nm.T), S)
    assert f.chord_nm.min() >= 20.0 - 1e-9 and f.chord_nm.max() <= 2 * S
    assert f.chord_nm.mean() == pytest.approx(mean_chord_nm(), rel=0.03)  # 157.8 nm
    assert np.allclose(np.hypot(*(f.dest_nm - f.start_nm).T), f.chord_nm)
    # the cosine law: chords longer than S sqrt(3) (|alpha| < 30 deg) are half of them
    assert (f.chord_nm > S * math.sqrt(3.0)).mean() == pytest.approx(0.5, abs=0.05)
    assert 400.0 <= f.speed_kt.min() and f.speed_kt.max() <= 500.0
    assert f.mean_crossing_min == pytest.approx(mean_chord_nm() * math.log(1.25) / 100.0 * 60.0)
    assert np.all(np.diff(f.enter_min) >= 0) and f.enter_min[0] >= 0
    steps = f.enter_min / 0.1  # on the vehicles' 0.1 min grid, some entering together
    assert np.abs(steps - np.round(steps)).max() < 1e-9 and (np.diff(f.enter_min) == 0).any()


def test_no_entry_starts_within_a_minute_of_a_loss_of_separation():
    f = sample_flow(30.0, 2)
    assert (f.delay_min > 0).sum() > 100  # the rule is exercised (31 % of entries at D = 30)
    assert f.delay_min.max() <= 30.0
    t_in, out = f.enter_min, f.exit_min()
    h = np.radians(f.heading_deg)
    v = np.stack((np.cos(h), np.sin(h)), -1) * (f.speed_kt / 60.0)[:, None]
    i, j = np.triu_indices(f.n_aircraft, 1)
    later = np.maximum(t_in[i], t_in[j])
    both = later < np.minimum(out[i], out[j])
    i, j, later = i[both], j[both], later[both]
    for s in np.linspace(0.0, 1.0, 41):  # the first minute after the later entry, every 1.5 s
        t = later + s
        live = (t <= out[i]) & (t <= out[j])
        pi = f.start_nm[i] + v[i] * (t - t_in[i])[:, None]
        pj = f.start_nm[j] + v[j] * (t - t_in[j])[:, None]
        d = np.hypot(*(pi - pj).T)
        assert d[live].min() >= 5.0 - 1e-9


def test_no_entry_meets_an_aircraft_leaving_up_to_two_minutes_late():
    # flow-5-s100 before the allowance: F0046 entered 1.2 nm from where F0034 had left 0.1 min before
    from nftorch.flow import LATE_MIN, LATE_STEP_MIN, LEAVING_MIN

    f = sample_flow(20.0, 100)
    t_in, out, drawn = f.enter_min, f.exit_min(), f.enter_min - f.delay_min
    h = np.radians(f.heading_deg)
    v = np.stack((np.cos(h), np.sin(h)), -1) * (f.speed_kt / 60.0)[:, None]
    i, j = np.nonzero((out[:, None] < t_in[None, :] + LEAVING_MIN) & (drawn[:, None] < drawn[None, :]))
    checked = 0
    for late in np.arange(LATE_STEP_MIN, LATE_MIN + 1e-9, LATE_STEP_MIN):  # i leaving late, j entering
        for s in np.linspace(0.0, 1.0, 41):  # j's first minute
            t = t_in[j] + s
            live = (t >= t_in[i] + late) & (t <= out[i] + late) & (t <= out[j])
            pi = f.start_nm[i] + v[i] * (t - t_in[i] - late)[:, None]
            pj = f.start_nm[j] + v[j] * (t - t_in[j])[:, None]
            d = np.hypot(*(pi - pj).T)
            checked += int(live.sum())
            assert d[live].min() >= 5.0 - 1e-9
    assert checked > 1000


def test_flow_encounter_is_a_valid_scenario_with_entries_and_its_window():
    sc = flow_encounter(5, 3)
    f = sample_flow(5, 3)
    assert sc.name == "flow-5-s3" and sc.n_aircraft == f.n_aircraft
    assert sc.workspace_radius_nm == 300.0
    a = sc.aircraft[7]
    assert (a.id, a.enter_min, a.speed_kt) == ("F0008", f.enter_min[7], f.speed_kt[7])
    assert (a.x_nm, a.y_nm, a.dest_x_nm, a.dest_y_nm) == (*f.start_nm[7], *f.dest_nm[7])
    assert a.heading_deg == a.dest_heading_deg == f.heading_deg[7] and a.cooperative
    assert sc.last_entry_min < 210.0 + 30.0
    assert flow_encounter(5, 3) == sc and flow_encounter(5, 4) != sc
    assert measurement_window() == f.window_min == (30.0, 210.0)
    assert measurement_window(hours=1, warmup_min=10) == (10.0, 70.0)


def test_a_seeded_fifth_of_the_flow_is_non_cooperative_and_the_flow_is_unchanged():
    base, mixed = flow_encounter(10, 1), flow_encounter(10, 1, non_cooperative=0.2)
    assert mixed.name == "flow-10-s1-nc20"
    free = [not a.cooperative for a in mixed.aircraft]
    assert sum(free) == round(0.2 * base.n_aircraft)
    assert [a.id for a, f in zip(mixed.aircraft, free) if f] != [a.id for a in mixed.aircraft[:sum(free)]]
    strip = [a.to_dict() | {"cooperative": True} for a in mixed.aircraft]
    assert strip == [a.to_dict() | {"cooperative": True} for a in base.aircraft]
    assert flow_encounter(10, 1, non_cooperative=0.2) == mixed
    with pytest.raises(ScenarioError, match="fraction in"):
        flow_encounter(10, 1, non_cooperative=1.5)


def test_flow_names_resolve_as_built_ins():
    assert resolve_scenario("flow-5-s3") == flow_encounter(5, 3)
    assert resolve_scenario("flow-7.5-s1-nc20") == flow_encounter(7.5, 1, non_cooperative=0.2)
    with pytest.raises(ScenarioError, match="flow-D-sSEED"):
        resolve_scenario("flow-5")
    with pytest.raises(ScenarioError, match=r"flow-900-s1: \d+ aircraft enter .* at most 1000 supported"):
        resolve_scenario("flow-900-s1")  # refused before the entry rule runs


def test_bad_flow_arguments_are_one_scenario_error():
    with pytest.raises(ScenarioError, match="density must be a positive"):
        sample_flow(0.0, 1)
    with pytest.raises(ScenarioError, match="seed must be a non-negative integer"):
        sample_flow(5.0, -1)
    with pytest.raises(ScenarioError, match="at most 100 supported"):
        sample_flow(5.0, 1, max_aircraft=100)
    with pytest.raises(ScenarioError, match="workspace_radius_nm 101"):
        flow_encounter(5.0, 1, workspace_radius_nm=101.0)


def _unresolved(f, dt: float = 0.1, scale: float = 300.0) -> Trajectory:
    """The flow flown unresolved: every aircraft on its nominal straight track, in the air from its
    entry to its exit (a one-candidate Trajectory in internal units)."""
    t = torch.arange(0.0, float(f.exit_min().max()) + dt, dt, dtype=torch.float64)
    enter, out = torch.tensor(f.enter_min), torch.tensor(f.exit_min())
    h, v = torch.tensor(np.radians(f.heading_deg)), torch.tensor(f.speed_kt) / 60.0
    flown = torch.minimum((t - enter[:, None]).clamp_min(0.0) * v[:, None], torch.tensor(f.chord_nm)[:, None])
    pos = torch.tensor(f.start_nm)[:, None] + flown[..., None] * torch.stack((h.cos(), h.sin()), -1)[:, None]
    n, k1 = flown.shape
    states = torch.cat((pos / scale, h[:, None, None].expand(n, k1, 1), (v / scale)[:, None, None].expand(n, k1, 1)), -1)
    active = (t >= enter[:, None]) & (t < out[:, None])
    return Trajectory(states[None], torch.zeros(1, n, k1 - 1, 2, dtype=torch.float64), active[None],
                      torch.zeros(1, n, 1, 3, dtype=torch.float64), dt, k1 - 1, scale)


def test_the_unresolved_flow_meets_conflicts_at_the_kinetic_rate():
    # in a uniform isotropic flow of density rho, pairs pass within s = 5 nm at rho 2 s E|v_j - v_i| / 2
    # per flight hour, E|v_j - v_i| = 4 V / pi for speeds near V = 450 kt: 0.287 D. The sector's edge
    # (no traffic beyond it) and the entry rule take some 8 % off (0.91-0.94 at D = 5-30, 3 seeds each)
    f = sample_flow(20.0, 0)
    m, = sector_metrics(_unresolved(f), torch.full((f.n_aircraft,), 2.5, dtype=torch.float64),
                        window_min=f.window_min)
    kinetic = 20.0 * 1e-4 * 2 * 5.0 * (4.0 * 450.0 / math.pi) / 2.0
    assert 0.85 * kinetic < m.conflicts_per_hour < 1.0 * kinetic
    assert m.flight_hours / 3.0 == pytest.approx(f.target_in_air, rel=0.06)  # aircraft in the air
    assert m.ipr < 0.1  # unresolved, nearly every conflict is a LoS
    assert m.severity_mean == pytest.approx(0.5, abs=0.06)  # miss distances uniform in [0, 5] nm
