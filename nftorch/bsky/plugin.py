"""nftorch as a BlueSky conflict-resolution method (``RESO NFTORCH``): the controller and its installation.

Two halves, so that installing needs no BlueSky:

* :class:`NftorchController` (this module; torch and nftorch, no BlueSky): given BlueSky's traffic as
  arrays (:class:`TrafficPicture`), it plans with nftorch's ground MPC every ``T`` minutes
  (:class:`~nftorch.planner.MPCPlanner`, default ``MPCConfig()``) and, between plans, evaluates the
  on-board closed loop from BlueSky's current state: the track and speed to command now.
* :mod:`nftorch.bsky.reso` (imports BlueSky): the ``ConflictResolution`` subclass ``NFTORCH`` that
  reads BlueSky's traffic, calls the controller every ASAS interval and hands its commands to BlueSky's
  autopilot-or-ASAS switch; and BlueSky's ``init_plugin``.

Discovery follows BlueSky's own plugin mechanism. :func:`install_plugin` (``nftorch bluesky-plugin
install [--workdir DIR]``) writes :data:`PLUGIN_FILE` into the work directory's ``plugins/``: a
BlueSky plugin file (``init_plugin`` returning ``{'plugin_name': 'NFTORCH', 'plugin_type': 'sim'}``)
that imports :mod:`nftorch.bsky.reso`; ``PLUGIN LOAD NFTORCH`` (or ``enabled_plugins`` in the
settings file) loads it and ``RESO NFTORCH`` selects it. In detached Python, importing
:mod:`nftorch.bsky.reso` after ``bs.init(...)`` registers the method without any file.

What is sent each BlueSky step, and why (docs/bluesky.md has the whole story): nftorch's executed
flight is the on-board law flying the uplinked goal from the aircraft's *true* state, re-planned every
``T``. So every ASAS interval ``h`` (``asas_dt``, 1 s in the fair settings) the controller maps
BlueSky's state of every aircraft it knows into nftorch's plane (:class:`~nftorch.bsky.mapping.ScnPlane`:
BlueSky's sphere turned so that the controller's centre is at (0, 0), north up there, then
:class:`~nftorch.bsky.mapping.BlueSkyMapping`; see "The centre" below),
rolls the step's closed loop (the plan's current segment goal, the speed hold or fallback flight of the
plan, the on-board MVP backup, the other aircraft as ADS-B gives them) out for one substep ``dt`` and
commands ``theta + (theta_1 - theta) h / dt`` and ``u + (u_1 - u) h / dt``: the law's turn rate and
acceleration held for ``h``. BlueSky turns at its bank limit and accelerates at its ``axmax`` towards
a commanded value, so a command that asks for no more than the vehicle's limits (the model's bank
limit is lowered to BlueSky's ``bankdef`` and its acceleration limit to ``axmax``) is reached within
``h`` and BlueSky flies the law's rates. (Commanding the planned trajectory's heading instead would be
open loop between plans: BlueSky's flight drifts from the prediction and nothing corrects it.)

The centre. nftorch flies in a plane around one centre (its workspace is the disc of
``workspace_radius_nm`` around it): :class:`NftorchController`'s ``center`` ``(lat, lon)``, or, with
none (BlueSky: the settings ``nftorch_center_lat``/``nftorch_center_lon`` unset and no ``NFTORCH
CENTER``), chosen when the controller first sees aircraft (:meth:`NftorchController.plane_for`): (0, 0)
if every position and destination of that traffic lies inside the workspace around (0, 0) (the frame of
``export-scn`` files and :func:`~nftorch.bsky.run_bluesky`, flown exactly as in that frame: the
identity plane, no heading turned), else the middle of its latitude and longitude ranges (as
``import-scn`` centres a file). Positions and headings go into the plane through it
(:meth:`TrafficPicture.from_latlon`), and the commanded track back out (true north at the aircraft,
:meth:`~nftorch.bsky.mapping.ScnPlane.compass_deg`), so nftorch flies a scenario around 47 N 8 E as it
flies the same scenario around (0, 0), within the mapping's error bounds
(:func:`~nftorch.bsky.mapping.mapping_error_bounds`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .mapping import BlueSkyMapping, ScnPlane, compass_to_math_deg, math_to_compass_deg, range_middle

#: the plugin file written into BlueSky's ``plugins/`` directory (BlueSky parses its ``init_plugin``)
PLUGIN_FILE = "nftorch_reso.py"
#: BlueSky's name of the plugin and of the resolution method
PLUGIN_NAME = "NFTORCH"

PLUGIN_SOURCE = '''"""nftorch's ground MPC as BlueSky conflict resolution: PLUGIN LOAD NFTORCH, then RESO NFTORCH.

Written by `nftorch bluesky-plugin install`; the code lives in the installed nftorch package
(nftorch/bsky/reso.py and plugin.py), so this file does not change when nftorch does."""
from nftorch.bsky.reso import NFTORCH, init_plugin as _init  # importing registers RESO NFTORCH


def init_plugin():
    _init()
    config = {"plugin_name": "NFTORCH", "plugin_type": "sim"}
    return config
'''


def bluesky_workdir(workdir: str | os.PathLike | None = None) -> Path:
    """BlueSky's work directory as BlueSky 1.1.1 chooses it (``bluesky.pathfinder``): ``workdir`` if
    given, else ``~/bluesky`` (BlueSky's default for an installed package)."""
    return Path(workdir).expanduser() if workdir else Path.home() / "bluesky"


def install_plugin(workdir: str | os.PathLike | None = None) -> Path:
    """Write :data:`PLUGIN_FILE` into ``<workdir>/plugins/`` (created if needed); returns its path."""
    plugins = bluesky_workdir(workdir) / "plugins"
    plugins.mkdir(parents=True, exist_ok=True)
    path = plugins / PLUGIN_FILE
    path.write_text(PLUGIN_SOURCE)
    return path


def configure(parser) -> None:
    """``nftorch bluesky-plugin install [--workdir DIR]``."""
    parser.add_argument("action", choices=("install",),
                        help="install: write the plugin file into BlueSky's work directory's plugins/")
    parser.add_argument("--workdir", metavar="DIR", default=None,
                        help="BlueSky's work directory (BlueSky's --workdir; default ~/bluesky, BlueSky's own default)")


def run(args) -> int:
    """Install the plugin file and say how to select it."""
    path = install_plugin(args.workdir)
    print(f"wrote {path}\nin BlueSky: PLUGIN LOAD {PLUGIN_NAME}, then RESO {PLUGIN_NAME} "
          f"(or add '{PLUGIN_NAME.lower()}' to enabled_plugins in BlueSky's settings.cfg)")
    return 0


# --------------------------------------------------------------------------- the controller
@dataclass
class TrafficPicture:
    """BlueSky's traffic in nftorch's plane, one entry per BlueSky aircraft.

    ids; x_nm, y_nm (``BlueSkyMapping.to_planar``); heading_deg (mathematical, from BlueSky's compass
    heading); tas_kt; filed_kt (the autopilot's target TAS: the speed the aircraft would fly without
    nftorch); dest_x_nm, dest_y_nm (NaN: no destination nftorch knows, a non-cooperative aircraft);
    radius_nm (BlueSky's ``rpz / 2``); cooperative (False also for BlueSky's ``RESOOFF`` aircraft);
    lo_kt, hi_kt (BlueSky's performance limits on TAS at the aircraft's altitude); bank_deg (BlueSky's
    ``bankdef``); accel_kt_s (BlueSky's ``axmax``); north_turn_deg (the plane's turn of true north at
    each aircraft, :meth:`~nftorch.bsky.mapping.ScnPlane.north_turn_deg`; None: zero, a picture made in
    the plane itself): headings in are turned by it, commanded tracks out by its opposite."""

    ids: list[str]
    x_nm: np.ndarray
    y_nm: np.ndarray
    heading_deg: np.ndarray
    tas_kt: np.ndarray
    filed_kt: np.ndarray
    dest_x_nm: np.ndarray
    dest_y_nm: np.ndarray
    radius_nm: np.ndarray
    cooperative: np.ndarray
    lo_kt: np.ndarray
    hi_kt: np.ndarray
    bank_deg: np.ndarray
    accel_kt_s: np.ndarray
    north_turn_deg: np.ndarray | None = None

    @classmethod
    def from_latlon(cls, ids: Sequence[str], lat, lon, hdg_compass, tas_kt, filed_kt, dest_lat, dest_lon,
                    radius_nm, cooperative, lo_kt, hi_kt, bank_deg, accel_kt_s,
                    mapping: BlueSkyMapping | None = None, plane: ScnPlane | None = None) -> "TrafficPicture":
        """BlueSky's arrays (degrees, true compass headings) in the plane ``plane`` (default: centred on
        (0, 0) with ``mapping``, the identity: ``x = lon / deg_per_nm``, ``y = lat / deg_per_nm``)."""
        if plane is not None and mapping is not None and plane.mapping != mapping:
            raise ValueError("from_latlon: give the mapping through the plane, not both")
        p = plane or ScnPlane(0.0, 0.0, mapping or BlueSkyMapping())
        f = lambda v: np.asarray(v, dtype=float).copy()  # noqa: E731
        x, y = p.planar(f(lat), f(lon))
        dx, dy = p.planar(f(dest_lat), f(dest_lon))
        turn = p.north_turns_deg(f(lat), f(lon))
        heading = compass_to_math_deg(f(hdg_compass)) if p.identity else compass_to_math_deg(f(hdg_compass) + turn)
        return cls(list(ids), x, y, heading, f(tas_kt), f(filed_kt), dx, dy, f(radius_nm),
                   np.asarray(cooperative, dtype=bool) & np.isfinite(dx) & np.isfinite(dy), f(lo_kt), f(hi_kt),
                   f(bank_deg), f(accel_kt_s), turn)

    def compass_deg(self, i: int, heading_deg: float) -> float:
        """nftorch's heading ``heading_deg`` of aircraft ``i`` as a true compass heading at its position
        (the inverse of the picture's turn of its heading)."""
        c = math_to_compass_deg(heading_deg)
        turn = 0.0 if self.north_turn_deg is None else float(self.north_turn_deg[i])
        if turn == 0.0:
            return c
        c = (c - turn) % 360.0
        return 0.0 if c >= 360.0 else c


@dataclass
class Commands:
    """What the controller asks of BlueSky for each aircraft of the picture: ``controlled`` (bool),
    and, where controlled, the track ``trk_deg`` (compass) and true airspeed ``tas_kt`` to fly now."""

    controlled: np.ndarray
    trk_deg: np.ndarray
    tas_kt: np.ndarray


@dataclass
class _Step:
    """One plan in force: the scenario it was made for, its goals per segment and the loop flown."""

    t_s: float
    scenario: Any
    goals: Any  # (A, N, 3) internal, float64
    flown: Any  # the ClosedLoop the aircraft fly (speed hold or fallback flight, as the plan says)
    z: Any
    info: Any
    ids: list[str]


class NftorchController:
    """nftorch's ground MPC and on-board loop flying BlueSky's traffic (see the module docstring).

    Args:
        config: the planner (default ``MPCConfig()``: T = 3 min, N = 6, the default vehicle); its
            vehicle's bank limit and acceleration limit are lowered to BlueSky's where BlueSky's are
            smaller (:meth:`vehicle`).
        workspace_radius_nm: nftorch's workspace, a disc around the centre in the plane; an aircraft
            whose protected disc is not inside it is not seen by nftorch (BlueSky flies it) and a
            destination outside it is unknown to nftorch.
        mapping: the planar -> BlueSky mapping (:class:`~nftorch.bsky.mapping.BlueSkyMapping`).
        center: ``(lat, lon)`` degrees of the plane's centre; None: chosen when the controller first
            sees aircraft (:meth:`plane_for`; the module docstring's "The centre").

    Attributes ``plans`` (the number of MPC steps so far), ``refused`` (plan steps nftorch could not make,
    with the reason: see :meth:`update`), ``log`` (one dict per plan step, with the plane's centre) and
    ``plane`` (the :class:`~nftorch.bsky.mapping.ScnPlane` in use; None until :meth:`plane_for` fixes it).
    """

    def __init__(self, config: Any = None, *, workspace_radius_nm: float = 300.0,
                 mapping: BlueSkyMapping | None = None, center: Sequence[float] | None = None):
        from ..planner import MPCConfig

        self.config = config or MPCConfig()
        self.workspace_radius_nm = float(workspace_radius_nm)
        self.mapping = mapping or BlueSkyMapping()
        self.center: tuple[float, float] | None = None
        self.plane: ScnPlane | None = None
        self._step: _Step | None = None
        self._dest_heading: dict[str, float] = {}
        self.set_center(center)
        self._planner = None
        self._planner_model = None
        self._filed: dict[str, float] = {}
        self._arrived: set[str] = set()
        self.plans = 0
        self.refused: list[str] = []
        self.log: list[dict] = []

    # ---------------------------------------------------------------------------- the plane
    def set_center(self, center: Sequence[float] | None) -> None:
        """Fly around ``center`` ``(lat, lon)`` from now on (None: the automatic centre, chosen at the next
        :meth:`plane_for`). A new centre drops the plan in force (the next update plans in the new plane)
        and the destination headings, which are planar; arrivals and filed speeds are kept."""
        if center is not None:
            if len(center) != 2:
                from ..errors import ConfigError

                raise ConfigError(f"center must be (lat, lon), got {center!r}")
            center = (float(center[0]), float(center[1]))
            plane = ScnPlane(center[0], center[1], self.mapping)  # checks the centre
        else:
            plane = None
        self.center, self.plane = center, plane
        self._step = None
        self._dest_heading = {}

    def plane_for(self, lat, lon, dest_lat, dest_lon) -> ScnPlane:
        """The plane the controller flies in, fixed at the first call with aircraft: around ``center``
        if given; else (0, 0) if every position and (finite) destination of this traffic is inside the
        workspace around (0, 0), else the middle of their latitude and longitude ranges."""
        if self.plane is not None:
            return self.plane
        lats = [float(v) for v in np.concatenate([np.ravel(lat), np.ravel(dest_lat)])]
        lons = [float(v) for v in np.concatenate([np.ravel(lon), np.ravel(dest_lon)])]
        pts = [(a, o) for a, o in zip(lats, lons) if math.isfinite(a) and math.isfinite(o)]
        identity = ScnPlane(0.0, 0.0, self.mapping)
        if not pts:
            return identity  # nothing to centre on yet: not fixed
        x, y = identity.planar([p[0] for p in pts], [p[1] for p in pts])
        if np.all(np.hypot(x, y) < self.workspace_radius_nm):
            self.plane = identity
        else:
            self.plane = ScnPlane(*range_middle([p[0] for p in pts], [p[1] for p in pts]), self.mapping)
        return self.plane

    # ------------------------------------------------------------------ vehicle and scenario
    def vehicle(self, picture: TrafficPicture, coop: np.ndarray):
        """The planner's vehicle within BlueSky's: bank limit ``min(model, BlueSky bankdef)``, acceleration
        limit ``min(model, BlueSky axmax)`` over the cooperative aircraft."""
        model = self.config.model
        bank = model.bank_limit_deg
        acc = model.accel_limit_kt_s
        if coop.any():
            b = float(np.min(picture.bank_deg[coop]))
            a = float(np.min(picture.accel_kt_s[coop]))
            bank = b if bank is None else min(bank, b)
            acc = a if acc is None else min(acc, a)
        return replace(model, bank_limit_deg=bank, accel_limit_kt_s=acc)

    def _inside(self, x, y, r) -> bool:
        return math.hypot(x, y) + r < self.workspace_radius_nm

    def scenario(self, picture: TrafficPicture, seen: np.ndarray, coop: np.ndarray):
        """The nftorch :class:`~nftorch.scenario.Scenario` of the ``seen`` aircraft: cooperative ones fly to
        their BlueSky destination at their filed speed; the others are ``cooperative: false``, with a
        destination 100 nm ahead (pulled inside the workspace; nftorch predicts them at constant velocity
        and never commands them). The speed envelope is the intersection of BlueSky's performance limits of
        the cooperative aircraft (all seen aircraft if none is)."""
        from ..scenario import MAX_SPEED_KT, Aircraft, Scenario

        R = self.workspace_radius_nm
        sel = coop if coop.any() else seen
        lo = float(np.max(picture.lo_kt[sel]))
        hi = min(float(np.min(picture.hi_kt[sel])), MAX_SPEED_KT)  # MAX_SPEED_KT: a model without a speed limit
        acs = []
        for i in np.flatnonzero(seen):
            cs = picture.ids[i]
            x, y, h, r = picture.x_nm[i], picture.y_nm[i], picture.heading_deg[i], picture.radius_nm[i]
            if coop[i]:
                dx, dy = picture.dest_x_nm[i], picture.dest_y_nm[i]
                dh = self._dest_heading.setdefault(cs, math.degrees(math.atan2(dy - y, dx - x)) if (dx - x or dy - y) else h)
                filed = self._filed.setdefault(cs, float(np.clip(picture.filed_kt[i], lo, hi)))
            else:
                dx, dy = x + 100.0 * math.cos(math.radians(h)), y + 100.0 * math.sin(math.radians(h))
                d = math.hypot(dx, dy)
                if d + r >= 0.99 * R:
                    dx, dy = dx * 0.95 * (R - r) / d, dy * 0.95 * (R - r) / d
                dh, filed = h, float(np.clip(picture.tas_kt[i], 1.0, None))
            acs.append(Aircraft(id=cs, x_nm=float(x), y_nm=float(y), heading_deg=float(h), speed_kt=filed,
                                dest_x_nm=float(dx), dest_y_nm=float(dy), dest_heading_deg=float(dh),
                                radius_nm=float(r), cooperative=bool(coop[i])))
        return Scenario(name="bluesky", workspace_radius_nm=R, speed_limits_kt=(lo, hi if hi > lo else lo + 1.0),
                        aircraft=acs)

    def _planner_for(self, model):
        from ..planner import MPCPlanner

        if self._planner is None:
            self._planner = MPCPlanner(replace(self.config, model=model))
            self._planner_model = model
        elif model != self._planner_model:  # BlueSky's limits changed: same generator, new vehicle
            gen = self._planner.generator
            self._planner = MPCPlanner(replace(self.config, model=model), generator=gen)
            self._planner_model = model
        return self._planner

    # ------------------------------------------------------------------------------- update
    def step_state(self, picture: "TrafficPicture") -> tuple:
        """The internal ``(A, 4)`` state of the plan in force's aircraft read from ``picture`` (zeros for one
        not in it) and, for each, its index in the picture (None if absent)."""
        import torch

        from ..units import state_to_internal

        index = {cs: i for i, cs in enumerate(picture.ids)}
        where = [index.get(cs) for cs in self._step.ids]
        phys = torch.zeros(len(where), 4, dtype=torch.float64)
        for k, i in enumerate(where):
            if i is not None:
                phys[k] = torch.tensor([picture.x_nm[i], picture.y_nm[i], math.radians(picture.heading_deg[i]),
                                        picture.tas_kt[i]], dtype=torch.float64)
        return state_to_internal(phys, self.workspace_radius_nm), where

    def update(self, t_s: float, picture: TrafficPicture, h_s: float) -> Commands:
        """The commands at simulation time ``t_s`` for the next ``h_s`` seconds.

        An aircraft is *seen* if its protected disc is inside the workspace, and *cooperative* if it is
        seen, cooperative in the picture (a destination inside the workspace, not ``RESOOFF``) and has not
        arrived (within ``Delta`` of its destination once: it then leaves nftorch's plan, as in nftorch,
        and flies on as a non-cooperative aircraft if BlueSky keeps it). A plan step runs at the first
        update with a cooperative aircraft, every ``T`` after it, and at once when a seen aircraft appears
        that the plan in force does not have (the on-board loop of a plan senses only its aircraft). A plan step nftorch refuses (``ScenarioError``, e.g. protected discs overlapping at the
        moment of planning, which nftorch's scenarios do not allow) is recorded in ``refused``; the plan
        in force goes on (its next segments, as after a lost uplink) and planning is retried at every
        update. Without any plan the aircraft are not controlled (BlueSky's autopilot flies them)."""
        import torch

        from ..errors import ScenarioError
        from ..rollout import rollout

        n = len(picture.ids)
        out = Commands(np.zeros(n, dtype=bool), np.zeros(n), np.zeros(n))
        if n == 0:
            return out
        seen = np.array([self._inside(picture.x_nm[i], picture.y_nm[i], picture.radius_nm[i]) for i in range(n)])
        coop = picture.cooperative & seen
        for i in np.flatnonzero(coop):
            if not self._inside(picture.dest_x_nm[i], picture.dest_y_nm[i], picture.radius_nm[i]):
                coop[i] = False
        delta = self.config.model.arrival_radius_nm
        for i in np.flatnonzero(coop):
            cs = picture.ids[i]
            if cs in self._arrived or math.hypot(picture.x_nm[i] - picture.dest_x_nm[i],
                                                 picture.y_nm[i] - picture.dest_y_nm[i]) < delta:
                self._arrived.add(cs)
                coop[i] = False
        T_s = self.config.sampling_time_min * 60.0
        step = self._step
        planned_for = set() if step is None else {a.id for a in step.scenario.aircraft}
        new = any(picture.ids[i] not in planned_for for i in np.flatnonzero(seen))  # the loop must sense it
        if coop.any() and (step is None or t_s >= step.t_s + T_s - 1e-6 or new):
            try:
                self._plan(t_s, picture, seen, coop)
            except ScenarioError as exc:
                self.refused.append(f"t = {t_s:.1f} s: {exc}")
        step = self._step
        if step is None:
            return out
        # the on-board loop, one substep from BlueSky's state, with the goals of the segment in force
        R = self.workspace_radius_nm
        x0, where = self.step_state(picture)
        active = torch.zeros(len(step.ids), dtype=torch.bool)
        for k, i in enumerate(where):
            if i is not None:
                active[k] = bool(coop[i]) if step.scenario.aircraft[k].cooperative else bool(seen[i])
        seg = min(int((t_s - step.t_s + 1e-6) // T_s), step.goals.shape[1] - 1)
        goals = step.goals[:, seg]
        with torch.inference_mode():
            part = rollout(step.flown, x0.unsqueeze(0), goals[None, :, None, :], 1, 1, active.unsqueeze(0))
        s0, s1 = part.states[0, :, 0], part.states[0, :, 1]
        frac = min(1.0, h_s / (step.flown.dt * 60.0))
        theta = s0[:, 2] + (s1[:, 2] - s0[:, 2]) * frac
        u_kt = (s0[:, 3] + (s1[:, 3] - s0[:, 3]) * frac) * 60.0 * R
        for k, i in enumerate(where):
            if i is None or not coop[i] or not step.scenario.aircraft[k].cooperative or not bool(active[k]):
                continue
            out.controlled[i] = True
            out.trk_deg[i] = picture.compass_deg(i, math.degrees(float(theta[k])))
            out.tas_kt[i] = float(np.clip(float(u_kt[k]), picture.lo_kt[i], picture.hi_kt[i]))
        return out

    def _plan(self, t_s: float, picture: TrafficPicture, seen: np.ndarray, coop: np.ndarray) -> None:
        import torch

        from ..rollout import fallback_flight, hold_speed

        model = self.vehicle(picture, coop)
        scenario = self.scenario(picture, seen, coop)
        planner = self._planner_for(model)
        ids = [a.id for a in scenario.aircraft]
        state = torch.tensor([[a.x_nm, a.y_nm, math.radians(a.heading_deg), float(picture.tas_kt[picture.ids.index(a.id)])]
                              for a in scenario.aircraft], dtype=torch.float64)
        active = torch.ones(len(ids), dtype=torch.bool)
        previous = None
        if self._step is not None and self._step.ids == ids:
            previous = self._step.z  # the warm start: same aircraft, same order
        plan, info = planner.plan(scenario, state, active, previous)
        plant = planner.closed_loop(scenario, torch.float64)
        flown = hold_speed(plant, True) if info.speed_hold else fallback_flight(plant, info.plain_field)
        self._step = _Step(t_s, scenario, plan.predicted.goals[0].to(torch.float64), flown, plan.z, info, ids)
        self.plans += 1
        self.log.append({"t_s": t_s, "aircraft": ids, "cooperative": [a.cooperative for a in scenario.aircraft],
                         "center": None if self.plane is None else [self.plane.lat_deg, self.plane.lon_deg],
                         "fallback": bool(info.fallback), "feasible": int(info.feasible_count),
                         "plan_time_s": float(info.plan_time_s)})
