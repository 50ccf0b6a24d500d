"""One encounter's row of ``results.jsonl``, computed from its :class:`~nftorch.RunResult`.

Row fields (interface units; None where undefined):

* ``id``, ``scenario`` (the scenario's name), ``source`` (what it was built from), ``seed`` (the
  planner seed; fault noise uses it too), ``n_aircraft``;
* ``los_pairs`` (aircraft pairs that lost separation at least once) and ``los_pair_ids``;
  ``closest_approach_nm`` (smallest centre distance of two flying aircraft; None for one aircraft);
* ``all_arrived``, ``arrived`` (how many);
* ``mean_delay_min`` / ``max_delay_min`` over the arrived aircraft: arrival time minus the direct
  time ``(direct - Delta) / initial speed`` (:func:`nftorch.metrics.delays_min`, the traffic
  benchmark's delay), ``Delta`` the run's ``arrival_radius_nm``, so an aircraft flying straight at
  constant speed has delay 0 (to within a sample);
* ``mean_extra_path`` / ``max_extra_path`` over the arrived aircraft: flown path over direct
  distance minus 1 (``Metrics.extra_path_fraction``);
* ``envelope_violation_fraction``: aircraft-samples outside the speed envelope;
* flyability (``Metrics``' fields of the same names, None where nothing was flown; rows written
  before they existed lack them): ``min_speed_kt`` / ``max_speed_kt``, the slowest and fastest flown
  speed; ``max_envelope_excess_kt``, how far a speed lies outside the envelope (0 inside);
  ``max_accel_kt_s``, the largest speed change per second; ``max_turn_rate_deg_min``; ``max_bank_ratio``,
  the tangent of the bank the sharpest turn needs at its flown speed over ``tan 30 deg`` (above 1:
  beyond the bank limit);
* fuel (:func:`nftorch.metrics.fuel_summary`: OpenAP, each aircraft's type, default A320, level at
  FL350; None without the optional ``openap`` package, or where nothing arrived):
  ``mean_extra_fuel_fraction``, the mean over the arrived aircraft of fuel burnt over the direct route
  at the filed speed's, minus 1; ``total_extra_fuel_kg``, their extra fuel summed;
* ``sector`` (a scenario with entries: a flow, a recorded day; None for a closed encounter): the TU Delft
  metrics of :mod:`nftorch.sector_metrics` over the scenario's measurement window
  (:func:`nftorch.flow.window_of`: a built-in flow's warm-up end to end, else the whole run):
  ``conflicts``, ``losses``, ``flight_hours``, ``conflicts_per_hour``, ``losses_per_hour``, ``ipr``,
  ``severity_mean`` / ``severity_max``, ``window_min``; ``unresolved_conflicts``, the same flow flown
  straight (:func:`nftorch.baseline.fly_straight`) over the same window, and ``dep`` against it;
* ``mpc_steps``, ``fallback_steps`' (how many steps had no feasible candidate and flew their fallback choice);
* ``plan_time_per_step_s``, ``wall_time_s`` (the encounter in its worker: build, plan, fly, metrics);
* ``error``: None, or ``"ErrorType: message"`` if the encounter failed (then most fields are None);
* ``trajectory``: the run directory written for it, relative to the campaign directory, or None.

The per-encounter means and maxima are computed here, the per-aircraft delay in :mod:`nftorch.metrics`.
"""

from __future__ import annotations

import math
from typing import Any

from ..metrics import delays_min
from .spec import Encounter

#: fields that differ between two runs of the same encounter (timings and bookkeeping)
VOLATILE_FIELDS = ("plan_time_per_step_s", "wall_time_s", "session", "finished_utc")

#: the flyability fields of a row, each the ``Metrics`` field of the same name
FLYABILITY_FIELDS = ("min_speed_kt", "max_speed_kt", "max_envelope_excess_kt", "max_accel_kt_s",
                     "max_turn_rate_deg_min", "max_bank_ratio")
#: the fuel fields of a row (:func:`nftorch.metrics.fuel_summary`'s of the same names)
FUEL_FIELDS = ("mean_extra_fuel_fraction", "total_extra_fuel_kg")
ROW_FIELDS = ("id", "scenario", "source", "seed", "n_aircraft", "los_pairs", "los_pair_ids",
              "closest_approach_nm", "all_arrived", "arrived", "mean_delay_min", "max_delay_min",
              "mean_extra_path", "max_extra_path", "envelope_violation_fraction", *FLYABILITY_FIELDS,
              *FUEL_FIELDS, "sector", "mpc_steps",
              "fallback_steps", "plan_time_per_step_s", "wall_time_s", "error", "trajectory")


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _mean_max(values) -> tuple[float | None, float | None]:
    vals = [v for v in values if v is not None and math.isfinite(v)]
    if not vals:
        return None, None
    return sum(vals) / len(vals), max(vals)


def empty_row(encounter: Encounter) -> dict[str, Any]:
    """A row with every field None except the encounter's own."""
    row: dict[str, Any] = {k: None for k in ROW_FIELDS}
    row.update(id=encounter.id, source=encounter.source, seed=encounter.seed)
    return row


def result_row(encounter: Encounter, result, wall_time_s: float) -> dict[str, Any]:
    """The row of a finished run (``result`` a :class:`~nftorch.RunResult`)."""
    m, sc = result.metrics, result.scenario
    delay = delays_min(m, tuple(ac.speed_kt for ac in sc.aircraft), result.config.model.arrival_radius_nm)
    mean_delay, max_delay = _mean_max(delay.values())
    mean_extra, max_extra = _mean_max(m.extra_path_fraction.values())
    steps = result.mpc_steps
    row = empty_row(encounter)
    row.update(
        scenario=sc.name, n_aircraft=sc.n_aircraft, los_pairs=m.los_count,
        los_pair_ids=[list(e["pair"]) for e in m.los_events],
        closest_approach_nm=_finite(m.min_separation_nm),
        all_arrived=bool(m.all_arrived), arrived=sum(t is not None for t in m.arrival_time_min.values()),
        mean_delay_min=mean_delay, max_delay_min=max_delay, mean_extra_path=mean_extra, max_extra_path=max_extra,
        envelope_violation_fraction=m.speed_violation_fraction, mpc_steps=steps,
        fallback_steps=len(result.fallback_steps),
        plan_time_per_step_s=result.plan_time_s / steps if steps else None,
        wall_time_s=wall_time_s, error=result.error)
    row.update({k: _finite(getattr(m, k)) for k in FLYABILITY_FIELDS})
    row.update(fuel_fields(result))
    row["sector"] = sector_fields(result)
    return row


def sector_fields(result) -> dict[str, Any] | None:
    """The row's ``sector`` of a finished run: None for a closed encounter (everyone in the air from t = 0)."""
    sc = result.scenario
    if not sc.has_entries:
        return None
    from ..baseline import fly_straight
    from ..flow import window_of
    from ..sector_metrics import domino_effect_parameter, flown_sector_metrics

    window = window_of(sc.name)
    m = flown_sector_metrics(result.trajectory, sc, window_min=window)
    unresolved = flown_sector_metrics(fly_straight(sc, dt_min=result.trajectory.dt,
                                                   arrival_radius_nm=result.config.model.arrival_radius_nm,
                                                   max_minutes=1e6), sc,
                                      window_min=window)
    return {**m.summary(), "unresolved_conflicts": unresolved.conflicts,
            "dep": _finite(domino_effect_parameter(m, unresolved))}


def fuel_fields(result) -> dict[str, float | None]:
    """The row's :data:`FUEL_FIELDS` of a finished run; None each without OpenAP."""
    import importlib.util

    if importlib.util.find_spec("openap") is None:
        return {k: None for k in FUEL_FIELDS}
    from ..metrics import fuel_summary

    fuel = fuel_summary(result.trajectory, result.scenario)
    return {"mean_extra_fuel_fraction": fuel.mean_extra_fuel_fraction, "total_extra_fuel_kg": fuel.total_extra_fuel_kg}


def needs_trajectory(row: dict[str, Any]) -> bool:
    """Is this an encounter whose trajectory is kept by default (a loss of separation or a non-arrival)?"""
    return bool(row.get("los_pairs")) or row.get("all_arrived") is False
