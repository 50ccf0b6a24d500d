"""Steady-state synthetic traffic through a circular sector: the built-in ``flow-D-sSEED``.

The Delft studies hold traffic at a density ``D`` in aircraft per 10,000 nm^2 over hours. Here the
sector is the disc of radius ``S = 100`` nm at the origin (area ``pi S^2 = 31,416`` nm^2, so ``D = 5``
is 15.7 aircraft in the air on average), flown for a warm-up and then ``hours`` (3) of measurement.

The flow, per aircraft (all draws from ``numpy.random.default_rng([seed, 36])``, no global state):

* **Entry times:** a Poisson process of rate ``lambda`` on ``[0, warm-up + 60 hours)``: a Poisson
  count, then sorted uniform times, rounded to the 0.1 min grid the vehicles are integrated on (so an
  entry is flown when drawn; two may share an instant). ``lambda = N / E[T]`` holds ``N = D pi S^2 / 10^4`` aircraft in the
  air on average (Little's law, ``E[T]`` the mean nominal crossing time).
* **Entry point:** at a bearing uniform in ``[0, 360)`` deg on the sector's boundary.
* **Direction:** at an angle ``alpha`` off the inward normal with density ``cos(alpha)`` on
  ``|alpha| <= alpha_max`` (Lambert's cosine law). With uniform bearings this is the isotropic uniform
  line process: straight tracks at constant speed then fill the disc uniformly, in position and in
  direction. ``alpha_max = arccos(c_min / 2S)`` drops grazing chords shorter than ``c_min`` (20 nm:
  0.5 % of tracks, all more than 99.5 nm from the centre).
* **Crossing chord:** ``c = 2 S cos(alpha)``, density ``c / (2 S sin(alpha_max) sqrt(4 S^2 - c^2))``
  on ``[c_min, 2S]``; mean ``S (alpha_max + sin(alpha_max) cos(alpha_max)) / sin(alpha_max)``
  (157.8 nm; ``pi S / 2`` = 157.1 nm untruncated, Cauchy's formula). The destination is the chord's far
  end, on the boundary, with the track as destination heading.
* **Speed:** uniform in ``[400, 500]`` kt (inside the default envelope [366, 540] kt and its hold),
  held: the nominal crossing time is ``T = c / V``, ``E[T] = E[c] ln(500/400) / 100`` h = 21.1 min;
  the longest is 200 nm at 400 kt, 30 min, the default warm-up (after it, the number in the air of
  this M/G/infinity flow is stationary).
* **Entry rule:** an aircraft's entry is *delayed* (on the 0.1 min grid, at most 30 min) until, on the
  nominal straight tracks, it keeps ``r_i + r_j`` from every aircraft in the air for its first
  ``entry_lead_min`` (1 min) in the air: no aircraft starts inside another's protected disc, aircraft
  entering at one instant never overlap, and none enters into a loss of separation under a minute
  away. Pairs are checked in both directions (an earlier-processed aircraft delayed past a later
  one's entry is checked at its own entry), so the rule holds for every pair of the result. Bearings,
  directions and speeds are untouched; the delays (``FlowSample.delay_min``) thin nothing, they only
  shift entries, more of them at higher density (docs/sector.md). The rule is on the unresolved
  tracks, and an aircraft that leaves within 5 min of an entry is also taken up to 2 min late (every
  0.25 min, :data:`LATE_MIN`): a resolved aircraft runs late, and without the allowance an aircraft
  could enter where another was just leaving (flow-5-s100: F0046 entered 1.2 nm from the
  exit point F0034 had left nominally 0.1 min before; the resolved F0034, half a minute late, was 4.4
  nm away). A resolving aircraft later than that, or off its track, may still be near an entry point.

The *workspace* (the domain the vehicles fly in) is a larger disc around the sector, 300 nm by
default: the on-board model is in units of the workspace radius and was tuned at 300 nm (its sensing
range ``3.5/300`` of it; in a 100 nm workspace a lone aircraft slows to 154 kt, docs/model.md,
ADS-B import), and its sensed boundary acts within a few ``0.1 R`` of the edge, so a workspace just
larger than the sector would put every entry and exit inside the boundary's field.

Counted, only the measurement window :func:`measurement_window` (warm-up end, end): pass it to
:func:`nftorch.sector_metrics.sector_metrics` as ``window_min``. Aircraft still in the air at its end
fly on to their exits; nothing enters after it.
"""

from __future__ import annotations

import math
import numbers
import re
from dataclasses import dataclass

import numpy as np

from .errors import ScenarioError

#: the sector's radius, nm
SECTOR_RADIUS_NM = 100.0
#: hours measured after the warm-up
HOURS = 3.0
#: the default warm-up, minutes: the longest nominal crossing (200 nm at 400 kt)
WARMUP_MIN = 30.0
#: the default speeds, kt (uniform)
SPEED_RANGE_KT = (400.0, 500.0)
#: each flow aircraft's exit gate (``Aircraft.exit_gate_nm``), nm: it has left the sector once abeam its exit
#: point within this distance, as a handover at the boundary; without it an aircraft displaced more than the
#: 2 nm arrival radius near its exit must come round again (flow-15-s100: loops of 50-100 nm, 12 % mean extra
#: path; with a 5 nm gate still 14 aircraft above 20 %, with 10 nm 5: docs/model.md, "Exit gates")
EXIT_GATE_NM = 10.0
#: the default workspace radius, nm (see the module docstring)
WORKSPACE_RADIUS_NM = 300.0
#: shortest crossing chord drawn, nm
MIN_CHORD_NM = 20.0
#: an entry keeps its nominal track clear of every other for this long, minutes
ENTRY_LEAD_MIN = 1.0
#: the entry rule also takes each aircraft that leaves within :data:`LEAVING_MIN` of an entry as if it
#: left up to this late, minutes, in steps of :data:`LATE_STEP_MIN`: a resolved aircraft runs late, and
#: one leaving late must not meet an aircraft entering where it leaves
LATE_MIN = 2.0
LATE_STEP_MIN = 0.25
LEAVING_MIN = 5.0
#: entry times are multiples of this, minutes: the default integration step (``ModelConfig.dt_min``),
#: at which simulate and the MPC loop enter an aircraft (substep ``round(enter_min / dt)``)
ENTRY_GRID_MIN = 0.1
#: the entry rule delays an entry by at most this, minutes
MAX_DELAY_MIN = 30.0
#: nm^2 of the density unit (aircraft per 10,000 nm^2)
DENSITY_AREA_NM2 = 1e4


@dataclass(frozen=True)
class FlowSample:
    """A sampled flow, in entry order (numpy arrays of one row per aircraft; interface units).

    enter_min: ``(N,)`` entry times, minutes (after the entry rule's delay).
    start_nm, dest_nm: ``(N, 2)`` entry and exit points on the sector's boundary.
    heading_deg: ``(N,)`` track, degrees counter-clockwise from east, in [0, 360).
    speed_kt: ``(N,)``.  chord_nm: ``(N,)`` start-to-exit distance.
    delay_min: ``(N,)`` how much the entry rule delayed each entry.
    rate_per_min: the Poisson rate ``lambda``; mean_crossing_min: ``E[T]``; target_in_air: ``N``
    held on average; window_min: the measurement window (warm-up end, end).
    """

    enter_min: np.ndarray
    start_nm: np.ndarray
    dest_nm: np.ndarray
    heading_deg: np.ndarray
    speed_kt: np.ndarray
    chord_nm: np.ndarray
    delay_min: np.ndarray
    rate_per_min: float
    mean_crossing_min: float
    target_in_air: float
    window_min: tuple[float, float]

    @property
    def n_aircraft(self) -> int:
        return int(self.enter_min.shape[0])

    def exit_min(self) -> np.ndarray:
        """``(N,)`` nominal exit times (straight track, held speed), minutes."""
        return self.enter_min + self.chord_nm / self.speed_kt * 60.0


def measurement_window(hours: float = HOURS, warmup_min: float = WARMUP_MIN) -> tuple[float, float]:
    """The window a flow is measured over, ``(warm-up end, end)`` in minutes from its start."""
    return float(warmup_min), float(warmup_min) + 60.0 * float(hours)


#: the built-in flows' names, ``flow-D-sSEED[-ncPERCENT]`` (:func:`nftorch.resolve_scenario` builds them)
FLOW_NAME = re.compile(r"flow-(\d{1,4}(?:\.\d{1,3})?)-s(\d{1,18})(?:-nc(\d{1,3}))?")


def window_of(name: str) -> tuple[float, float] | None:
    """The measurement window of the scenario named ``name``: a built-in flow's (the default hours and
    warm-up, :func:`measurement_window`), else None (the whole run is counted)."""
    return measurement_window() if isinstance(name, str) and FLOW_NAME.fullmatch(name) else None


def _on_grid(t):
    """Times (minutes) rounded to the entry grid, :data:`ENTRY_GRID_MIN`."""
    return np.round(np.asarray(t) / ENTRY_GRID_MIN) * ENTRY_GRID_MIN


def _positive(value, where: str, name: str, *, zero: bool = False) -> float:
    ok = not isinstance(value, bool) and isinstance(value, numbers.Real) and math.isfinite(value)
    if not ok or not (value >= 0 if zero else value > 0):
        raise ScenarioError(f"{where}: {name} must be a {'non-negative' if zero else 'positive'} finite "
                            f"number, got {value!r:.60}")
    return float(value)


def mean_chord_nm(sector_radius_nm: float = SECTOR_RADIUS_NM, min_chord_nm: float = MIN_CHORD_NM) -> float:
    """``E[c]`` of the cosine-law chords not shorter than ``min_chord_nm``, nm (module docstring)."""
    a = math.acos(min_chord_nm / (2.0 * sector_radius_nm))
    return sector_radius_nm * (a + math.sin(a) * math.cos(a)) / math.sin(a)


def _entry_clear(t: np.ndarray, p: np.ndarray, v: np.ndarray, duration: float, r: float,
                 acc_t: np.ndarray, acc_p: np.ndarray, acc_v: np.ndarray, acc_out: np.ndarray,
                 acc_r: np.ndarray, lead: float) -> np.ndarray:
    """Which of the candidate entry times ``t`` ``(J,)`` of a nominal track (entry point ``p``,
    velocity ``v`` nm/min, ``duration`` min in the air, protected radius ``r``) keep ``r + r_m`` from
    every accepted track ``m`` (entry ``acc_t``, point ``acc_p``, velocity ``acc_v``, exit ``acc_out``,
    radius ``acc_r``; ``(M,)``/``(M, 2)``) over the first ``lead`` minutes after the later of the two
    entries, both in the air. The minimum distance of two straight tracks over an interval is exact
    (the relative CPA clamped to it). Returns ``(J,)`` bool."""
    t_out = t + duration
    later = np.maximum(t[:, None], acc_t[None, :])  # (J, M)
    lo = later
    hi = np.minimum(np.minimum(later + lead, t_out[:, None]), acc_out[None, :])
    # relative position (this - m) at time s: c + w s
    c = (p[None, None, :] - v[None, None, :] * t[:, None, None]
         - acc_p[None, :, :] + acc_v[None, :, :] * acc_t[None, :, None])  # (J, M, 2)
    w = v[None, None, :] - acc_v[None, :, :]  # (1, M, 2)
    ww = np.maximum((w * w).sum(-1), 1e-12)
    s = np.clip(-(c * w).sum(-1) / ww, lo, np.maximum(lo, hi))
    d = np.hypot(c[..., 0] + w[..., 0] * s, c[..., 1] + w[..., 1] * s)
    bad = (lo <= hi) & (d < r + acc_r[None, :])
    return ~bad.any(1)


def sample_flow(density: float, seed: int, *, hours: float = HOURS, warmup_min: float = WARMUP_MIN,
                sector_radius_nm: float = SECTOR_RADIUS_NM,
                speed_range_kt: tuple[float, float] = SPEED_RANGE_KT, radius_nm: float = 2.5,
                min_chord_nm: float = MIN_CHORD_NM, entry_lead_min: float = ENTRY_LEAD_MIN,
                max_aircraft: int | None = None) -> FlowSample:
    """Sample the flow ``flow-{density}-s{seed}`` as arrays (module docstring for the distribution).

    Args:
        density: aircraft per 10,000 nm^2 held in the sector on average.
        seed: a non-negative integer; the flow is a deterministic function of the arguments.
        hours: measured hours after the warm-up; warmup_min: the warm-up, minutes.
        sector_radius_nm, speed_range_kt, radius_nm (protected radius), min_chord_nm, entry_lead_min:
            the flow's geometry, speeds and entry rule.
        max_aircraft: refuse a flow of more aircraft (one line naming the count, before the entry rule
            runs; ``resolve_scenario`` passes the scenario's limit); None: no limit here.
    """
    numeric = isinstance(density, numbers.Real) and not isinstance(density, bool)
    where = f"flow-{density:g}-s{seed!r:.20}" if numeric else f"flow-{density!r:.20}-s{seed!r:.20}"
    density = _positive(density, where, "density")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise ScenarioError(f"{where}: seed must be a non-negative integer, got {seed!r:.60}")
    hours = _positive(hours, where, "hours")
    warmup_min = _positive(warmup_min, where, "warmup_min", zero=True)
    S = _positive(sector_radius_nm, where, "sector_radius_nm")
    r = _positive(radius_nm, where, "radius_nm")
    lead = _positive(entry_lead_min, where, "entry_lead_min", zero=True)
    c_min = _positive(min_chord_nm, where, "min_chord_nm")
    if not c_min < 2.0 * S:
        raise ScenarioError(f"{where}: min_chord_nm {c_min} must be below the sector's diameter {2 * S}")
    lo_kt, hi_kt = (_positive(v, where, "speed_range_kt") for v in speed_range_kt)
    if not lo_kt < hi_kt:
        raise ScenarioError(f"{where}: speed_range_kt must be (lo, hi) with lo < hi, got {speed_range_kt!r}")
    limit = math.inf if max_aircraft is None else int(max_aircraft)

    a_max = math.acos(c_min / (2.0 * S))
    mean_inv_speed_min = math.log(hi_kt / lo_kt) / (hi_kt - lo_kt) * 60.0  # E[1/V], min per nm
    mean_crossing = mean_chord_nm(S, c_min) * mean_inv_speed_min
    target = density * math.pi * S * S / DENSITY_AREA_NM2
    rate = target / mean_crossing
    window = measurement_window(hours, warmup_min)

    rng = np.random.default_rng([int(seed), 36])
    n = int(rng.poisson(rate * window[1]))
    if n > limit:
        raise ScenarioError(f"{where}: {n} aircraft enter in {window[1]:g} min ({rate:.3g} per min to hold "
                            f"{target:.3g} in the air), at most {limit} supported")
    times = _on_grid(np.sort(rng.uniform(0.0, window[1], n)))
    bearing = rng.uniform(0.0, 2.0 * math.pi, n)
    alpha = np.arcsin((2.0 * rng.uniform(size=n) - 1.0) * math.sin(a_max))
    speed = rng.uniform(lo_kt, hi_kt, n)
    track = bearing + math.pi + alpha
    chord = 2.0 * S * np.cos(alpha)
    start = S * np.stack((np.cos(bearing), np.sin(bearing)), -1)
    unit = np.stack((np.cos(track), np.sin(track)), -1)
    vel = unit * (speed / 60.0)[:, None]  # nm/min
    duration = chord / (speed / 60.0)

    # the entry rule, in order of the drawn times
    enter = np.empty(n)
    radii = np.full(n, r)
    steps = _on_grid(np.arange(0.0, MAX_DELAY_MIN + 1e-9, ENTRY_GRID_MIN))
    chunks = [steps[:1]] + [steps[i:i + 25] for i in range(1, len(steps), 25)]  # no delay first
    shifts = np.arange(0.0, LATE_MIN + 1e-9, LATE_STEP_MIN)  # (S,) minutes late, 0 first
    for k in range(n):
        near = np.nonzero(enter[:k] + duration[:k] + LATE_MIN > times[k])[0]  # accepted, maybe not out yet
        out = enter[near] + duration[near]
        for cand in chunks:
            # the aircraft leaving within LEAVING_MIN of one of these entry times, each also taken late
            leaving = np.nonzero(out < times[k] + cand[-1] + LEAVING_MIN)[0]
            copies = np.concatenate((np.arange(near.size), np.tile(leaving, shifts.size - 1)))
            late = np.concatenate((np.zeros(near.size), np.repeat(shifts[1:], leaving.size)))
            m = near[copies]
            acc = (enter[m] + late, start[m], vel[m], out[copies] + late, radii[m], lead)
            ok = _entry_clear(times[k] + cand, start[k], vel[k], duration[k], r, *acc)
            if ok.any():
                enter[k] = _on_grid(times[k] + cand[int(np.argmax(ok))])
                break
        else:
            raise ScenarioError(f"{where}: no clear entry for aircraft {k + 1} within {MAX_DELAY_MIN:g} min "
                                f"of {times[k]:.3f} min: density {density:g} too high for the entry rule")
    order = np.argsort(enter, kind="stable")
    dest = start + unit * chord[:, None]
    heading = np.degrees(track) % 360.0
    return FlowSample(enter_min=enter[order], start_nm=start[order], dest_nm=dest[order],
                      heading_deg=np.where(heading >= 360.0, 0.0, heading)[order], speed_kt=speed[order],
                      chord_nm=chord[order], delay_min=(enter - times)[order], rate_per_min=rate,
                      mean_crossing_min=mean_crossing, target_in_air=target, window_min=window)


def flow_scenario_dict(density: float, seed: int, hours: float = HOURS, warmup_min: float = WARMUP_MIN, *,
                       workspace_radius_nm: float = WORKSPACE_RADIUS_NM, radius_nm: float = 2.5,
                       non_cooperative: float = 0.0, **flow) -> dict:
    """The flow as a scenario dict (``Scenario.from_dict``'s format), name ``flow-{density:g}-s{seed}``:
    aircraft ``F0001``... in entry order, each entering at ``enter_min`` at its entry point, heading
    and speed, its destination the exit point with the track as destination heading and an exit gate of
    :data:`EXIT_GATE_NM` (it has left once abeam the exit point within that distance). ``flow`` passes
    on to :func:`sample_flow`; its window is :func:`measurement_window` ``(hours, warmup_min)``.
    ``Scenario.from_dict(flow_scenario_dict(D, seed, ...))`` is the scenario; ``resolve_scenario``
    builds ``flow-D-sSEED[-ncP]`` so. (A dict, so that this module does not import
    :mod:`nftorch.scenario`, which imports it.)

    ``non_cooperative``: the fraction of aircraft flown ``cooperative=False`` (``round(fraction N)`` of
    them, a seeded choice from a stream of its own, so the flow itself is the same as without them);
    the name then ends in ``-nc{percent:g}``."""
    if (isinstance(non_cooperative, bool) or not isinstance(non_cooperative, numbers.Real)
            or not 0.0 <= non_cooperative <= 1.0):
        raise ScenarioError(f"flow: non_cooperative must be a fraction in [0, 1], got {non_cooperative!r:.60}")
    sample = sample_flow(density, seed, hours=hours, warmup_min=warmup_min, radius_nm=radius_nm, **flow)
    if not sample.n_aircraft:
        raise ScenarioError(f"flow-{density:g}-s{seed}: no aircraft enters (density too low for the window)")
    S = float(np.hypot(*sample.start_nm.T).max())
    if not S + radius_nm < workspace_radius_nm:
        raise ScenarioError(f"flow: workspace_radius_nm {workspace_radius_nm} must exceed the sector's "
                            f"radius plus the protected radius ({S:g} + {radius_nm:g} nm)")
    n = sample.n_aircraft
    free = np.zeros(n, dtype=bool)
    free[np.random.default_rng([int(seed), 36, 1]).permutation(n)[:round(non_cooperative * n)]] = True
    aircraft = []
    for k in range(n):
        (sx, sy), (dx, dy), h = sample.start_nm[k], sample.dest_nm[k], float(sample.heading_deg[k])
        aircraft.append({"id": f"F{k + 1:04d}", "x_nm": float(sx), "y_nm": float(sy), "heading_deg": h,
                         "speed_kt": float(sample.speed_kt[k]), "dest_x_nm": float(dx), "dest_y_nm": float(dy),
                         "dest_heading_deg": h, "radius_nm": float(radius_nm),
                         "enter_min": float(sample.enter_min[k]), "exit_gate_nm": EXIT_GATE_NM,
                         **({"cooperative": False} if free[k] else {})})
    suffix = f"-nc{100.0 * non_cooperative:g}" if non_cooperative else ""
    return {"name": f"flow-{density:g}-s{seed}{suffix}", "workspace_radius_nm": float(workspace_radius_nm),
            "aircraft": aircraft}
