"""Conflict-detection-and-resolution metrics of one executed trajectory (interface units).

* ``min_separation_nm``: smallest centre-to-centre distance between two aircraft that are both
  still flying (an aircraft that has arrived has left the sector).
* ``los_count``: number of aircraft pairs that lost separation (closer than ``r_i + r_j``) at
  least once; ``los_events`` lists them with the time and distance of the closest approach.
* ``max_speed_kt`` / ``min_speed_kt`` / ``speed_violation_fraction``: over the samples at which an
  aircraft is flying (before it arrives); the fraction counts aircraft-samples outside the envelope.
* ``arrival_time_min``: first time an aircraft is within ``Delta`` of its destination, else None.
* ``path_length_nm`` and ``extra_path_fraction``: flown distance against the direct route.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch

from .rollout import Trajectory


@dataclass
class Metrics:
    min_separation_nm: float
    los_count: int
    max_speed_kt: float
    min_speed_kt: float
    speed_violation_fraction: float
    arrival_time_min: dict[str, float | None]
    all_arrived: bool
    path_length_nm: dict[str, float]
    direct_distance_nm: dict[str, float]
    extra_path_fraction: dict[str, float | None]
    los_events: list[dict] = field(default_factory=list)
    wall_time_s: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


def pairwise_distances_nm(positions_nm: torch.Tensor) -> torch.Tensor:
    """``(A, K, 2)`` -> ``(A, A, K)`` centre distances."""
    diff = positions_nm.unsqueeze(1) - positions_nm.unsqueeze(0)
    return torch.linalg.vector_norm(diff, dim=-1)


def compute_metrics(
    traj: Trajectory,
    ids: tuple[str, ...],
    radii_nm: torch.Tensor,
    speed_limits_kt: tuple[float, float],
    direct_distance_nm: tuple[float, ...],
    start_time_min: float = 0.0,
) -> Metrics:
    """Metrics of candidate 0 of ``traj`` (the executed trajectory)."""
    pos = traj.positions_nm[0].double()  # (A, K+1, 2)
    speed = traj.speeds_kt[0].double()  # (A, K+1)
    active = traj.active[0]  # (A, K+1)
    n = len(ids)
    times = traj.times_min.double() + start_time_min

    # separation between aircraft both flying; an aircraft's arrival sample still counts
    flying = active.clone()
    flying[:, 1:] |= active[:, :-1]
    dist = pairwise_distances_nm(pos)  # (A, A, K+1)
    both = flying.unsqueeze(1) & flying.unsqueeze(0)
    eye = torch.eye(n, dtype=torch.bool).unsqueeze(-1)
    masked = torch.where(both & ~eye, dist, torch.full_like(dist, float("inf")))
    min_sep = float(masked.min()) if n > 1 else float("inf")
    limit = (radii_nm.double().unsqueeze(1) + radii_nm.double().unsqueeze(0)).unsqueeze(-1)
    events = []
    for i in range(n):
        for j in range(i + 1, n):
            close = masked[i, j] < limit[i, j, 0]
            if close.any():
                k = int(masked[i, j].argmin())
                events.append(
                    {"pair": [ids[i], ids[j]], "t_min": float(times[k]), "distance_nm": float(masked[i, j, k])}
                )

    lo, hi = speed_limits_kt
    flown_speed = speed[active]
    if flown_speed.numel():
        max_speed, min_speed = float(flown_speed.max()), float(flown_speed.min())
        outside = ((flown_speed < lo) | (flown_speed > hi)).double().mean()
        violation = float(outside)
    else:
        max_speed = min_speed = float("nan")
        violation = 0.0

    arrival = traj.arrival_step()[0]
    k_total = active.shape[-1]
    arrival_time = {ids[i]: (float(times[int(arrival[i])]) if int(arrival[i]) < k_total else None) for i in range(n)}

    step_len = torch.linalg.vector_norm(pos[:, 1:] - pos[:, :-1], dim=-1)  # (A, K)
    path = step_len.sum(-1)
    path_length = {ids[i]: float(path[i]) for i in range(n)}
    direct = {ids[i]: float(direct_distance_nm[i]) for i in range(n)}
    extra = {
        ids[i]: (path_length[ids[i]] / direct[ids[i]] - 1.0 if arrival_time[ids[i]] is not None and direct[ids[i]] > 0 else None)
        for i in range(n)
    }
    return Metrics(
        min_separation_nm=min_sep,
        los_count=len(events),
        max_speed_kt=max_speed,
        min_speed_kt=min_speed,
        speed_violation_fraction=violation,
        arrival_time_min=arrival_time,
        all_arrived=all(v is not None for v in arrival_time.values()),
        path_length_nm=path_length,
        direct_distance_nm=direct,
        extra_path_fraction=extra,
        los_events=events,
    )
