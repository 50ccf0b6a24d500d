"""The unresolved baseline: every aircraft flies its direct route at its initial speed.

It is the reference of the traffic benchmark: its closest approaches say which pairs are in
conflict at all, and its arrival times and paths are the direct ones (delay and extra path 0).
A non-cooperative aircraft with a recorded track flies that track, as ``simulate`` and the MPC plant
replay it (:func:`nftorch.physics.substep.replay_states`), so the unresolved flight faces the same
traffic as the resolved one (the denominator of the domino effect parameter).
The trajectory has the same form as a closed-loop run (:class:`~nftorch.rollout.Trajectory`,
internal units), so every metric and plot applies to it unchanged.
"""

from __future__ import annotations

import math

import torch


from .physics.substep import outside_gate, replay_states
from .scenario import Scenario
from .rollout import Trajectory, entry_samples
from .units import deg_to_rad, kt_to_nm_per_min


def fly_straight(scenario: Scenario, dt_min: float = 0.1, arrival_radius_nm: float = 2.0,
                 max_minutes: float = 240.0) -> Trajectory:
    """Each aircraft turned onto the bearing of its destination and flown there at its initial
    speed; it has arrived (and leaves the sector) when within ``arrival_radius_nm``, as in the
    closed loop. An aircraft with an entry time waits at its start, not in the air, until the sample
    it enters at (``round(enter_min / dt_min)``, as in the closed loop) and flies from there. A
    non-cooperative aircraft with a ``track`` flies it instead, as the closed loop replays it
    (:func:`_replay`). Returns a one-candidate :class:`Trajectory` ``(1, A, K + 1, ...)``."""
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
    ends = (enter * dt_min + arrive_min).tolist()  # and a track's end: the last a replayed aircraft can fly
    ends += [a.track[-1][0] for a in scenario.aircraft if a.track is not None]
    n_steps = max(1, min(math.ceil(max(ends) / dt_min) + 1, round(max_minutes / dt_min)))
    k = torch.arange(n_steps + 1, dtype=torch.float64)  # (K+1,)
    flown = (k[None] - enter[:, None]) * dt_min  # (A, K+1) minutes since entry
    travelled = torch.minimum(v[:, None] * flown.clamp_min(0.0), (dist - arrival_radius_nm).clamp_min(0.0)[:, None])
    pos = start[:, None] + travelled[..., None] * unit[:, None]  # (A, K+1, 2)
    active = (flown >= 0.0) & (flown < arrive_min[:, None] - 1e-12)
    states = torch.cat((pos / r, heading[:, None, None].expand(-1, n_steps + 1, 1),
                        (v / r)[:, None, None].expand(-1, n_steps + 1, 1)), -1)
    if any(a.track is not None for a in scenario.aircraft):
        states, active = _replay(scenario, states, active, enter, dt_min, arrival_radius_nm)
    goals = torch.cat((dest / r, heading[:, None]), -1)[:, None]  # (A, 1, 3)
    return Trajectory(states=states[None], inputs=torch.zeros(1, len(scenario.aircraft), n_steps, 2, dtype=torch.float64),
                      active=active[None], goals=goals[None], dt=dt_min, steps_per_segment=n_steps,
                      length_scale_nm=r)


def _replay(scenario: Scenario, states: torch.Tensor, active: torch.Tensor, enter: torch.Tensor, dt_min: float,
            arrival_radius_nm: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``states`` ``(A, K + 1, 4)`` and ``active`` ``(A, K + 1)`` with each aircraft that has a track flying
    it as the closed loop does: at its start until its entry sample ``enter``, then at sample ``k`` the
    track's state at ``k dt_min`` (:func:`~nftorch.simulation.scenario_tracks`, :func:`replay_states`);
    in the air from its entry until the first sample within ``arrival_radius_nm`` of its destination, or
    through its exit gate (:func:`nftorch.physics.substep.not_arrived`), and frozen there from then on."""
    from .simulation import scenario_tracks

    r = scenario.workspace_radius_nm
    tracks = scenario_tracks(scenario, dt_min)
    n_samples = states.shape[1]
    k = torch.arange(n_samples)
    x, y, theta, u = (v[..., 0].t() for v in replay_states(tracks, k.to(torch.float64) * dt_min)[:4])  # (A, K+1)
    replayed = torch.stack((x, y, theta, u), -1)
    start = torch.tensor([[a.x_nm / r, a.y_nm / r, deg_to_rad(a.heading_deg), kt_to_nm_per_min(a.speed_kt) / r]
                          for a in scenario.aircraft], dtype=torch.float64)  # (A, 4) its entry state
    after = k[None] > enter[:, None]  # (A, K+1): the samples the track sets; before, the entry state
    states = torch.where(tracks.mask[:, None, None], torch.where(after[..., None], replayed, start[:, None]), states)
    # arrival, as the closed loop tests it on each new sample (the entry sample's included)
    dest = torch.tensor([[a.dest_x_nm, a.dest_y_nm] for a in scenario.aircraft], dtype=torch.float64) / r
    ex, ey = states[..., 0] - dest[:, :1], states[..., 1] - dest[:, 1:]
    flying = ex * ex + ey * ey >= (arrival_radius_nm / r) ** 2
    if any(a.track is not None and a.exit_gate_nm is not None for a in scenario.aircraft):
        heading = torch.tensor([deg_to_rad(a.dest_heading_deg) for a in scenario.aircraft], dtype=torch.float64)
        half = torch.tensor([a.exit_gate_nm / r if a.track is not None and a.exit_gate_nm is not None else -1.0
                             for a in scenario.aircraft], dtype=torch.float64)  # -1: no gate (or not replayed)
        flying &= outside_gate(ex, ey, (heading.cos()[:, None], heading.sin()[:, None], half[:, None]))
    entered = k[None] >= enter[:, None]
    in_air = entered & torch.cumprod((flying | ~entered).to(torch.long), dim=1).bool()
    arrival = (entered & ~in_air).to(torch.long).argmax(1)  # the first sample after it left; 0: never
    arrived = (entered & ~in_air).any(1)
    frozen = arrived[:, None] & (k[None] > arrival[:, None])
    last = states.gather(1, arrival[:, None, None].expand(-1, 1, 4))  # (A, 1, 4)
    states = torch.where((tracks.mask[:, None] & frozen)[..., None], last, states)
    active = torch.where(tracks.mask[:, None], in_air, active)
    return states, active
