"""Terminal pursuit (``ModelConfig.terminal_range_nm``, :mod:`nftorch.physics.terminal`): near its
destination an aircraft's heading steers to the destination itself, or flies on while a turn cannot
reach it, so that a deflection or a bad entry angle costs a turn, not a 60-140 nm loop."""

from __future__ import annotations

import math

import pytest
import torch

from nftorch import MPCPlanner, ModelConfig
from nftorch.errors import ConfigError
from nftorch.physics.dynamics import turn_radius
from nftorch.physics.field import FieldParams, field_components, field_constants
from nftorch.physics.terminal import terminal_heading_goal
from nftorch.scenario import Aircraft, Scenario
from nftorch.simulation import build_closed_loop
from nftorch.units import kt_to_nm_per_min, lateral_accel_internal

R = 300.0


def _goal(dist_nm: float, off_deg: float, reach_nm: float = 20.0, speed_kt: float = 450.0):
    """The terminal heading goal (nm) of an aircraft at the origin heading ``off_deg`` away from a
    destination ``dist_nm`` east."""
    t = lambda v: torch.tensor([[v]], dtype=torch.float64)  # noqa: E731
    h = math.radians(off_deg)
    mask, gx, gy = terminal_heading_goal(t(0.0), t(0.0), t(kt_to_nm_per_min(speed_kt) / R), t(math.cos(h)),
                                         t(math.sin(h)), t(dist_nm / R), t(0.0), reach_nm / R, 3.0,
                                         lateral_accel_internal(30.0, R))
    return bool(mask), float(gx) * R, float(gy) * R


def test_the_heading_goal_is_the_destination_when_a_turn_reaches_it():
    radius = float(turn_radius(torch.tensor(kt_to_nm_per_min(450.0), dtype=torch.float64), 3.0,
                                lateral_accel_internal(30.0, 1.0)))
    assert radius == pytest.approx(5.11, abs=0.01)  # nm at 450 kt and a 30 deg bank
    assert _goal(10.0, 60.0) == (True, pytest.approx(10.0), pytest.approx(0.0))  # 10 > 2 R sin 60 = 8.85
    assert _goal(8.0, 150.0) == (True, pytest.approx(8.0), pytest.approx(0.0))  # behind: 8^2 > 2 R 8 sin 150
    _, gx, gy = _goal(4.0, 150.0)  # 4 nm behind is inside a circle: its mirror image, 150 deg the other way
    assert math.degrees(math.atan2(gy, gx)) == pytest.approx(-60.0) and math.hypot(gx, gy) == pytest.approx(4.0)


def test_the_heading_goal_is_the_mirror_image_while_the_destination_is_inside_a_turning_circle():
    inside, gx, gy = _goal(8.0, 80.0)  # 8 < 2 R sin 80 = 10.07
    assert inside and math.hypot(gx, gy) == pytest.approx(8.0)
    # the destination is 80 deg to the right of the heading: the goal 80 deg to its left (turn away)
    assert math.degrees(math.atan2(gy, gx)) == pytest.approx(160.0)


def test_only_aircraft_within_the_range_pursue():
    assert not _goal(25.0, 10.0)[0] and _goal(19.0, 10.0)[0]


def test_the_field_steers_the_heading_at_the_point_goal_and_leaves_the_speed_law_alone():
    # an aircraft at the origin, its segment goal 100 nm north-east (dipole axis north-east), its
    # heading goal 10 nm east; a second aircraft far away
    x = torch.tensor([[0.0], [200.0 / R]], dtype=torch.float64)
    y = torch.zeros_like(x)
    gx = torch.tensor([[70.7 / R], [-200.0 / R]], dtype=torch.float64)
    gy = torch.tensor([[70.7 / R], [0.0]], dtype=torch.float64)
    c = math.sqrt(0.5)
    nx, ny = torch.tensor([[c], [1.0]], dtype=torch.float64), torch.tensor([[c], [0.0]], dtype=torch.float64)
    consts = field_constants(torch.full((2,), 2.5 / R, dtype=torch.float64), FieldParams())
    plain = field_components(x, y, gx, gy, nx, ny, consts)
    mask = torch.tensor([[True], [False]])
    f = field_components(x, y, gx, gy, nx, ny, consts,
                         heading_goal=(mask, torch.tensor([[10.0 / R], [0.0]], dtype=torch.float64), torch.zeros_like(x)))
    assert torch.equal(f.grad_x, plain.grad_x) and torch.equal(f.grad_y, plain.grad_y)  # the speed law's field
    steer = math.degrees(math.atan2(-float(f.heading_y[0, 0]), -float(f.heading_x[0, 0])))
    assert steer == pytest.approx(0.0, abs=1e-6)  # straight at the point goal: no dipole, nothing near
    assert float(f.heading_x[1, 0]) == float(plain.grad_x[1, 0])  # outside the mask: the plain field


def _near_destination(dist_nm: float, off_deg: float) -> Scenario:
    return Scenario("terminal", R, (Aircraft("AC1", 0.0, 0.0, off_deg, 450.0, dist_nm, 0.0, 0.0),))


@pytest.mark.parametrize("dist_nm, off_deg, max_path_nm", [
    (10.0, 60.0, 12.0),  # a turn reaches it: the segment's goal alone flies 142 nm
    (14.0, 90.0, 20.0),  # 92 nm without
    (4.0, 30.0, 100.0),  # inside the turning circle: turn away, then back (94 nm; 62 nm without, at 484 kt)
    (8.0, 150.0, 40.0),  # behind (72 nm without)
])
def test_an_aircraft_near_its_destination_gets_there_by_a_turn_not_a_loop(dist_nm, off_deg, max_path_nm):
    sc = _near_destination(dist_nm, off_deg)
    result = MPCPlanner(samples=20, seed=0, max_minutes=20.0).run(sc)
    assert result.metrics.arrival_time_min["AC1"] is not None
    assert result.metrics.path_length_nm["AC1"] < max_path_nm


@pytest.mark.parametrize("dist_nm, off_deg", [(3.0, 60.0), (6.0, 120.0), (2.5, 100.0), (12.0, 170.0), (7.0, 45.0)])
@pytest.mark.parametrize("speed_kt", [380.0, 520.0])
def test_at_its_filed_speed_an_aircraft_inside_its_turning_circle_does_not_orbit_its_destination(dist_nm, off_deg,
                                                                                                   speed_kt):
    # at a constant speed, steering straight ahead while the destination is inside a turning circle
    # orbits it at about two turn radii; the teardrop (turn away, then back) gets there
    sc = Scenario("terminal", R, (Aircraft("AC1", 0.0, 0.0, off_deg, speed_kt, dist_nm, 0.0, 0.0),))
    result = MPCPlanner(samples=20, seed=0, max_minutes=20.0).run(sc)
    assert result.metrics.arrival_time_min["AC1"] is not None
    assert result.metrics.path_length_nm["AC1"] < 80.0


def test_the_paper_presets_and_none_keep_the_segment_goal():
    assert ModelConfig().terminal_range_nm == 20.0
    assert ModelConfig.paper().terminal_range_nm is None and ModelConfig.paper_nf().terminal_range_nm is None
    sc = _near_destination(10.0, 60.0)
    assert build_closed_loop(sc, ModelConfig()).terminal_range == pytest.approx(20.0 / R)
    assert build_closed_loop(sc, ModelConfig(terminal_range_nm=None)).terminal_range is None


@pytest.mark.parametrize("bad", [0.0, -5.0, True, "20", 2000.0])
def test_the_terminal_range_is_validated(bad):
    with pytest.raises(ConfigError, match="terminal_range_nm"):
        ModelConfig(terminal_range_nm=bad)


def test_the_terminal_range_does_not_cover_the_f_term():
    with pytest.raises(ConfigError, match="terminal_range_nm.*f-term"):
        ModelConfig(field=FieldParams(f_level=0.1), fallback_heading_goal_range=None)
    ModelConfig(field=FieldParams(f_level=0.1), fallback_heading_goal_range=None, terminal_range_nm=None)
