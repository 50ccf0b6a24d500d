"""The closed loop of Table 2: plan every T minutes, fly the first segment, repeat.

:func:`run_closed_loop` applies the first segment of each plan to the aircraft (re-simulated in
float64 from the true state, in the plant's wind if one is given), until every aircraft has entered
(``enter_min``) and is within ``Delta`` of its destination, or ``max_minutes`` have passed. Each step
plans for the aircraft in the air and those whose entry its flight plan announces within the look-ahead
(:class:`~nftorch.planner.prediction.Announced`; ``config.announce_min``, default the horizon ``N T``), and
in a scenario with entries it plans and rolls out those aircraft alone
(:class:`~nftorch.planner.prediction.PlannedSubset`). A non-cooperative aircraft with a recorded track
(``Aircraft.track``) flies it in the plant (each segment's rollout is given its time on the scenario's
clock), while the plans predict it from its state at constant velocity. The planner sees the state through
the ground link's surveillance (faults, noise) and its goals reach the aircraft through the uplink;
with ``config.faults.link_aware`` each plan predicts the aircraft it will not reach (yet) as they fly
(:meth:`~nftorch.faults.GroundLink.unplanned`), and with ``config.faults.survey_margin_sigmas`` it clears
plans made from noisy surveys with each protected radius widened by the survey's error
(:meth:`~nftorch.faults.GroundLink.survey_error_nm`).
A KeyboardInterrupt after the first step returns the run so far (``complete=False``); a non-finite
value in the executed loop raises :class:`~nftorch.errors.NumericalError` with the run up to the
last finite step as its ``partial`` attribute.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from typing import Any, Callable, Sequence

import torch

from ..errors import NumericalError
from ..faults import Fault, GroundLink, parse_fault
from ..metrics import Metrics, scenario_metrics
from ..rollout import ClosedLoop, Trajectory, check_finite, fallback_flight, hold_speed, rollout
from ..scenario import Scenario
from ..simulation import concat_trajectories, entry_steps, flying_in_chunk, initial_state
from ..units import NOMINAL_SPEED_KT
from ..wind import WindConfig, WindField
from .config import MPCConfig
from .prediction import Announced, Unplanned
from .step import Plan, PlanInfo


@dataclass
class RunResult:
    """A closed-loop MPC run."""

    scenario: Scenario
    config: MPCConfig
    trajectory: Trajectory
    metrics: Metrics
    applied_goals_nm: torch.Tensor  # (A, steps, 3) [x_nm, y_nm, theta_d rad] applied each MPC step
    plan_infos: list[PlanInfo]
    plan_time_s: float
    complete: bool = True
    applied_z: torch.Tensor | None = None  # (steps, A, N, 2) the chosen plan's z at every MPC step
    faults: dict | None = None  # fault specs and per-step uplink events (nftorch.faults)
    error: str | None = None  # why the run stopped early (a NumericalError), if it did
    wind: dict | None = None  # the plant's wind (config and seed), if any

    def step_states(self) -> torch.Tensor:
        """``(steps, A, 4)`` internal states the MPC planned from at each step."""
        idx = torch.arange(self.mpc_steps) * self.config.steps_per_segment
        return self.trajectory.states[0, :, idx].transpose(0, 1)

    def step_active(self) -> torch.Tensor:
        """``(steps, A)`` which aircraft were flying at each MPC step."""
        idx = torch.arange(self.mpc_steps) * self.config.steps_per_segment
        return self.trajectory.active[0, :, idx].transpose(0, 1)

    @property
    def mpc_steps(self) -> int:
        return len(self.plan_infos)

    @property
    def fallback_steps(self) -> list[int]:
        return [k for k, info in enumerate(self.plan_infos) if info.fallback]

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario.to_dict(),
            "mode": "mpc",
            "complete": self.complete,
            **({"error": self.error} if self.error else {}),
            "planner": self.config.to_dict(),
            "mpc_steps": self.mpc_steps,
            "plan_time_s": self.plan_time_s,
            "fallback_steps": self.fallback_steps,
            "metrics": self.metrics.to_dict(),
            "steps": [info.to_dict() for info in self.plan_infos],
            **({"faults": self.faults} if self.faults is not None else {}),
            **({"wind": self.wind} if self.wind is not None else {}),
        }


#: ``plan(scenario, state, active, previous, internal=True[, unplanned=..., margin_nm=...])`` -> one MPC
#: step (the keywords are passed only under faults: :func:`link_knowledge`, :meth:`MPCPlanner.plan`);
#: ``active`` is the ``(A,)`` bool of the aircraft in the air, or, when some entry is announced, an
#: :class:`~nftorch.planner.prediction.Announced` (:func:`ground_picture`)
PlanFn = Callable[..., "tuple[Plan, PlanInfo]"]


def link_knowledge(link: GroundLink, config: MPCConfig, step: int, t_min: float, plant: ClosedLoop) -> dict:
    """What the ground knows about its own link at MPC step ``step``, as keywords of the plan
    function: ``unplanned`` (with ``config.faults.link_aware``), the aircraft this plan will not reach and
    the goals they fly instead, predicted as they fly; ``margin_nm`` (with
    ``config.faults.survey_margin_sigmas > 0`` and surveillance noise), each aircraft's widening of its
    protected radius, ``n sigma_i / sqrt(2)`` for ``n = faults.survey_margin_sigmas`` and ``sigma_i`` its
    predicted-position error one period ahead, so that a pair of equal errors is widened by ``n``
    standard deviations of their relative position. Empty when neither applies."""
    out: dict = {}
    if config.faults.link_aware:
        pinned = link.unplanned(step, t_min, plant.destinations)
        if pinned is not None:
            out["unplanned"] = Unplanned(*pinned)
    if config.faults.survey_margin_sigmas > 0:
        error = link.survey_error_nm(t_min, config.sampling_time_min, NOMINAL_SPEED_KT)
        if bool((error > 0).any()):
            out["margin_nm"] = config.faults.survey_margin_sigmas * error / math.sqrt(2.0)
    return out


def run_closed_loop(
    scenario: Scenario,
    config: MPCConfig,
    plan: PlanFn,
    plant: ClosedLoop,
    *,
    progress: bool = False,
    faults: Sequence[Fault | str] = (),
    fault_seed: int = 0,
    wind: WindConfig | None = None,
    wind_seed: int = 0,
    announce_min: float | None = None,
) -> RunResult:
    """Run the MPC closed loop on ``scenario`` (see the module docstring).

    Args:
        plan: the MPC step (:meth:`MPCPlanner.plan`).
        plant: the float64 calm-air closed loop of ``scenario`` the aircraft fly.
        faults, fault_seed, wind, wind_seed: as :meth:`MPCPlanner.run`.
        announce_min: overrides ``config.announce_min`` (how long before its entry the ground knows
            an aircraft's entry, minutes: a step at time ``t`` plans for the aircraft entering in
            ``(t, t + announce_min]``); None: the config's (whose None is the horizon ``N T``).
    """
    cfg = config if announce_min is None else replace(config, announce_min=announce_min)  # (checked there)
    announce_steps = cfg.announce_steps
    scenario.check_entries_before(cfg.max_minutes, "the run (max_minutes)")
    started = time.perf_counter()
    faults = tuple(parse_fault(f) if isinstance(f, str) else f for f in faults)
    link = GroundLink(faults, scenario.ids, cfg.horizon)
    noise_gen = torch.Generator().manual_seed(fault_seed)
    if wind is not None and not wind.calm:
        plant = replace(plant, wind=WindField(wind, scenario.workspace_radius_nm, 1, seed=wind_seed))
    state = initial_state(scenario, torch.float64)[0]
    entries = entry_steps(scenario, cfg.model.dt_min) if scenario.has_entries else None  # (A,) samples from t = 0
    active = torch.ones(scenario.n_aircraft, dtype=torch.bool) if entries is None else entries <= 0
    max_steps = math.ceil(cfg.max_minutes / cfg.sampling_time_min)
    parts: list[Trajectory] = []
    infos: list[PlanInfo] = []
    zs: list[torch.Tensor] = []
    previous = None
    complete = True
    numerical: NumericalError | None = None
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=max_steps, desc=f"MPC {scenario.name}", unit="step", leave=False)
    try:
        for step in range(max_steps):
            k0 = step * cfg.steps_per_segment
            entering = None if entries is None else entries - k0  # (A,) samples from now to each entry
            if not active.any() and (entering is None or not bool((entering > 0).any())):
                break
            t_min = step * cfg.sampling_time_min
            surveyed = link.perceive(state, t_min, scenario.workspace_radius_nm, noise_gen) if faults else state
            link_kw = link_knowledge(link, cfg, step, t_min, plant) if faults else {}
            known = active if entering is None else ground_picture(active, entering, announce_steps)
            planned, info = plan(scenario, surveyed, known, previous, internal=True, **link_kw)
            previous = planned.z
            goals_now = link.deliver(step, t_min, planned.predicted.goals[0].to(torch.float64), plant.destinations)
            # a cleared plan is flown with the speed hold by every aircraft with a fresh uplink; a
            # fallback step's plan without it, in the field its candidates were scored in, unless an
            # aircraft did not receive it: then everyone flies the plain field (the fallback field is
            # uplinked with the plan; the loop has one field per step, and the plain one is the safer)
            fresh = link.age == 0
            flown = (hold_speed(plant, fresh) if info.speed_hold
                     else fallback_flight(plant, info.plain_field or not bool(fresh.all())))
            fly = None if entering is None else flying_in_chunk(active.unsqueeze(0), entering, cfg.steps_per_segment)
            with torch.inference_mode():
                if fly is None or bool(fly.all()):
                    part = rollout(flown, state.unsqueeze(0), goals_now[None, :, None, :], 1, cfg.steps_per_segment,
                                   active.unsqueeze(0), entry_step=entering, time_min=k0 * plant.dt)
                else:  # the aircraft in the air or entering in this segment alone, as simulate flies them
                    idx = fly.nonzero().squeeze(1)
                    part = rollout(flown.select(idx), state[idx].unsqueeze(0), goals_now[idx][None, :, None, :], 1,
                                   cfg.steps_per_segment, active[idx].unsqueeze(0),
                                   entry_step=entering[idx], time_min=k0 * plant.dt
                                   ).scatter(idx, scenario.n_aircraft, state, goals_now)
            try:
                check_finite(part, scenario.ids, where=f"MPC step {step}", start_time_min=t_min)
            except NumericalError as exc:
                numerical = exc
                break
            infos.append(info)
            zs.append(planned.z)
            parts.append(part)
            state, active = part.states[0, :, -1], part.active[0, :, -1]
            if bar is not None:
                bar.update(1)
                bar.set_postfix(cost=f"{info.best_cost:.1f}", flying=int(active.sum()))
    except KeyboardInterrupt:
        complete = False
        if not parts:
            raise
    finally:
        if bar is not None:
            bar.close()
    if numerical is not None and not parts:
        raise numerical
    result = _result(scenario, cfg, parts, infos, zs, started, complete and numerical is None,
                     link.record() if faults else None,
                     None if wind is None else {"config": asdict(wind), "seed": wind_seed},
                     None if numerical is None else str(numerical))
    if numerical is not None:
        numerical.partial = result  # the run up to the last finite step, for the caller to save
        raise numerical
    return result


def ground_picture(active: torch.Tensor, entering: torch.Tensor, announce_steps: int) -> torch.Tensor | Announced:
    """What the ground knows at a step: the ``(A,)`` flying aircraft ``active``, and of the aircraft
    entering ``entering`` samples from now, those announced (``0 < entering <= announce_steps``); just
    ``active`` when none is."""
    announced = (entering > 0) & (entering <= announce_steps)
    if not bool(announced.any()):
        return active
    return Announced(active, torch.where(announced, entering, torch.zeros_like(entering)))


def _result(scenario: Scenario, cfg: MPCConfig, parts: list[Trajectory], infos: list[PlanInfo],
            zs: list[torch.Tensor], started: float, complete: bool, faults: dict | None, wind: dict | None,
            error: str | None) -> RunResult:
    """The :class:`RunResult` of the executed segments ``parts``, with their metrics."""
    traj = concat_trajectories(parts)
    metrics = scenario_metrics(traj, scenario)
    metrics.wall_time_s = time.perf_counter() - started
    goals = traj.goals[0]  # (A, steps, 3) the goals actually flown
    goals = torch.cat((goals[..., :2] * scenario.workspace_radius_nm, goals[..., 2:]), -1)
    return RunResult(scenario, cfg, traj, metrics, goals, infos, sum(i.plan_time_s for i in infos), complete,
                     applied_z=torch.stack(zs), faults=faults, wind=wind, error=error)
