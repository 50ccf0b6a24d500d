"""The field's standard conflict-resolution metrics of a flown sector (interface units: nm, minutes).

The TU Delft BlueSky studies (Hoekstra, Ellerbroek, Sunil, Ribeiro) measure a resolver over hours of
traffic at a steady density. The definitions followed here (docs/sector.md has them with sources):

* **Conflict** (state-based, as BlueSky's ``StateBased.detect``, ``bluesky/traffic/asas/statebased.py``,
  horizontal part): at a sample, two aircraft both in the air are in conflict when the straight-line
  extrapolation of their current positions and velocities brings them within ``R = r_i + r_j``
  (5 nm by default) within the look-ahead ``T`` (5 min)::

      d = q_j - q_i,  v = v_j - v_i,  |v|^2 floored at (1e-3 m/s)^2   (BlueSky's floor)
      tcpa = -(d . v) / |v|^2,   dcpa^2 = | |d|^2 - tcpa^2 |v|^2 |
      t_in, t_out = tcpa -+ sqrt(R^2 - dcpa^2) / |v|
      conflict = dcpa^2 < R^2  and  t_out > 0  and  t_in < T

  A loss of separation (LoS) at a sample is ``|d| < R`` (BlueSky's ``dist < rpz``), always also a
  conflict.
* **Counting, each pair once per conflict**: a conflict is a maximal run of consecutive samples in
  which the pair is in conflict, and a LoS a maximal run in which it is in LoS. This is BlueSky's
  count (``ConflictDetection.update``, ``bluesky/traffic/asas/detection.py``: ``confpairs_all`` gains a
  pair when it is in the step's set of unique conflict pairs and was not in the previous step's, and
  ``lospairs_all`` likewise). A pair that leaves conflict and enters it again has two conflicts.
* **Per flight hour**: counts divided by the flight hours, the sum over aircraft of the time in the
  air (the intervals ``[t_k, t_k+1)`` starting at a sample where the aircraft is active).
* **Intrusion prevention rate** ``IPR = (conflicts - LoS) / conflicts`` (NaN without a conflict).
* **Intrusion severity** ``(R - d_min) / R`` per LoS, ``d_min`` the smallest sampled distance of
  the LoS run (in (0, 1]); reported as mean and max over LoS.
* **Domino effect parameter** ``DEP = conflicts_with_resolution / conflicts_without - 1``
  (:func:`domino_effect_parameter`; two runs of the same flow, resolved and unresolved).

"In the air" is the trajectory's ``active`` mask as given: False before an aircraft's entry and
from its arrival sample on (:meth:`~nftorch.rollout.Trajectory.arrival_step`). Velocities are the
state's ``u (cos theta, sin theta)``: the air velocity, the ground velocity without wind.

Measurement window (:func:`sector_metrics`, ``window_min=(t0, t1)``): a conflict or LoS counts if its
run starts at a sample time in ``[t0, t1)``; flight hours count the intervals starting in it. A
conflict running into the window from before it is not counted; one starting inside and running past
``t1`` is, whole (its ``d_min`` over the whole run). :func:`nftorch.flow.measurement_window` gives a
flow's window (warm-up end, end).

Evaluation: the pair test is batched over ``(B, A, A, T)`` in chunks of samples, each chunk on the
aircraft in the air anywhere in it; the conflicting pair-samples are kept sparse and their runs found
by one sort over ``(candidate, pair, sample)``. No per-pair or per-sample Python loop.

The same code measures nftorch's runs and BlueSky's: :func:`flown_sector_metrics` takes a
:class:`~nftorch.rollout.Trajectory`, an MPC :class:`~nftorch.planner.runner.RunResult`, a
:class:`~nftorch.simulation.SimulationResult` or a :class:`~nftorch.bsky.runner.BlueSkyRun` (whose
trajectory is BlueSky's log in nftorch's layout, every ``simdt`` = 0.5 s). Sampling matters to run
counts (a conflict that flickers off for one sample counts twice), so compare runs at one detection
interval: ``interval_min`` takes every n-th sample from sample ``offset_samples`` (BlueSky detects
every ``asas_dt`` = 1 s, nftorch samples every ``dt_min`` = 0.1 min). At :data:`BLUESKY_DETECTION`,
the instants BlueSky's own detection ran at, the pairs counted on a :func:`~nftorch.bsky.runner.run_bluesky`
log are BlueSky's ``confpairs_all`` and ``lospairs_all`` (docs/sector.md).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, NamedTuple, Sequence

import torch

from .errors import ConfigError
from .rollout import Trajectory
from .units import MIN_PER_HOUR, M_PER_NM, S_PER_MIN

#: the Delft studies' (and BlueSky's shipped) conflict-detection look-ahead, minutes
LOOKAHEAD_MIN = 5.0
#: BlueSky's floor of the squared relative speed, ``(1e-3 m/s)^2``, in (nm/min)^2
_VREL2_FLOOR = (1e-3 * S_PER_MIN / M_PER_NM) ** 2
#: ``interval_min`` and ``offset_samples`` of BlueSky's own detection instants in a
#: :func:`~nftorch.bsky.runner.run_bluesky` log (``simdt`` 0.5 s, ``asas_dt`` 1 s): every other
#: logged sample, from the second
BLUESKY_DETECTION = {"interval_min": 1.0 / 60.0, "offset_samples": 1}
#: pair-samples evaluated at once (each of the pair test's ~12 float64 temporaries is 8x this in bytes)
_CHUNK_ELEMENTS = 1 << 20


def pair_conflicts(pos_nm: torch.Tensor, vel_nm_min: torch.Tensor, active: torch.Tensor,
                   radii_nm: torch.Tensor, lookahead_min: float = LOOKAHEAD_MIN
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The state-based conflict and LoS test of every pair at every sample (BlueSky's ``StateBased``).

    Args:
        pos_nm: ``(..., A, T, 2)`` positions, nm.
        vel_nm_min: ``(..., A, T, 2)`` velocities, nm/min.
        active: ``(..., A, T)`` bool, in the air.
        radii_nm: ``(A,)`` protected radii; a pair's separation is ``r_i + r_j``.
        lookahead_min: the look-ahead ``T``, minutes.

    Returns:
        ``(conflict, los, distance)``, each ``(..., A, A, T)``: ``[..., i, j, t]`` whether ``i`` and
        ``j`` (both in the air, ``i != j``) are in conflict, in LoS, and their distance in nm
        (``+inf`` unless both are in the air). Symmetric in ``i, j``.
    """
    rx, ry = pos_nm[..., 0], pos_nm[..., 1]  # (..., A, T)
    vx, vy = vel_nm_min[..., 0], vel_nm_min[..., 1]
    dx, dy = rx.unsqueeze(-3) - rx.unsqueeze(-2), ry.unsqueeze(-3) - ry.unsqueeze(-2)  # [i, j] = j - i
    du, dv = vx.unsqueeze(-3) - vx.unsqueeze(-2), vy.unsqueeze(-3) - vy.unsqueeze(-2)
    d2 = dx * dx + dy * dy
    v2 = (du * du + dv * dv).clamp_min(_VREL2_FLOOR)
    tcpa = -(dx * du + dy * dv) / v2
    dcpa2 = (d2 - tcpa * tcpa * v2).abs()
    sep = (radii_nm.unsqueeze(-1) + radii_nm.unsqueeze(-2)).unsqueeze(-1)  # (A, A, 1)
    r2 = sep * sep
    half = torch.sqrt((r2 - dcpa2).clamp_min(0.0) / v2)  # half the time inside the zone
    n = active.shape[-2]
    eye = torch.eye(n, dtype=torch.bool, device=active.device).unsqueeze(-1)
    both = active.unsqueeze(-2) & active.unsqueeze(-3) & ~eye
    conflict = both & (dcpa2 < r2) & (tcpa + half > 0.0) & (tcpa - half < lookahead_min)
    los = both & (d2 < r2)
    distance = torch.where(both, torch.sqrt(d2), torch.full_like(d2, math.inf))
    return conflict, los, distance


class Runs(NamedTuple):
    """Maximal runs of consecutive samples in which a pair is in a state (conflict or LoS).

    Each a 1-D tensor of one entry per run, sorted by (candidate, pair, start): ``batch`` the
    candidate, ``first < second`` the aircraft indices, ``start`` and ``end`` the first and last
    sample index of the run (inclusive, in the trajectory's samples), ``d_min_nm`` the smallest
    distance of the pair over the run's samples.
    """

    batch: torch.Tensor
    first: torch.Tensor
    second: torch.Tensor
    start: torch.Tensor
    end: torch.Tensor
    d_min_nm: torch.Tensor


class SectorRuns(NamedTuple):
    """What :func:`conflict_runs` returns: the conflict runs and the LoS runs of a trajectory batch."""

    conflicts: Runs
    losses: Runs


def _runs(b: torch.Tensor, i: torch.Tensor, j: torch.Tensor, k: torch.Tensor, dist: torch.Tensor,
          n_aircraft: int, n_samples: int) -> Runs:
    """Runs of the sparse pair-samples ``(b, i, j, k)`` (any order) with their distances."""
    key = (b * n_aircraft + i) * n_aircraft + j
    order = torch.argsort(key * n_samples + k)
    key, k, dist = key[order], k[order], dist[order]
    new = torch.ones_like(key, dtype=torch.bool)
    new[1:] = (key[1:] != key[:-1]) | (k[1:] != k[:-1] + 1)
    run = torch.cumsum(new, 0) - 1
    n_runs = int(new.sum())
    first = torch.nonzero(new).squeeze(-1)
    last = torch.cat((first[1:] - 1, first.new_tensor([key.numel() - 1]))) if n_runs else first
    d_min = torch.full((n_runs,), math.inf, dtype=dist.dtype).scatter_reduce(0, run, dist, "amin")
    rk = key[first]
    return Runs(rk // (n_aircraft * n_aircraft), rk // n_aircraft % n_aircraft, rk % n_aircraft,
                k[first], k[last], d_min)


def _stride(traj: Trajectory, interval_min: float | None) -> int:
    if interval_min is None:
        return 1
    if not (isinstance(interval_min, (int, float)) and math.isfinite(interval_min) and interval_min > 0):
        raise ConfigError(f"interval_min must be a positive number of minutes, got {interval_min!r}")
    n = round(interval_min / traj.dt)
    if n < 1 or abs(n * traj.dt - interval_min) > 1e-9 * max(1.0, interval_min):
        raise ConfigError(f"interval_min {interval_min} min is not a multiple of the trajectory's "
                          f"sample interval {traj.dt} min")
    return n


def _radii(radii_nm: Any, n_aircraft: int) -> torch.Tensor:
    r = torch.as_tensor(radii_nm, dtype=torch.float64).cpu()
    if r.shape != (n_aircraft,) or not bool(torch.isfinite(r).all()) or not bool((r > 0).all()):
        raise ConfigError(f"radii_nm must be {n_aircraft} positive finite radii (one per aircraft), "
                          f"got shape {tuple(r.shape)}")
    return r


def conflict_runs(traj: Trajectory, radii_nm: Any, *, lookahead_min: float = LOOKAHEAD_MIN,
                  interval_min: float | None = None, offset_samples: int = 0) -> SectorRuns:
    """Every conflict and LoS of a batch of flown trajectories, as runs (module docstring).

    Args:
        traj: ``states`` ``(B, A, K + 1, 4)`` internal units, ``active`` ``(B, A, K + 1)``.
        radii_nm: ``(A,)`` protected radii, nm.
        lookahead_min: the conflict look-ahead, minutes.
        interval_min: detect every ``interval_min`` minutes (a multiple of ``traj.dt``); None: at every
            sample. Run ``start``/``end`` are indices of the trajectory's own samples either way.
        offset_samples: the first sample detected at (0: the first of the trajectory).
    """
    if not (isinstance(lookahead_min, (int, float)) and math.isfinite(lookahead_min) and lookahead_min > 0):
        raise ConfigError(f"lookahead_min must be a positive number of minutes, got {lookahead_min!r}")
    stride = _stride(traj, interval_min)
    first = offset_samples
    if isinstance(first, bool) or not isinstance(first, int) or not 0 <= first < traj.active.shape[-1]:
        raise ConfigError(f"offset_samples must be a sample index in [0, {traj.active.shape[-1]}), got {first!r:.40}")
    states = traj.states[:, :, first::stride].detach()  # (B, A, T, 4) internal units, a view
    active = traj.active[:, :, first::stride].detach().cpu()  # (B, A, T)
    n_b, n_a, n_t = active.shape
    radii = _radii(radii_nm, n_a)
    scale = traj.length_scale_nm
    upper = torch.triu(torch.ones(n_a, n_a, dtype=torch.bool), 1)
    in_air = active.any(0)  # (A, T): in the air in some candidate
    peak = max(1, int(in_air.sum(0).max()) if n_t else 1)
    found: list[list[list[torch.Tensor]]] = []  # per chunk: [conflict, LoS] columns (b, i, j, k, distance)
    k0 = 0
    while k0 < n_t:
        length = max(1, _CHUNK_ELEMENTS // (n_b * peak * peak))
        while True:  # the chunk's aircraft: those in the air anywhere in it (turnover grows the set)
            k1 = min(n_t, k0 + length)
            idx = torch.nonzero(in_air[:, k0:k1].any(1)).squeeze(-1)
            if length == 1 or n_b * idx.numel() ** 2 * (k1 - k0) <= 2 * _CHUNK_ELEMENTS:
                break
            length //= 2
        if idx.numel() >= 2:
            chunk = states[:, idx, k0:k1].to("cpu", torch.float64)  # (B, S, T, 4)
            speed = chunk[..., 3] * scale  # nm/min
            vel = torch.stack((speed * torch.cos(chunk[..., 2]), speed * torch.sin(chunk[..., 2])), -1)
            conflict, los, dist = pair_conflicts(chunk[..., :2] * scale, vel, active[:, idx, k0:k1],
                                                 radii[idx], lookahead_min)
            up = upper[idx][:, idx].unsqueeze(-1)
            parts = []
            for flag in (conflict & up, los & up):
                b, i, j, t = torch.nonzero(flag, as_tuple=True)
                parts.append([b, idx[i], idx[j], t + k0, dist[b, i, j, t]])
            found.append(parts)
        k0 = k1
    out = []
    for which in range(2):
        cols = [torch.cat([f[which][c] for f in found]) if found else torch.zeros(0, dtype=torch.long)
                for c in range(4)]
        d = torch.cat([f[which][4] for f in found]) if found else torch.zeros(0, dtype=torch.float64)
        runs = _runs(*cols, d, n_a, n_t)  # over the strided samples
        out.append(runs._replace(start=first + runs.start * stride, end=first + runs.end * stride))
    return SectorRuns(*out)


@dataclass
class SectorMetrics:
    """The sector metrics of one flown trajectory (module docstring; NaN where undefined).

    conflicts, losses: counts, each pair once per conflict / LoS run.
    flight_hours: time in the air summed over aircraft, hours.
    conflicts_per_hour, losses_per_hour: per flight hour.
    ipr: intrusion prevention rate ``(conflicts - losses) / conflicts``.
    severity_mean, severity_max: of ``(R - d_min) / R`` over the LoS.
    los_events: each LoS: ``pair`` (ids, or indices without ids), ``t_start_min``, ``t_end_min``,
        ``d_min_nm``, ``severity``.
    window_min: the measurement window ``(t0, t1)`` counted, or None (everything).
    lookahead_min, interval_min: the look-ahead and the detection interval used.
    """

    conflicts: int
    losses: int
    flight_hours: float
    conflicts_per_hour: float
    losses_per_hour: float
    ipr: float
    severity_mean: float
    severity_max: float
    los_events: list[dict] = field(default_factory=list)
    window_min: tuple[float, float] | None = None
    lookahead_min: float = LOOKAHEAD_MIN
    interval_min: float = 0.0

    #: the counts and rates of :meth:`summary` (no events, no settings)
    SUMMARY_FIELDS = ("conflicts", "losses", "flight_hours", "conflicts_per_hour", "losses_per_hour", "ipr",
                      "severity_mean", "severity_max")

    def summary(self) -> dict[str, Any]:
        """The counts and rates (:attr:`SUMMARY_FIELDS`) and the window, JSON-style (NaN as None): what a
        results row keeps."""
        d = self.to_dict()
        return {**{k: d[k] for k in self.SUMMARY_FIELDS}, "window_min": d["window_min"]}

    def to_dict(self) -> dict[str, Any]:
        """JSON-style dict, NaN written as None."""
        def clean(v: Any) -> Any:
            if isinstance(v, float) and math.isnan(v):
                return None
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, (list, tuple)):
                return [clean(x) for x in v]
            return v

        return clean(asdict(self))


def _window(window_min: Any) -> tuple[float, float] | None:
    if window_min is None:
        return None
    try:
        t0, t1 = (float(v) for v in window_min)
    except (TypeError, ValueError):
        raise ConfigError(f"window_min must be (t0, t1) in minutes, got {window_min!r:.60}") from None
    if not (math.isfinite(t0) and math.isfinite(t1) and t0 < t1):
        raise ConfigError(f"window_min must be finite minutes with t0 < t1, got ({t0}, {t1})")
    return t0, t1


def sector_metrics(traj: Trajectory, radii_nm: Any, *, window_min: Sequence[float] | None = None,
                   start_time_min: float = 0.0, lookahead_min: float = LOOKAHEAD_MIN,
                   interval_min: float | None = None, offset_samples: int = 0,
                   ids: Sequence[str] | None = None) -> tuple[SectorMetrics, ...]:
    """The sector metrics of each candidate of ``traj`` (one :class:`SectorMetrics` per candidate).

    Args:
        traj: flown trajectories (``(B, A, K + 1, 4)`` internal units, ``active`` = in the air).
        radii_nm: ``(A,)`` protected radii, nm.
        window_min: ``(t0, t1)`` minutes: count the conflicts and LoS whose run starts in
            ``[t0, t1)`` and the flight time of the intervals starting in it; None: all.
        start_time_min: the time of the trajectory's first sample, minutes.
        lookahead_min, interval_min, offset_samples: as :func:`conflict_runs`.
        ids: aircraft ids for ``los_events`` (default: indices).
    """
    window = _window(window_min)
    runs = conflict_runs(traj, radii_nm, lookahead_min=lookahead_min, interval_min=interval_min,
                         offset_samples=offset_samples)
    radii = _radii(radii_nm, traj.active.shape[1])
    n_b = traj.active.shape[0]
    times = traj.times_min.detach().cpu().double() + float(start_time_min)  # (K + 1,)
    t0, t1 = window if window is not None else (-math.inf, math.inf)

    def in_window(k: torch.Tensor) -> torch.Tensor:
        return (times[k] >= t0) & (times[k] < t1)

    flying = traj.active[:, :, :-1].detach().cpu() & in_window(torch.arange(times.numel() - 1))
    hours = flying.sum((1, 2)).double() * traj.dt / MIN_PER_HOUR  # (B,)
    c, los = runs.conflicts, runs.losses
    n_conf = torch.bincount(c.batch[in_window(c.start)], minlength=n_b)
    keep = in_window(los.start)
    n_los = torch.bincount(los.batch[keep], minlength=n_b)
    sep = radii[los.first] + radii[los.second]
    severity = (sep - los.d_min_nm) / sep
    names = list(ids) if ids is not None else None
    if names is not None and len(names) != traj.active.shape[1]:
        raise ConfigError(f"ids: {len(names)} ids for {traj.active.shape[1]} aircraft")
    dt = interval_min if interval_min is not None else traj.dt
    out = []
    for b in range(n_b):
        mine = torch.nonzero(keep & (los.batch == b)).squeeze(-1).tolist()
        sev = severity[mine]
        h, nc, nl = float(hours[b]), int(n_conf[b]), int(n_los[b])
        events = [{"pair": ([names[int(los.first[e])], names[int(los.second[e])]] if names is not None
                            else [int(los.first[e]), int(los.second[e])]),
                   "t_start_min": float(times[los.start[e]]), "t_end_min": float(times[los.end[e]]),
                   "d_min_nm": float(los.d_min_nm[e]), "severity": float(severity[e])} for e in mine]
        out.append(SectorMetrics(
            conflicts=nc, losses=nl, flight_hours=h,
            conflicts_per_hour=nc / h if h > 0 else math.nan, losses_per_hour=nl / h if h > 0 else math.nan,
            ipr=(nc - nl) / nc if nc else math.nan,
            severity_mean=float(sev.mean()) if mine else math.nan, severity_max=float(sev.max()) if mine else math.nan,
            los_events=events, window_min=window, lookahead_min=float(lookahead_min), interval_min=float(dt)))
    return tuple(out)


def flown_sector_metrics(run: Any, scenario: Any = None, *, window_min: Sequence[float] | None = None,
                         lookahead_min: float = LOOKAHEAD_MIN, interval_min: float | None = None,
                         offset_samples: int = 0, start_time_min: float = 0.0) -> SectorMetrics:
    """The sector metrics of an executed run: nftorch's and BlueSky's measured by the same code.

    ``run``: a :class:`~nftorch.rollout.Trajectory` (candidate 0 is measured), or anything with a
    ``trajectory`` and a ``scenario`` (an MPC ``RunResult``, a ``SimulationResult``, a ``BlueSkyRun``).
    ``scenario`` (a :class:`~nftorch.scenario.Scenario`, or a name/path :func:`resolve_scenario` takes)
    gives the radii and ids; default: the run's own. The rest as :func:`sector_metrics`.
    """
    from .scenario import resolve_scenario

    traj = run if isinstance(run, Trajectory) else getattr(run, "trajectory", None)
    if not isinstance(traj, Trajectory):
        raise ConfigError(f"cannot measure a {type(run).__name__}: need a Trajectory or a run with a trajectory")
    scenario = scenario if scenario is not None else getattr(run, "scenario", None)
    if scenario is None:
        raise ConfigError("a bare Trajectory needs its scenario (radii and ids)")
    scenario = resolve_scenario(scenario)
    if scenario.n_aircraft != traj.active.shape[1]:
        raise ConfigError(f"scenario {scenario.name!r} has {scenario.n_aircraft} aircraft, "
                          f"the trajectory {traj.active.shape[1]}")
    first = Trajectory(traj.states[:1], traj.inputs[:1], traj.active[:1], traj.goals[:1], traj.dt,
                       traj.steps_per_segment, traj.length_scale_nm)
    return sector_metrics(first, scenario.radii(), window_min=window_min, start_time_min=start_time_min,
                          lookahead_min=lookahead_min, interval_min=interval_min, offset_samples=offset_samples,
                          ids=scenario.ids)[0]


def domino_effect_parameter(resolved: SectorMetrics | int, unresolved: SectorMetrics | int) -> float:
    """``DEP = conflicts_with_resolution / conflicts_without - 1`` of one flow flown resolved and
    unresolved (SectorMetrics or conflict counts, over the same window); NaN if the unresolved
    flow has no conflict. Positive: resolution manoeuvres created more conflicts than they removed."""
    with_ = resolved.conflicts if isinstance(resolved, SectorMetrics) else resolved
    without = unresolved.conflicts if isinstance(unresolved, SectorMetrics) else unresolved
    for v, name in ((with_, "resolved"), (without, "unresolved")):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ConfigError(f"{name} conflicts must be a non-negative integer, got {v!r:.60}")
    return with_ / without - 1.0 if without else math.nan
