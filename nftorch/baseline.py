"""The unresolved baseline: every aircraft flies its direct route at its initial speed.

It is the reference of the traffic benchmark: its closest approaches say which pairs are in
conflict at all, and its arrival times and paths are the direct ones (delay and extra path 0).
The trajectory has the same form as a closed-loop run (:class:`~nftorch.rollout.Trajectory`,
internal units), so every metric and plot applies to it unchanged.
"""

from __future__ import annotations

import math

import torch


from .scenario import Scenario
from .rollout import Trajectory, entry_samples
from .units import kt_to_nm_per_min


def fly_straight(scenario: Scenario, dt_min: float = 0.1, arrival_radius_nm: float = 2.0,
                 max_minutes: float = 240.0) -> Trajectory:
    """Each aircraft turned onto the bearing of its destination and flown there at its initial
    speed; it has arrived (and leaves the sector) when within ``arrival_radius_nm``, as in the
    closed loop. An aircraft with an entry time waits at its start, not in the air, until the sample
    it enters at (``round(enter_min / dt_min)``, as in the closed loop) and flies from there. Returns a
    one-candidate :class:`Trajectory` ``(1, A, K + 1, ...)``."""
    r = scenario.workspace_radius_nm
    start = torch.tensor([[a.x_nm, a.y_nm] for a in scenario.aircraft], dtype=torch.float64)  # (A, 2)
    dest = torch.tensor([[a.dest_x_nm, a.dest_y_nm] for a in scenario.aircraft], dtype=torch.float64)
    speed = torch.tensor([a.speed_kt for a in scenario.aircraft], dtype=torch.float64)  # kt
    offset = dest - start
    dist = torch.linalg.vector_norm(offset, dim=-1)
    heading = torch.where(dist > 0, torch.atan2(offset[:, 1], offset[:, 0]),
                          torch.tensor([math.radians(a.heading_deg) for a in scenario.aircraft], dtype=torch.float64))
    unit = torch.stack((torch.cos(heading), torch.sin(heading)), -1)
    v = kt_to_nm_per_min(speed)  # nm/min
    arrive_min = ((dist - arrival_radius_nm).clamp_min(0.0) / v)  # (A,) time in the air
    enter = entry_samples([a.enter_min for a in scenario.aircraft], dt_min)  # (A,) samples
    n_steps = max(1, min(math.ceil(float((enter * dt_min + arrive_min).max()) / dt_min) + 1,
                         round(max_minutes / dt_min)))
    k = torch.arange(n_steps + 1, dtype=torch.float64)  # (K+1,)
    flown = (k[None] - enter[:, None]) * dt_min  # (A, K+1) minutes since entry
    travelled = torch.minimum(v[:, None] * flown.clamp_min(0.0), (dist - arrival_radius_nm).clamp_min(0.0)[:, None])
    pos = start[:, None] + travelled[..., None] * unit[:, None]  # (A, K+1, 2)
    active = (flown >= 0.0) & (flown < arrive_min[:, None] - 1e-12)
    states = torch.cat((pos / r, heading[:, None, None].expand(-1, n_steps + 1, 1),
                        (v / r)[:, None, None].expand(-1, n_steps + 1, 1)), -1)
    goals = torch.cat((dest / r, heading[:, None]), -1)[:, None]  # (A, 1, 3)
    return Trajectory(states=states[None], inputs=torch.zeros(1, len(scenario.aircraft), n_steps, 2, dtype=torch.float64),
                      active=active[None], goals=goals[None], dt=dt_min, steps_per_segment=n_steps,
                      length_scale_nm=r)
