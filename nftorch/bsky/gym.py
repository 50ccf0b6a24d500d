"""BlueSky-Gym's horizontal conflict-resolution environments flown by nftorch, by BlueSky's MVP or straight.

``bluesky-gym`` 0.2.0 (the ``[gym]`` extra) runs BlueSky 1.1.1 in-process (``bluesky.traf``) behind a
Gymnasium interface. Two of its environments are horizontal conflict resolution for one agent aircraft,
``KL001``, among aircraft that fly straight:

* ``SectorCREnv-v0`` (``bluesky_gym/envs/sector_cr_env.py``): 5-15+ aircraft inside a random polygon
  around TU Delft (52.0 N, 4.4 E); the agent is headed at its waypoint ``env.wpts[0]`` on the polygon's
  edge, the others at theirs (a heading, no route). One action is ``(a_hdg, a_spd)`` in ``[-1, 1]^2``:
  ``HDG hdg + 22.5 a_hdg`` and ``SPD (cas + 20/3 a_spd) * 1.94384`` (``cas`` in m/s, so the step is
  ``20/3`` m/s = 12.96 kt of CAS, not the 20/3 kt of the constant's comment), then 5 BlueSky steps of
  ``DT 1`` s: 5 s. The episode is truncated when the agent leaves the polygon (200 steps at most).
* ``HorizontalCREnv-v0`` (``horizontal_cr_env.py``): the agent at (52 N, 4 E), altitude 0, heading
  north towards a waypoint 100-150 km due north; 5 intruders made by BlueSky's ``creconfs`` to lose
  separation with the agent 100-1000 s ahead. One action is ``a_hdg`` in ``[-1, 1]``: ``HDG hdg + 45
  a_hdg`` (no speed), then 10 steps of ``DT 5`` s: 50 s. It ends within 5 km of the waypoint (300 steps
  at most).

Both rewards are ``-0.1 |drift|`` per step (drift: heading minus the bearing to the waypoint, radians)
and ``-1`` per intruder within 5 nm of the agent at the step's end (``total_intrusions`` counts these
intruder-steps); the horizontal one adds ``+1`` on reaching the waypoint.

Both environments draw everything from numpy's *global* generator (``np.random``), not from the seed
``reset(seed=...)`` gives Gymnasium, so :func:`reset` seeds ``np.random`` with the episode's seed first.

**What the adapter reads** (:func:`picture`): BlueSky's traffic arrays (``lat``, ``lon``, ``hdg``, ``tas``,
``cas``), the agent's waypoint from the environment, and BlueSky's performance limits. Positions and
headings go into nftorch's plane with :class:`~nftorch.bsky.scn_import.ScnPlane` (the export's
:class:`~nftorch.bsky.mapping.BlueSkyMapping`, on BlueSky's sphere rotated so that the plane's centre
is at (0, 0) with north up: at 52 N a plain ``lon / 60`` would stretch east-west distances 1.62 times).
The centre is fixed for the episode: the sector environment's ``CENTER``, the agent's start in the
horizontal one. The agent is the one cooperative aircraft (its destination the waypoint, its filed
speed its TAS at the start); every other aircraft is ``cooperative: false`` (predicted at constant
velocity, never commanded). The environments count an intrusion at 5 nm between the agent and an
intruder and never between two intruders, so the 5 nm and a planning buffer
(:data:`SEPARATION_BUFFER_NM`, 0.5 nm) are given to the agent's pairs as ``r_agent + r_other``: the agent
gets ``5 + SEPARATION_BUFFER_NM - OTHER_RADIUS_NM`` and the others :data:`OTHER_RADIUS_NM`, so that
intruders passing close to each other (common at the sector's density) are not protected discs
overlapping at a plan step, which nftorch's scenarios refuse. Two other aircraft within ``2
OTHER_RADIUS_NM`` of each other: the one farther from the agent is left out of that picture.

**What it commands** (:func:`action_for`): a true track and TAS for the agent become the action that
makes the environment command them: the heading step ``(trk - hdg) / D_HEADING`` and, in the sector
environment, the CAS step (the TAS turned into CAS with the aircraft's own CAS/TAS ratio), each
clipped to ``[-1, 1]``: a command beyond one action's reach is approached over several actions.

**The policies** (:class:`NftorchPolicy`, :class:`MvpPolicy`, :class:`NftorchMvpPolicy`, :class:`StraightPolicy`):

* nftorch: :class:`~nftorch.bsky.plugin.NftorchController` (``RESO NFTORCH``'s controller, planner
  :func:`gym_config`: ``MPCConfig()`` with the on-board law :data:`GYM_LAW`; in the sector environment the
  saturated dipolar law without the default vehicle's MVP backup, whose escape and resume test switch each
  other on and off at the 6 s substep beside an aircraft on a near-parallel track: held for the 5 s actions,
  a heading command alternating about 8 deg action to action) plans with
  the ground MPC every ``T`` and whenever an aircraft it has not planned with appears, and its on-board
  loop is rolled out from BlueSky's state over the action's interval; the command is the loop's track and
  speed at the interval's end (the plugin's command is the law's rate held for one ASAS interval, ``h <=
  dt``; an action lasts 5 s or 50 s, and for ``h > dt`` the loop is rolled ``ceil(h / dt)`` substeps).
  In the horizontal environment, which has no speed action, the speed envelope is the agent's TAS
  +- 0.5 kt: nftorch plans heading only. Inside an intrusion the agent's zone is what fits
  (:func:`agent_radius_nm`); nftorch plans with it every :data:`REDUCED_REPLAN_S`, and between plans the
  plan in force is flown with the zone that fits at each action (its on-board loop rebuilt, same goals:
  ``NftorchPolicy._follow_zone``), so that the zone's edge stays at the intruder as the distance opens.
* MVP: BlueSky's own ``StateBased.detect`` (look-ahead ``asas_dtlookahead``, 5 nm, BlueSky's ``hpz``)
  and ``MVP.MVP`` (the resolution of one pair, margin ``asas_marh``) computed for the agent against
  every other aircraft, summed as ``MVP.resolve`` sums them, capped to the performance limits; heading
  and speed in the sector environment, heading only (BlueSky's ``RMETHH HDG``) in the horizontal one.
  The resolution is held while any of its pairs is not past its closest point of approach or is
  within ``5 nm * asas_marh`` (BlueSky's ``resumenav``), then the agent heads direct to its waypoint at
  its start CAS (BlueSky's return to the route).
* nftorch-mvp (:class:`NftorchMvpPolicy`): nftorch, with MVP's resolution (as above) flown while the plan
  in force is a fallback plan (no candidate kept the planned separation) and MVP has a resolution in force.
* straight: the zero action (hold heading and speed).

The environments run BlueSky 1.1.1, whose ``Windfield.getdata`` returns ``float(v)`` of a one-element
array for a scalar position: under numpy >= 2.3 that is a ``TypeError`` (numpy 2.2 warned), raised by
``traf.creconfs``, which ``HorizontalCREnv-v0`` calls at every reset. :func:`patch_windfield` wraps it
to return the element (the same value); :func:`make_env` applies it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .mapping import BlueSkyMapping, compass_to_math_deg, math_to_compass_deg
from .plugin import NftorchController, TrafficPicture
from .scn_import import ScnPlane

#: the two environments (Gymnasium ids, as ``bluesky_gym.register_envs`` registers them)
ENV_IDS = ("SectorCREnv-v0", "HorizontalCREnv-v0")
#: the agent's callsign in both environments (``ACTOR`` / ``'KL001'``)
AGENT = "KL001"
#: the environments' intrusion distance, nm (their ``INTRUSION_DISTANCE``)
INTRUSION_NM = 5.0
#: the protected radius given to the other aircraft (the agent's is ``INTRUSION_NM`` minus it)
OTHER_RADIUS_NM = 0.05
#: the gym vehicle's on-board law, per environment. In the sector environment, the saturated dipolar law
#: without the on-board MVP backup of the default vehicle (``dnf-mvp``): beside an aircraft on a near-parallel
#: track the backup's escape and its resume test switch each other on and off from one 6 s substep to the
#: next, and held for the environment's 5 s actions that is a heading command alternating about 8 deg from
#: action to action (the module docstring). The horizontal environment's 50 s action is read at the end of
#: a 9-substep rollout, where the backup does not show through; it keeps the backup without the default
#: vehicle's resume rule, the law its committed results were flown with (seeds 100-109, scratch: 0 intrusions
#: with ``dnf-mvp``, 9 with ``dnf-saturated``; ``dnf-mvp-resume`` not measured there)
GYM_LAW = {"SectorCREnv-v0": "dnf-saturated", "HorizontalCREnv-v0": "dnf-mvp"}
#: the gym's plan period T (min): the others fly straight, so nftorch's prediction of them is exact and a
#: plan goes stale only through the agent's own flight (BlueSky's against nftorch's vehicle)
GYM_PLAN_PERIOD_MIN = 3.0
#: the separation the agent plans for beyond the environments' 5 nm (nm): its zone is ``INTRUSION_NM +
#: SEPARATION_BUFFER_NM - OTHER_RADIUS_NM``, so that the difference between nftorch's prediction (6 s substeps,
#: its vehicle) and BlueSky's flight does not turn a plan that keeps 5 nm into an intrusion
SEPARATION_BUFFER_NM = 0.5
#: while the agent's zone is reduced (:func:`agent_radius_nm`), nftorch plans again this often (s), and at
#: once when the full zone fits again
REDUCED_REPLAN_S = 30.0


@dataclass(frozen=True)
class EnvSpec:
    """An environment's action: its heading step (deg), its CAS step (m/s; None: no speed action) and
    the simulated seconds one action lasts (``ACTION_FREQUENCY`` BlueSky steps of the ``DT`` its
    constructor stacks)."""

    env_id: str
    d_heading_deg: float
    d_cas_ms: float | None
    action_s: float


SPECS = {
    "SectorCREnv-v0": EnvSpec("SectorCREnv-v0", 22.5, 20.0 / 3.0, 5 * 1.0),
    "HorizontalCREnv-v0": EnvSpec("HorizontalCREnv-v0", 45.0, None, 10 * 5.0),
}


def gym_config(seed: int = 0, env_id: str = "SectorCREnv-v0"):
    """The planner the nftorch policy uses by default in ``env_id``: ``MPCConfig()`` with the vehicle's law
    ``GYM_LAW[env_id]``, the plan period :data:`GYM_PLAN_PERIOD_MIN` and ``seed``."""
    from ..planner import MPCConfig

    c = MPCConfig()
    return replace(c, seed=int(seed), sampling_time_min=GYM_PLAN_PERIOD_MIN,
                   model=replace(c.model, law=GYM_LAW[env_id]))


# ------------------------------------------------------------------------------ the environment
def patch_windfield() -> None:
    """Make BlueSky 1.1.1's ``Windfield.getdata`` return floats for a scalar position under numpy >= 2.3
    (the module docstring); idempotent."""
    from bluesky.traffic import windfield

    original = windfield.Windfield.getdata
    if getattr(original, "_nftorch_patched", False):
        return

    def getdata(self, userlat, userlon, useralt=0.0):
        if isinstance(userlat, (list, np.ndarray)):
            return original(self, userlat, userlon, useralt)
        vn, ve = original(self, np.array([userlat], dtype=float), np.array([userlon], dtype=float),
                          useralt if isinstance(useralt, float) else float(np.ravel(useralt)[0]))
        return float(np.ravel(vn)[0]), float(np.ravel(ve)[0])

    getdata._nftorch_patched = True
    windfield.Windfield.getdata = getdata


def make_env(env_id: str):
    """``gym.make(env_id)`` after registering bluesky-gym's environments and :func:`patch_windfield`."""
    import gymnasium as gym

    import bluesky_gym

    if env_id not in SPECS:
        raise ValueError(f"unknown environment {env_id!r}; known: {', '.join(ENV_IDS)}")
    patch_windfield()
    if env_id not in gym.registry:
        bluesky_gym.register_envs()
    return gym.make(env_id)


def reset(env, seed: int):
    """``env.reset(seed=seed)`` with numpy's global generator seeded first (the environments draw from it)."""
    np.random.seed(seed)
    return env.reset(seed=seed)


def target_latlon(env) -> tuple[float, float]:
    """The agent's waypoint (lat, lon) as the environment's reward measures drift to it."""
    u = env.unwrapped
    if hasattr(u, "wpt_lat"):  # HorizontalCREnv
        return float(u.wpt_lat[0]), float(u.wpt_lon[0])
    from bluesky_gym.envs import sector_cr_env

    lat, lon = sector_cr_env.fn.nm_to_latlong(sector_cr_env.CENTER, u.wpts[0])
    return float(lat), float(lon)


def plane_for(env) -> ScnPlane:
    """The episode's plane: centred on the sector environment's ``CENTER``, or on the agent's start."""
    import bluesky as bs

    u = env.unwrapped
    if hasattr(u, "wpts"):
        from bluesky_gym.envs import sector_cr_env

        lat, lon = (float(v) for v in sector_cr_env.CENTER)
    else:
        i = bs.traf.id2idx(AGENT)
        lat, lon = float(bs.traf.lat[i]), float(bs.traf.lon[i])
    return ScnPlane(lat, lon, BlueSkyMapping())


def agent_distances_nm(traf) -> np.ndarray:
    """Distance (nm) from the agent to every other aircraft, as the environments measure intrusions
    (``kwikqdrdist``)."""
    from bluesky.tools import geo

    i = traf.id2idx(AGENT)
    others = [j for j in range(traf.ntraf) if j != i]
    if not others:
        return np.zeros(0)
    _, d = geo.kwikqdrdist(np.full(len(others), traf.lat[i]), np.full(len(others), traf.lon[i]),
                           np.asarray(traf.lat)[others], np.asarray(traf.lon)[others])
    return np.atleast_1d(np.asarray(d, dtype=float))


# ------------------------------------------------------------------------------ state -> picture
@dataclass
class AgentState:
    """What one step's picture is built from (BlueSky's units, one entry per aircraft; agent first)."""

    ids: list[str]
    lat: np.ndarray
    lon: np.ndarray
    hdg: np.ndarray  # compass, true
    tas_kt: np.ndarray
    lo_kt: float  # the agent's TAS limits (BlueSky's performance model at its altitude)
    hi_kt: float
    bank_deg: float
    accel_kt_s: float
    target: tuple[float, float]
    filed_kt: float

    @classmethod
    def from_traf(cls, traf, target: tuple[float, float], filed_kt: float) -> "AgentState":
        from bluesky.tools import aero

        i = traf.id2idx(AGENT)
        order = [i] + [j for j in range(traf.ntraf) if j != i]
        lo = _limits(traf, i, 0.0) / aero.kts
        hi = float(_limits(traf, i, 1.0e4)) / aero.kts
        return cls([traf.id[j] for j in order], np.asarray(traf.lat, dtype=float)[order].copy(),
                   np.asarray(traf.lon, dtype=float)[order].copy(), np.asarray(traf.hdg, dtype=float)[order].copy(),
                   np.asarray(traf.tas, dtype=float)[order] / aero.kts, lo, hi,
                   float(np.degrees(traf.ap.bankdef[i])), float(traf.perf.axmax[i]) / aero.kts, target, float(filed_kt))


def _limits(traf, i: int, tas_ms: float) -> float:
    """BlueSky's performance limits applied to one TAS command for aircraft ``i`` (m/s): 0 gives the lowest
    TAS it may fly, a large value the highest (as ``RESO NFTORCH``'s picture reads them)."""
    n = traf.ntraf
    alt = np.asarray(traf.alt, dtype=float).copy()
    spd = np.full(n, float(tas_ms))
    return float(np.asarray(traf.perf.limits(spd, np.zeros(n), alt, np.zeros(n))[0], dtype=float)[i])


def picture(state: AgentState, plane: ScnPlane, *, speed_hold: bool = False) -> TrafficPicture:
    """The agent (cooperative, to its waypoint) and the others (non-cooperative) in nftorch's plane.

    ``speed_hold``: the speed envelope is the agent's TAS +- 0.5 kt (an environment without a speed action).
    Another aircraft within ``2 OTHER_RADIUS_NM`` of an earlier-listed other aircraft nearer the agent is
    left out (nftorch refuses overlapping protected discs)."""
    n = len(state.ids)
    xy = [plane.xy_nm(float(a), float(o)) for a, o in zip(state.lat, state.lon)]
    x = np.array([p[0] for p in xy])
    y = np.array([p[1] for p in xy])
    h = np.array([plane.heading_deg(float(a), float(o), float(c)) for a, o, c in zip(state.lat, state.lon, state.hdg)])
    dx, dy = plane.xy_nm(*state.target)
    keep = [0]
    for j in sorted(range(1, n), key=lambda j: math.hypot(x[j] - x[0], y[j] - y[0])):
        if all(math.hypot(x[j] - x[k], y[j] - y[k]) > 2.0 * OTHER_RADIUS_NM for k in keep[1:]):
            keep.append(j)
    keep.sort()
    k = np.array(keep)
    m = len(k)
    lo, hi = state.lo_kt, state.hi_kt
    if speed_hold:
        lo, hi = state.tas_kt[0] - 0.5, state.tas_kt[0] + 0.5
    dest_x = np.full(m, np.nan)
    dest_y = np.full(m, np.nan)
    dest_x[0], dest_y[0] = dx, dy
    radius = np.full(m, OTHER_RADIUS_NM)
    radius[0] = agent_radius_nm(np.hypot(x[k[1:]] - x[0], y[k[1:]] - y[0]))
    coop = np.zeros(m, dtype=bool)
    coop[0] = True
    filed = state.tas_kt[k].copy()
    filed[0] = state.filed_kt if not speed_hold else state.tas_kt[0]
    return TrafficPicture([state.ids[i] for i in k], x[k], y[k], h[k], state.tas_kt[k].copy(), filed, dest_x, dest_y,
                          radius, coop, np.full(m, lo), np.full(m, hi), np.full(m, state.bank_deg),
                          np.full(m, state.accel_kt_s))


def full_radius_nm() -> float:
    """The agent's protected radius outside an intrusion: ``INTRUSION_NM + SEPARATION_BUFFER_NM -
    OTHER_RADIUS_NM``."""
    return INTRUSION_NM + SEPARATION_BUFFER_NM - OTHER_RADIUS_NM


def agent_radius_nm(distances_nm) -> float:
    """The agent's protected radius: :func:`full_radius_nm` (5 nm and the planning buffer, less
    ``OTHER_RADIUS_NM``), or, inside an intrusion (another aircraft nearer than that), what fits: the nearest distance minus ``OTHER_RADIUS_NM`` and a 0.05 nm
    margin (at least 0.05 nm). nftorch refuses a scenario with overlapping protected discs, and the
    environments start aircraft anywhere, 5 nm apart or not: the reduced zone lets nftorch plan out of the
    intrusion (its field repels most strongly at the edge of the zone) instead of not planning at all."""
    full = full_radius_nm()
    d = np.asarray(distances_nm, dtype=float)
    if d.size == 0:
        return full
    return float(min(full, max(0.05, float(d.min()) - OTHER_RADIUS_NM - 0.05)))


# ------------------------------------------------------------------------------ command -> action
def wrap180(a: float) -> float:
    return (float(a) + 180.0) % 360.0 - 180.0


def action_for(spec: EnvSpec, hdg_deg: float, cas_ms: float, tas_ms: float, trk_deg: float,
               target_tas_ms: float | None) -> np.ndarray:
    """The action making the environment command true track ``trk_deg`` (compass) and, with a speed action,
    TAS ``target_tas_ms``, from the agent's heading ``hdg_deg``, CAS and TAS (m/s); clipped to [-1, 1]."""
    a_hdg = float(np.clip(wrap180(trk_deg - hdg_deg) / spec.d_heading_deg, -1.0, 1.0))
    if spec.d_cas_ms is None:
        return np.array([a_hdg])
    a_spd = 0.0
    if target_tas_ms is not None:
        target_cas = target_tas_ms * (cas_ms / tas_ms if tas_ms > 0 else 1.0)
        a_spd = float(np.clip((target_cas - cas_ms) / spec.d_cas_ms, -1.0, 1.0))
    return np.array([a_hdg, a_spd])


# ------------------------------------------------------------------------------ the policies
class StraightPolicy:
    """The zero action: hold heading and speed."""

    name = "straight"

    def reset(self, env, seed: int) -> None:
        self.spec = SPECS[env.spec.id]

    def act(self, env) -> np.ndarray:
        return np.zeros(1 if self.spec.d_cas_ms is None else 2)

    def stats(self) -> dict:
        return {}


class _TargetPolicy:
    """Common to the policies that fly the agent towards a track and speed."""

    def reset(self, env, seed: int) -> None:
        import bluesky as bs

        self.spec = SPECS[env.spec.id]
        self.target = target_latlon(env)
        i = bs.traf.id2idx(AGENT)
        self.start_cas_ms = float(bs.traf.cas[i])
        from bluesky.tools import aero

        self.filed_kt = float(bs.traf.tas[i]) / aero.kts
        self.t_s = 0.0

    def _action(self, trk_deg: float, tas_ms: float | None) -> np.ndarray:
        import bluesky as bs

        i = bs.traf.id2idx(AGENT)
        return action_for(self.spec, float(bs.traf.hdg[i]), float(bs.traf.cas[i]), float(bs.traf.tas[i]),
                          trk_deg, tas_ms)


class NftorchPolicy(_TargetPolicy):
    """nftorch's ground MPC and on-board loop for the agent (:class:`~nftorch.bsky.plugin.NftorchController`);
    a new controller, seeded with the episode's seed, per episode."""

    name = "nftorch"

    def __init__(self, config: Any = None, *, follow_zone: bool = True):
        self.config = config
        self.follow_zone = follow_zone

    def reset(self, env, seed: int) -> None:
        super().reset(env, seed)
        self.plane = plane_for(env)
        config = gym_config(seed, self.spec.env_id) if self.config is None else replace(self.config, seed=int(seed))
        self.controller = NftorchController(config,
                                            workspace_radius_nm=300.0, mapping=self.plane.mapping)
        self.uncontrolled = 0
        self.reduced_plans = 0
        self.zone_follows = 0
        self._reduced = False
        self._replan_at = 0.0

    def command(self, state: AgentState, h_s: float) -> tuple[float, float] | None:
        """(true track deg, TAS kt) for the agent over the next ``h_s`` seconds, or None (no plan)."""
        pic = picture(state, self.plane, speed_hold=self.spec.d_cas_ms is None)
        reduced = pic.radius_nm[0] < full_radius_nm() - 1e-9
        ctrl = self.controller
        step = ctrl._step
        forced = None
        if step is not None and ((self._reduced and not reduced) or (reduced and self.t_s >= self._replan_at)):
            # the full zone fits again after a plan with it reduced, or the agent is inside an intrusion:
            # plan now (the plan in force made due)
            forced = ctrl._step = replace(step, t_s=self.t_s - ctrl.config.sampling_time_min * 60.0)
        if self.follow_zone and forced is None and step is not None:
            self._follow_zone(pic)
        plans = ctrl.plans
        cmd = ctrl.update(self.t_s, pic, h_s)
        if forced is not None and ctrl._step is forced:  # refused: the plan in force goes on as it was
            ctrl._step = step
            cmd = ctrl.update(self.t_s, pic, h_s)
        if ctrl.plans != plans:  # a new plan
            self._reduced = reduced
            self.reduced_plans += int(reduced)
            if reduced:
                self._replan_at = self.t_s + REDUCED_REPLAN_S
        step = self.controller._step
        if step is None or not cmd.controlled[0]:
            return None
        trk_plane, tas = float(cmd.trk_deg[0]), float(cmd.tas_kt[0])
        dt_s = step.flown.dt * 60.0
        if h_s > dt_s + 1e-9:
            trk_plane, tas = self._rolled(pic, h_s, dt_s)
        return self.plane.compass_deg(float(state.lat[0]), float(state.lon[0]), compass_to_math_deg(trk_plane)), tas

    def _follow_zone(self, pic: TrafficPicture) -> None:
        """The plan in force flown with the agent's zone of this picture: its on-board loop rebuilt (same
        goals) when the zone differs from the one it was planned with, so that inside an intrusion the zone's
        edge stays at the nearest intruder as the distance changes and the field keeps pushing the agent out."""
        import torch

        from ..rollout import fallback_flight, hold_speed

        ctrl = self.controller
        step = ctrl._step
        if AGENT in ctrl._arrived or ctrl._planner is None or list(pic.ids) != step.ids:
            return
        k = step.ids.index(AGENT)
        if abs(step.scenario.aircraft[k].radius_nm - float(pic.radius_nm[0])) < 1e-3:
            return
        seen = np.ones(len(pic.ids), dtype=bool)
        scenario = ctrl.scenario(pic, seen, pic.cooperative.copy())
        plant = ctrl._planner.closed_loop(scenario, torch.float64)
        info = step.info
        flown = hold_speed(plant, True) if info.speed_hold else fallback_flight(plant, info.plain_field)
        ctrl._step = replace(step, scenario=scenario, flown=flown)
        self.zone_follows += 1

    def _rolled(self, pic: TrafficPicture, h_s: float, dt_s: float) -> tuple[float, float]:
        """The on-board loop of the plan in force rolled ``ceil(h / dt)`` substeps from the picture (as
        :meth:`NftorchController.update` rolls one), read at ``h``: (plane compass track, TAS kt)."""
        import torch

        from ..rollout import rollout

        ctrl = self.controller
        step = ctrl._step
        R = ctrl.workspace_radius_nm
        x0, where = ctrl.step_state(pic)
        active = torch.tensor([i is not None and cs not in ctrl._arrived for cs, i in zip(step.ids, where)],
                              dtype=torch.bool)
        T_s = ctrl.config.sampling_time_min * 60.0
        seg = min(int((self.t_s - step.t_s + 1e-6) // T_s), step.goals.shape[1] - 1)
        K = int(math.ceil(h_s / dt_s - 1e-9))
        with torch.inference_mode():
            part = rollout(step.flown, x0.unsqueeze(0), step.goals[:, seg][None, :, None, :], 1, K, active.unsqueeze(0))
        k = step.ids.index(AGENT)
        s = part.states[0, k]
        f = h_s / dt_s
        lo = min(int(f), K - 1)
        w = f - lo
        theta = float(s[lo, 2] + (s[lo + 1, 2] - s[lo, 2]) * w)
        u_kt = float(s[lo, 3] + (s[lo + 1, 3] - s[lo, 3]) * w) * 60.0 * R
        return math_to_compass_deg(math.degrees(theta)), float(np.clip(u_kt, pic.lo_kt[0], pic.hi_kt[0]))

    def act(self, env) -> np.ndarray:
        import bluesky as bs

        from bluesky.tools import aero

        state = AgentState.from_traf(bs.traf, self.target, self.filed_kt)
        c = self.command(state, self.spec.action_s)
        self.t_s += self.spec.action_s
        if c is None:
            self.uncontrolled += 1
            return np.zeros(1 if self.spec.d_cas_ms is None else 2)
        return self._action(c[0], c[1] * aero.kts)

    def stats(self) -> dict:
        c = self.controller
        return {"plans": c.plans, "refused": len(c.refused), "fallback": sum(e["fallback"] for e in c.log),
                "uncontrolled_steps": self.uncontrolled, "reduced_zone_plans": self.reduced_plans,
                "zone_follows": self.zone_follows, "plan_s": round(sum(e["plan_time_s"] for e in c.log), 1)}


@dataclass
class _MvpPairs:
    """The MVP resolution in force: its velocity change and the pairs it resolves."""

    dv: np.ndarray = field(default_factory=lambda: np.zeros(2))
    pairs: set = field(default_factory=set)


class MvpPolicy(_TargetPolicy):
    """BlueSky's MVP for the agent (the module docstring): ``StateBased.detect`` and ``MVP.MVP`` of
    bluesky-simulator 1.1.1 on BlueSky's traffic, the agent the only aircraft resolving."""

    name = "mvp"

    def reset(self, env, seed: int) -> None:
        super().reset(env, seed)
        self.resolving = 0
        self.active: set[str] = set()
        self.trk_deg = None
        self.tas_ms = None

    def resolution(self, traf) -> tuple[float, float] | None:
        """BlueSky's MVP (track deg, ground speed m/s) for the agent, or None without a conflict in force."""
        import bluesky as bs
        from bluesky.tools import aero, geo
        from bluesky.traffic.asas import MVP, StateBased

        i = traf.id2idx(AGENT)
        n = traf.ntraf
        rpz = np.full(n, INTRUSION_NM * aero.nm)
        hpz = np.full(n, float(bs.settings.asas_pzh) * aero.ft)
        dtlook = np.full(n, float(bs.settings.asas_dtlookahead))
        confpairs, _, _, _, qdr, dist, _, tcpa, tlos = StateBased.detect(None, traf, traf, rpz, hpz, dtlook)
        conf = _Conf(rpz, hpz, dtlook)
        me = _MvpSelf(float(bs.settings.asas_marh), float(bs.settings.asas_marv))
        dv = np.zeros(3)
        mine = []
        for (a, b), q, d, tc, tl in zip(confpairs, qdr, dist, tcpa, tlos):
            if a != AGENT:
                continue
            j = traf.id2idx(b)
            dv_mvp, _ = MVP.MVP(me, traf, traf, conf, q, d, tc, tl, i, j)
            dv_mvp[2] = 0.5 * dv_mvp[2]
            dv -= dv_mvp
            mine.append(b)
        if mine:
            v = np.array([traf.gseast[i], traf.gsnorth[i]]) + dv[:2]
            trk = math.degrees(math.atan2(v[0], v[1])) % 360.0
            gs = float(np.hypot(v[0], v[1])) if self.spec.d_cas_ms is not None else float(traf.gs[i])
            gs = float(np.clip(gs, traf.perf.vmin[i], traf.perf.vmax[i]))
            self.trk_deg, self.tas_ms = trk, gs
            self.active |= set(mine)
        # BlueSky's resumenav: a pair stays in force until past its CPA and outside rpz * marh
        still = set()
        for b in self.active:
            j = traf.id2idx(b)
            if j < 0:
                continue
            qd, dd = geo.kwikqdrdist(traf.lat[i], traf.lon[i], traf.lat[j], traf.lon[j])
            dd = float(np.ravel(dd)[0]) * aero.nm
            qd = math.radians(float(np.ravel(qd)[0]))
            drel = np.array([math.sin(qd) * dd, math.cos(qd) * dd])
            vrel = np.array([traf.gseast[j] - traf.gseast[i], traf.gsnorth[j] - traf.gsnorth[i]])
            past_cpa = float(drel @ vrel) > 0.0
            if not past_cpa or dd < INTRUSION_NM * aero.nm * float(bs.settings.asas_marh):
                still.add(b)
        self.active = still
        if not self.active:
            self.trk_deg = self.tas_ms = None
            return None
        return self.trk_deg, self.tas_ms

    def act(self, env) -> np.ndarray:
        import bluesky as bs
        from bluesky.tools import geo

        traf = bs.traf
        r = self.resolution(traf)
        if r is not None:
            self.resolving += 1
            return self._action(r[0], r[1])
        i = traf.id2idx(AGENT)
        qdr, _ = geo.kwikqdrdist(traf.lat[i], traf.lon[i], self.target[0], self.target[1])
        tas = self.start_cas_ms * float(traf.tas[i]) / float(traf.cas[i]) if traf.cas[i] > 0 else None
        return self._action(float(np.ravel(qdr)[0]) % 360.0, tas)

    def stats(self) -> dict:
        return {"resolving_steps": self.resolving}


@dataclass
class _Conf:
    rpz: np.ndarray
    hpz: np.ndarray
    dtlookahead: np.ndarray


@dataclass
class _MvpSelf:
    """The two attributes of BlueSky's ``MVP`` that ``MVP.MVP`` reads (``asas_marh``, ``asas_marv``)."""

    resofach: float
    resofacv: float


class NftorchMvpPolicy(NftorchPolicy):
    """nftorch, with BlueSky's MVP as the agent's escape while the plan in force is a fallback plan.

    A fallback plan is one the ground MPC flies because no candidate kept the planned separation
    (:attr:`~nftorch.planner.PlanInfo.fallback`): the field alone then steers the agent among aircraft that
    fly straight whatever it does. Over such a plan, whenever MVP (:class:`MvpPolicy`'s detection and
    resolution, with its resume rule) has a resolution in force for the agent, the agent flies MVP's
    resolution; otherwise, and over every cleared plan, it flies nftorch's command. MVP's detection runs at
    every action so its pairs are in force as they would be under MVP alone."""

    name = "nftorch-mvp"

    def reset(self, env, seed: int) -> None:
        super().reset(env, seed)
        self._mvp = MvpPolicy()
        self._mvp.reset(env, seed)
        self.mvp_steps = 0

    def act(self, env) -> np.ndarray:
        import bluesky as bs

        escape = self._mvp.resolution(bs.traf)  # every action: MVP's pairs and resume rule stay current
        action = super().act(env)
        step = self.controller._step
        if escape is not None and step is not None and bool(step.info.fallback):
            self.mvp_steps += 1
            return self._action(escape[0], escape[1])
        return action

    def stats(self) -> dict:
        return {**super().stats(), "mvp_escape_steps": self.mvp_steps}


POLICIES = {"nftorch": NftorchPolicy, "nftorch-mvp": NftorchMvpPolicy, "mvp": MvpPolicy, "straight": StraightPolicy}


# ------------------------------------------------------------------------------ an episode
def run_episode(env, policy, seed: int) -> dict:
    """One seeded episode: the environment's own totals (reward, intrusions, mean drift in rad), the
    steps, the agent's closest approach (nm, at the ends of the actions, where the
    environments count intrusions) and the policy's counters."""
    import bluesky as bs

    reset(env, seed)
    policy.reset(env, seed)
    closest = math.inf  # measured where the environments count intrusions: after each action
    steps, done, info, terminated = 0, False, {}, False
    while not done:
        _, _, terminated, truncated, info = env.step(policy.act(env))
        steps += 1
        done = terminated or truncated
        if bs.traf.ntraf and bs.traf.id2idx(AGENT) >= 0:
            closest = min(closest, float(np.min(agent_distances_nm(bs.traf), initial=np.inf)))
    return {"seed": int(seed), "reward": float(info["total_reward"]), "intrusions": int(info["total_intrusions"]),
            "drift_rad": float(info["average_drift"]), "steps": steps, "reached": bool(terminated),
            "closest_nm": closest, **policy.stats()}
