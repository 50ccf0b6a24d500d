"""The closed loop of one scenario: model configuration, and the pure navigation-function run.

:class:`ModelConfig` gathers everything about the on-board closed loop (field, control law, gains,
integration step, arrival radius ``Delta``) in interface units where it has them;
:func:`build_closed_loop` turns it and a :class:`~nftorch.scenario.Scenario` into the internal
:class:`~nftorch.rollout.ClosedLoop`. :func:`simulate` flies every aircraft straight at its final
destination with the navigation-function law alone (paper section V.A, Fig. 3-4), each from its entry
(``enter_min``; :func:`entry_steps`).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import torch

from .errors import ConfigError
from .metrics import Metrics, scenario_metrics
from .physics.control import ControlGains, make_control_law
from .physics.field import FieldParams
from .physics.substep import Tracks
from .rollout import ClosedLoop, Trajectory, check_finite, entry_samples, hold_speed, rollout
from .scenario import Scenario
from .modes import SpeedEnvelope, coerce_modes
from .units import accel_internal, kt_to_nm_per_min, lateral_accel_internal, state_to_internal


#: the speed hold keeps this far inside the envelope (kt): a speed held exactly at 366 kt reads
#: 365.99997 kt after a float32 round trip, and the planner's envelope check would call it a violation
HOLD_INSET_KT = 1e-3


@dataclass(frozen=True)
class ModelConfig:
    """The on-board closed loop: the vehicle, its limits and its law. The default is an airliner in
    every mode (issue 33): the 30 deg bank limit, the speed envelope always held, 1 kt/s, the filed
    speed and the on-board MVP backup. :meth:`paper` is the paper's unconstrained vehicle and
    :meth:`legacy` the default before issue 33.

    Attributes:
        law: registered control-law name: ``"dnf-mvp-resume"`` (default: the saturated law with the
            on-board MVP escape of :mod:`nftorch.physics.backup` and its resume rule: an aircraft out
            of conflict turns back to its goal only where that turn is clear), ``"dnf-mvp"`` (the
            escape without the resume rule: the default until 2026-12-25), ``"dnf-saturated"`` (the
            saturated law alone), ``"dnf"``.
        gains: control gains (internal units, see :class:`ControlGains`).
        field: navigation-function parameters (internal units).
        dt_min: integration step in minutes.
        arrival_radius_nm: ``Delta``: an aircraft within it of its destination has arrived and
            leaves the sector.
        bank_limit_deg: the vehicle's bank limit ``phi``: turn rates are saturated at
            ``g tan(phi) / V`` (a coordinated turn); None: no limit.
        speed_envelope: when the vehicle holds the scenario's speed envelope ``speed_limits_kt``
            (:class:`~nftorch.modes.SpeedEnvelope`): a commanded speed beyond it is saturated (a
            speed already outside, at entry, is only kept from moving further out), in the candidate
            rollouts and in execution alike. ``cleared-plans``: while an aircraft flies a ground
            plan the MPC cleared (no predicted loss of separation over the horizon); without one
            (pure navigation function, a lost or late uplink, a fallback step) the law's speed is
            flown as commanded, down to 0, so the field's braking keeps its avoidance, at speeds no
            airliner flies (the default before issue 33). ``always`` (default): in every mode (a
            flyable vehicle; separation must then be won with flyable manoeuvres). ``off``: never (the
            paper's vehicle).
        accel_limit_kt_s: the vehicle's longitudinal acceleration limit in kt per second, in every
            mode (about 1 kt/s for an airliner in cruise: thrust minus drag over mass), so that a
            speed change takes its real time; a scenario or an aircraft may set its own
            (``accel_limit_kt_s`` in the scenario file). Default 1 kt/s. None: the speed changes as
            fast as the law commands (the paper's vehicle, and the default before issue 33).
        fallback_heading_goal_range: on a fallback step (no candidate the MPC could clear: every
            aircraft flies the step's plan without the speed hold), the law steers its heading by the
            field of a goal at most this far ahead (units of the workspace radius; the field's
            ``heading_goal_range``, which see) instead of the plan's goal 100-150 nm ahead, so that a
            neighbour a few nm away turns it less; the candidates of such a step are re-scored the
            same way. Such a step is flown in the plain field instead when its chosen plan, there, is
            predicted to lose separation within the first segment (``PlanInfo.plain_field``; the
            plain field's avoidance is the stronger), and when an aircraft did not receive the plan
            (a lost uplink: the field is commanded with the plan). Cleared steps and ``simulate``
            fly the plain field. None: the plain field on every step.
        terminal_range_nm: terminal pursuit: within this distance of its destination an aircraft's
            heading steers to the destination itself (a point goal without the dipole; while the
            destination lies inside one of its turning circles, to a point straight ahead), instead
            of to the segment's goal beyond it, and the speed law keeps the segment's goal
            (:mod:`nftorch.physics.terminal`). Without it an aircraft deflected a few nm before its
            arrival disc reaches the goal's ray past the disc and loops back, for 60-140 nm. About
            one 3-min segment at cruise speed (20 nm). None: the segment's goal all the way (the
            paper's loop).
        filed_speed: each aircraft's filed speed (its speed at entry) is the speed its law holds: the
            goal-seeking forcing is scaled so that the law's cruise bound is ``FILED_HEADROOM`` (1.25)
            times it, and capped so that the law never commands a speed above it
            (:func:`~nftorch.physics.control.hold_filed_speed`). An aircraft with nothing in conflict
            then flies its filed speed whatever its goal's distance, and slows below it only where the
            field brakes it; an on-board escape (``dnf-mvp-resume``) may still command any speed in the
            envelope. A speed change is a manoeuvre the ``detour`` cost counts. Needs a law with a
            finite cruise bound (``dnf-saturated``, ``dnf-mvp``, ``dnf-mvp-resume``). False: the law's own speed, which
            settles at its peak (454-483 kt over the goal domain, above most filed speeds).
    """

    law: str = "dnf-mvp-resume"
    gains: ControlGains = field(default_factory=ControlGains)
    field: FieldParams = field(default_factory=FieldParams)
    dt_min: float = 0.1
    arrival_radius_nm: float = 2.0
    bank_limit_deg: float | None = 30.0
    speed_envelope: SpeedEnvelope = SpeedEnvelope.ALWAYS
    accel_limit_kt_s: float | None = 1.0
    fallback_heading_goal_range: float | None = 0.1
    terminal_range_nm: float | None = 20.0
    filed_speed: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.dt_min, (int, float)) and math.isfinite(self.dt_min) and 0 < self.dt_min <= 1.0):
            raise ConfigError(f"dt_min must be in (0, 1] minutes, got {self.dt_min!r}")
        if not (isinstance(self.arrival_radius_nm, (int, float)) and 0 < self.arrival_radius_nm < 100):
            raise ConfigError(f"arrival_radius_nm must be in (0, 100) nm, got {self.arrival_radius_nm!r}")
        if self.bank_limit_deg is not None and not (
                isinstance(self.bank_limit_deg, (int, float)) and 0 < self.bank_limit_deg < 80):
            raise ConfigError(f"bank_limit_deg must be in (0, 80) degrees or None, got {self.bank_limit_deg!r}")
        coerce_modes(self, speed_envelope=SpeedEnvelope)
        if self.accel_limit_kt_s is not None and (isinstance(self.accel_limit_kt_s, bool) or not isinstance(
                self.accel_limit_kt_s, (int, float)) or not 0 < self.accel_limit_kt_s <= 100):
            raise ConfigError(f"accel_limit_kt_s must be in (0, 100] kt/s or None, got {self.accel_limit_kt_s!r}")
        if self.terminal_range_nm is not None:
            if not (isinstance(self.terminal_range_nm, (int, float)) and not isinstance(self.terminal_range_nm, bool)
                    and 0 < self.terminal_range_nm <= 1000):
                raise ConfigError(f"terminal_range_nm must be in (0, 1000] nm or None, got {self.terminal_range_nm!r}")
        law = make_control_law(self.law, self.gains)  # validates the name
        if not isinstance(self.filed_speed, bool):
            raise ConfigError(f"filed_speed must be true or false, got {self.filed_speed!r}")
        if self.filed_speed and not math.isfinite(law.cruise_speed()):
            raise ConfigError(f"filed_speed needs a law with a finite cruise bound (dnf-saturated, dnf-mvp, dnf-mvp-resume), "
                              f"not {self.law!r}")
        self.fallback_field  # validates fallback_heading_goal_range against the field
        if self.terminal_range_nm is not None and self.field.f_level > 0:
            raise ConfigError("terminal_range_nm does not cover the field's f-term: use it with f_level = 0, "
                              "or terminal_range_nm=None")

    @property
    def fallback_field(self) -> FieldParams | None:
        """The field a fallback step is flown in, or None for ``field``."""
        if self.fallback_heading_goal_range is None:
            return None
        try:
            return replace(self.field, heading_goal_range=self.fallback_heading_goal_range)
        except ConfigError as exc:
            raise ConfigError(f"fallback_heading_goal_range={self.fallback_heading_goal_range!r}: {exc} "
                              "(None flies fallback steps in the plain field)") from None

    @classmethod
    def paper(cls, **overrides) -> "ModelConfig":
        """The on-board loop as the paper reproduction uses it (``--preset paper``): heading gain
        ``K_theta = 1/min``, sensing range ``d_s = R/3`` (100 nm), the paper's workspace term (felt
        everywhere), no bank limit, no speed envelope, no acceleration limit (the paper's
        unconstrained vehicle)."""
        base = cls(gains=ControlGains(k_theta=1.0), field=FieldParams(sensing_range=1.0 / 3.0, boundary_range=None),
                   bank_limit_deg=None, speed_envelope=SpeedEnvelope.OFF, fallback_heading_goal_range=None,
                   terminal_range_nm=None, law="dnf-saturated", accel_limit_kt_s=None, filed_speed=False)
        return replace(base, **overrides)

    @classmethod
    def paper_nf(cls, **overrides) -> "ModelConfig":
        """The pure navigation-function figures (Figs. 3, 4 and 11; ``simulate --preset paper-nf``):
        the unsaturated law ``"dnf"`` (goal term ``-sgn(p) K_u K_z``) with model.md's low gains
        ``K_u = 0.015, K_b = 1, K_theta = 1/min, M = 0.1`` and the paper's plain product coupling of
        eq. (6), no bank limit, no speed saturation. Its speeds decay from 454 kt towards zero, as Fig. 4's do, so it
        cannot serve the MPC, whose goals must hold [366, 540] kt: that is :meth:`paper`."""
        base = cls(law="dnf", gains=ControlGains(k_u=0.015, k_b=1.0, k_theta=1.0),
                   field=FieldParams(coupling="product", boundary_range=None), bank_limit_deg=None,
                   speed_envelope=SpeedEnvelope.OFF, fallback_heading_goal_range=None, terminal_range_nm=None,
                   accel_limit_kt_s=None, filed_speed=False)
        return replace(base, **overrides)

    @classmethod
    def legacy(cls, **overrides) -> "ModelConfig":
        """The default vehicle before issue 33 (the committed results made before 2026-12-24): the
        saturated law without the on-board backup, flying its own speed; the speed envelope held only
        in cleared plans (outside them the field brakes down to 0), no acceleration limit."""
        base = cls(law="dnf-saturated", speed_envelope=SpeedEnvelope.CLEARED_PLANS, accel_limit_kt_s=None,
                   filed_speed=False)
        return replace(base, **overrides)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def build_closed_loop(
    scenario: Scenario, model: ModelConfig | None = None, dtype: torch.dtype = torch.float64, device=None
) -> ClosedLoop:
    """The internal closed loop of ``scenario`` under ``model``."""
    model = model or ModelConfig()
    r = scenario.workspace_radius_nm
    dest = scenario.destinations(dtype=dtype, device=device)
    dest = torch.cat((dest[:, :2] / r, dest[:, 2:]), -1)
    speed_range = None
    if model.speed_envelope != SpeedEnvelope.OFF:  # HOLD_INSET_KT inside: a held speed never rounds out in float32
        lo, hi = scenario.speed_limits_kt
        speed_range = (kt_to_nm_per_min(lo + HOLD_INSET_KT) / r, kt_to_nm_per_min(hi - HOLD_INSET_KT) / r)
    filed = None
    if model.filed_speed:  # (A, 1) internal speeds the law holds
        filed = (kt_to_nm_per_min(filed_speeds_kt(scenario, dtype=dtype, device=device)) / r).unsqueeze(-1)
    limits = scenario.accel_limits_kt_s(model.accel_limit_kt_s)
    accel_max = None
    if any(a is not None for a in limits):
        accel_max = torch.tensor([math.inf if a is None else accel_internal(a, r) for a in limits],
                                 dtype=dtype, device=device).unsqueeze(-1)
    return ClosedLoop(
        radii=scenario.radii(dtype=dtype, device=device) / r,
        destinations=dest,
        length_scale_nm=r,
        arrival_radius=model.arrival_radius_nm / r,
        field=model.field,
        law=make_control_law(model.law, model.gains),
        lateral_accel_max=None if model.bank_limit_deg is None else lateral_accel_internal(model.bank_limit_deg, r),
        dt=model.dt_min,
        speed_range=speed_range,
        fallback_field=model.fallback_field,
        terminal_range=None if model.terminal_range_nm is None else model.terminal_range_nm / r,
        hard_envelope=model.speed_envelope == SpeedEnvelope.ALWAYS,
        accel_max=accel_max,
        filed_speed=filed,
        own_route=None if all(a.cooperative for a in scenario.aircraft) else ~scenario.cooperative_mask(device),
        tracks=scenario_tracks(scenario, model.dt_min, device),
        exit_gate=None if all(a.exit_gate_nm is None for a in scenario.aircraft) else torch.tensor(
            [-1.0 if a.exit_gate_nm is None else a.exit_gate_nm / r for a in scenario.aircraft], dtype=dtype,
            device=device),
    )


def scenario_tracks(scenario: Scenario, dt_min: float, device=None) -> Tracks | None:
    """The recorded tracks of ``scenario``'s aircraft (``Aircraft.track``) as the rollout replays them
    (:class:`~nftorch.physics.substep.Tracks`, internal units, float64: the rollout casts them to its
    dtype), or None if no aircraft has one. Each aircraft's polyline is its start at ``enter_min`` (unless
    its first sample is at ``enter_min``) and its samples. Heading and speed: the samples' own (the
    recorded velocity, interpolated along each segment; the start's are the aircraft's heading and speed)
    or, for samples without them, each segment's direction (a segment of length 0 keeps the previous
    heading, or the start's) and length over duration; headings unwrapped along the track from the start
    heading. ``dt_min``, the integration step, gives the entry sample (``round(enter_min / dt)``, as
    :func:`entry_steps`) from which the first replayed move is counted in ``bound``."""
    if all(a.track is None for a in scenario.aircraft):
        return None
    r = scenario.workspace_radius_nm
    rows = []
    for a in scenario.aircraft:
        if a.track is None:
            rows.append(None)
            continue
        pts = np.array(a.track, dtype=np.float64)
        if pts[0, 0] > a.enter_min:
            start = [a.enter_min, a.x_nm, a.y_nm] + ([a.heading_deg, a.speed_kt] if pts.shape[1] == 5 else [])
            pts = np.vstack((start, pts))
        if len(pts) == 1:
            pts = np.vstack((pts, pts + np.eye(1, pts.shape[1])))  # one sample: held there for a minute
        rows.append(pts)
    n_pts = max(len(p) for p in rows if p is not None)
    n_air = scenario.n_aircraft
    t = np.tile(np.arange(n_pts, dtype=np.float64), (n_air, 1))
    xy = np.zeros((n_air, n_pts, 2))
    theta = np.zeros((2, n_air, n_pts - 1))  # at each segment's start and end
    speed = np.zeros((2, n_air, n_pts - 1))
    bound = np.zeros(n_air)
    for i, (a, pts) in enumerate(zip(scenario.aircraft, rows)):
        if pts is None:
            continue
        n = len(pts)
        t[i, :n], xy[i, :n] = pts[:, 0], pts[:, 1:3] / r
        t[i, n:] = pts[-1, 0] + np.arange(1, n_pts - n + 1)  # padding: at the last point, at speed 0
        xy[i, n:] = xy[i, n - 1]
        d = np.diff(xy[i, :n], axis=0)
        length = np.hypot(d[:, 0], d[:, 1])
        chord = length / np.diff(pts[:, 0])
        start = math.radians(a.heading_deg)
        if pts.shape[1] == 5:  # the recorded velocity at each sample
            heading = np.unwrap(np.radians(pts[:, 3]))
            heading += 2.0 * math.pi * round((start - heading[0]) / (2.0 * math.pi))
            u = kt_to_nm_per_min(pts[:, 4]) / r
            theta[0, i, :n - 1], theta[1, i, :n - 1] = heading[:-1], heading[1:]
            speed[0, i, :n - 1], speed[1, i, :n - 1] = u[:-1], u[1:]
        else:  # each segment's direction and length / duration
            heading = np.arctan2(d[:, 1], d[:, 0])
            last = start
            for k in range(n - 1):  # a segment of length 0 keeps the heading before it
                if length[k] > 0.0:
                    last = heading[k]
                heading[k] = last
            heading = np.unwrap(heading)
            heading += 2.0 * math.pi * round((start - heading[0]) / (2.0 * math.pi))
            theta[:, i, :n - 1], speed[:, i, :n - 1] = heading, chord
        theta[:, i, n - 1:] = heading[-1]
        first = (round(a.enter_min / dt_min) + 1) * dt_min  # the end of its first substep in the air
        p = np.array([np.interp(first, pts[:, 0], pts[:, 1]), np.interp(first, pts[:, 0], pts[:, 2])]) / r
        bound[i] = max(float(chord.max()), math.hypot(*(p - [a.x_nm / r, a.y_nm / r])) / dt_min)
    mask = torch.tensor([p is not None for p in rows], dtype=torch.bool, device=device)
    return Tracks(mask, *(torch.tensor(v, dtype=torch.float64, device=device)
                          for v in (t, xy[..., 0], xy[..., 1], theta[0], theta[1], speed[0], speed[1], bound)))


def filed_speeds_kt(scenario: Scenario, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    """``(A,)`` each aircraft's filed speed in kt: its speed at entry (``speed_kt``)."""
    return torch.tensor([a.speed_kt for a in scenario.aircraft], dtype=dtype, device=device)


def entry_steps(scenario: Scenario, dt_min: float) -> torch.Tensor:
    """``(A,)`` long: the sample each aircraft enters the air at, ``round(enter_min / dt_min)`` (0 for an
    aircraft in the air from the start); the rollout's ``entry_step`` counted from t = 0."""
    return entry_samples([a.enter_min for a in scenario.aircraft], dt_min)


def initial_state(scenario: Scenario, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    """``(1, A, 4)`` internal initial state of ``scenario``."""
    return state_to_internal(scenario.initial_state(dtype=dtype, device=device), scenario.workspace_radius_nm)[None]


def flying_in_chunk(active: torch.Tensor | None, entry_step: torch.Tensor, n_steps: int) -> torch.Tensor:
    """``(A,)`` bool: the aircraft a rollout of ``n_steps`` substeps from ``active`` (``(1, A)``, or None:
    everyone not entering later is in the air) with ``entry_step`` (``(A,)``, counted from its start)
    moves: those in the air at its start and those entering within it. The others stay where they are,
    out of every field and filter, so a rollout of these alone flies them the same."""
    now = (entry_step <= 0) if active is None else (active[0] & (entry_step <= 0))
    return now | ((entry_step > 0) & (entry_step <= n_steps))


def concat_trajectories(parts: list[Trajectory]) -> Trajectory:
    """Join consecutive trajectories (each starting where the previous ended) into one."""
    first = parts[0]
    return Trajectory(
        states=torch.cat([first.states] + [p.states[:, :, 1:] for p in parts[1:]], 2),
        inputs=torch.cat([p.inputs for p in parts], 2),
        active=torch.cat([first.active] + [p.active[:, :, 1:] for p in parts[1:]], 2),
        goals=torch.cat([p.goals for p in parts], 2),
        dt=first.dt,
        steps_per_segment=first.steps_per_segment,
        length_scale_nm=first.length_scale_nm,
    )


@dataclass
class SimulationResult:
    """A pure navigation-function run: the executed trajectory and its metrics."""

    scenario: Scenario
    model: ModelConfig
    trajectory: Trajectory
    metrics: Metrics
    minutes: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario.to_dict(),
            "mode": "navigation-function",
            "model": self.model.to_dict(),
            "minutes": self.minutes,
            "metrics": self.metrics.to_dict(),
        }


def simulate(
    scenario: Scenario,
    minutes: float = 300.0,
    model: ModelConfig | None = None,
    chunk_min: float = 10.0,
    dtype: torch.dtype = torch.float64,
    progress: bool = False,
) -> SimulationResult:
    """Fly ``scenario`` with the navigation-function law towards the final destinations.

    Each aircraft enters the air at its ``enter_min`` (at its start state; before it, it is frozen
    there and neither flies nor is sensed); an entry at or after ``minutes`` is refused
    (:class:`~nftorch.errors.ScenarioError`). Stops at ``minutes`` or when every aircraft has entered
    and arrived, whichever is first. With entries, each chunk is rolled out on the aircraft in the air
    or entering in it alone (:func:`flying_in_chunk`, :meth:`~nftorch.rollout.ClosedLoop.select`; the
    others are frozen, out of every field), so a day of traffic costs what the traffic in the air costs.
    The flight is the same up to floating-point summation order, which the on-board layer's thresholds
    can amplify over hours (docs/model.md, "Entries over time").
    """
    if not (isinstance(minutes, (int, float)) and math.isfinite(minutes) and minutes > 0):
        raise ConfigError(f"minutes must be a positive number, got {minutes!r}")
    scenario.check_entries_before(minutes, "the simulation")
    model = model or ModelConfig()
    started = time.perf_counter()
    loop = hold_speed(build_closed_loop(scenario, model, dtype), False)  # no ground plan: no hold (unless always)
    goals = loop.destinations[None, :, None, :]  # (1, A, 1, 3)
    steps_per_chunk = max(1, round(chunk_min / model.dt_min))
    total_steps = max(1, round(minutes / model.dt_min))
    n_chunks = math.ceil(total_steps / steps_per_chunk)
    state, active = initial_state(scenario, dtype), None
    entries = entry_steps(scenario, model.dt_min) if scenario.has_entries else None
    parts = []
    chunks = range(n_chunks)
    if progress:
        from tqdm.auto import tqdm

        chunks = tqdm(chunks, desc=f"simulate {scenario.name}", unit="chunk")
    with torch.no_grad():
        for c in chunks:
            n_steps = min(steps_per_chunk, total_steps - c * steps_per_chunk)
            k0 = c * steps_per_chunk
            fly = None if entries is None else flying_in_chunk(active, entries - k0, n_steps)
            if fly is None or bool(fly.all()):
                part = rollout(loop, state, goals, 1, n_steps, active0=active,
                               entry_step=None if entries is None else entries - k0, time_min=k0 * model.dt_min)
            else:  # only the aircraft in the air or entering in this chunk: the others are frozen, out of every field
                idx = fly.nonzero().squeeze(1)
                part = rollout(loop.select(idx), state[:, idx], goals[:, idx], 1, n_steps,
                               active0=None if active is None else active[:, idx],
                               entry_step=(entries - k0)[idx], time_min=k0 * model.dt_min).scatter(idx, scenario.n_aircraft, state[0],
                                                                        loop.destinations)
            check_finite(part, scenario.ids, where="simulate", start_time_min=k0 * model.dt_min)
            parts.append(part)
            state, active = part.states[:, :, -1], part.active[:, :, -1]
            if not active.any() and (entries is None or not bool((entries > k0 + n_steps).any())):
                break
    traj = concat_trajectories(parts)
    metrics = scenario_metrics(traj, scenario)
    metrics.wall_time_s = time.perf_counter() - started
    return SimulationResult(scenario, model, traj, metrics, minutes=traj.n_steps * model.dt_min)
