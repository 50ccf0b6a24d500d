"""``RESO NFTORCH``: nftorch's ground MPC as a BlueSky 1.1.1 conflict-resolution method (imports BlueSky).

Importing this module in a BlueSky simulation process registers :class:`NFTORCH`, a subclass of
``bluesky.traffic.asas.ConflictResolution``; ``RESO NFTORCH`` selects it. BlueSky finds it through the
plugin file :func:`nftorch.bsky.plugin.install_plugin` writes (``PLUGIN LOAD NFTORCH``), or a detached
Python process imports it after ``bs.init(mode="sim", detached=True)``.

Where it differs from BlueSky's MVP: MVP resolves the conflicts its detector reports, and the base class
calls ``resolve`` only while there are some. nftorch plans for every aircraft it knows, conflict or not
(the ground MPC chooses everyone's intermediate goals), so :meth:`NFTORCH.update` calls :meth:`resolve`
at every ASAS interval; :meth:`resolve` returns track, speed (ground speed = TAS in calm air, as MVP's),
vertical speed and altitude for every aircraft (the autopilot's for those nftorch does not control), and
:meth:`resumenav` hands an aircraft back to its route, as the base class does (direct to its next
active waypoint), when nftorch stops controlling it (arrived within ``Delta`` of its destination, left
the workspace, ``RESOOFF``, or ``RESO`` switched away).

BlueSky settings it reads (``settings.cfg``; BlueSky's ``set_variable_defaults``):
``nftorch_workspace_nm`` (300: nftorch's workspace disc around the centre), ``nftorch_seed`` (0: the
planner's seed) and ``nftorch_center_lat``, ``nftorch_center_lon`` (None: the automatic centre; both
set, in degrees: the centre of nftorch's plane). The planner is ``MPCConfig(seed=nftorch_seed)``, its
vehicle within BlueSky's limits (:meth:`~nftorch.bsky.plugin.NftorchController.vehicle`).

The centre (:mod:`nftorch.bsky.plugin`, "The centre"): the settings', else the automatic one, chosen when
nftorch first sees aircraft: (0, 0) for traffic inside the workspace around (0, 0) (the frame of
``export-scn``), else the middle of that traffic's latitude and longitude ranges. The stack command
``NFTORCH CENTER lat,lon`` (or a navaid, airport or aircraft, as BlueSky's positions) sets it,
``NFTORCH CENTER AUTO`` returns to the automatic one, ``NFTORCH CENTER`` and ``NFTORCH`` print it; a
new centre re-plans at the next ASAS interval. It holds until the simulation resets (``IC``,
``RESET``), which also switches ``RESO`` back off, as for any method.
"""

from __future__ import annotations

import numpy as np

import bluesky as bs
from bluesky import core, stack
from bluesky.tools import aero
from bluesky.traffic.asas import ConflictResolution

from .plugin import NftorchController, TrafficPicture

bs.settings.set_variable_defaults(nftorch_workspace_nm=300.0, nftorch_seed=0, nftorch_center_lat=None,
                                  nftorch_center_lon=None)

#: ``NFTORCH CENTER``'s centre (``"center"``: None for AUTO) while ``"set"``, until the simulation resets
_STACK_CENTER: dict = {"set": False, "center": None}


def init_plugin():
    """BlueSky's plugin entry point (the plugin file calls it): the class is registered on import."""
    config = {"plugin_name": "NFTORCH", "plugin_type": "sim"}
    return config


def settings_center():
    """``(lat, lon)`` of the settings ``nftorch_center_lat``/``nftorch_center_lon``, None if neither is set."""
    from ..errors import ConfigError

    lat, lon = bs.settings.nftorch_center_lat, bs.settings.nftorch_center_lon
    if lat is None and lon is None:
        return None
    if lat is None or lon is None:
        raise ConfigError(f"set both nftorch_center_lat and nftorch_center_lon, or neither (got {lat!r}, {lon!r})")
    return float(lat), float(lon)


def current_center():
    """The centre asked for now: ``NFTORCH CENTER``'s if given since the last reset, else the settings'
    (None: automatic)."""
    return _STACK_CENTER["center"] if _STACK_CENTER["set"] else settings_center()


@core.timed_function(name="nftorch_center_reset", hook="reset")
def _reset_stack_center():
    _STACK_CENTER.update(set=False, center=None)


def _describe(controller) -> str:
    asked = current_center()
    plane = None if controller is None else controller.plane
    how = "set by NFTORCH CENTER" if _STACK_CENTER["set"] and asked is not None else \
        "from the settings" if asked is not None else "automatic"
    if plane is not None:
        where = f"{plane.lat_deg:.4f}, {plane.lon_deg:.4f}"
    elif asked is not None:
        where = f"{asked[0]:.4f}, {asked[1]:.4f}"
    else:
        where = "chosen when nftorch first sees aircraft"
    return f"RESO NFTORCH centre: {where} ({how})"


@stack.commandgroup(name="NFTORCH", brief="NFTORCH [CENTER lat,lon/AUTO]")
def nftorch_command():
    """RESO NFTORCH: the centre of nftorch's plane (NFTORCH CENTER sets it)."""
    inst = NFTORCH.implinstance()
    return True, _describe(None if inst is None else inst.controller)


@nftorch_command.subcommand(name="CENTER", aliases=("CENTRE",), brief="CENTER [lat,lon/AUTO]")
def nftorch_center(*where):
    """Set the centre of nftorch's plane: a position (lat,lon, a navaid, airport or aircraft), or AUTO."""
    from ..errors import ConfigError

    text = " ".join(where).strip()
    inst = NFTORCH.implinstance()
    controller = None if inst is None else inst.controller
    if not text:
        return True, _describe(controller)
    if text.upper() == "AUTO":
        center = None
    else:
        from bluesky.stack.argparser import ArgumentError, argparsers

        try:
            lat, lon, rest = argparsers["latlon"].parse(text)
        except (ArgumentError, ValueError) as e:
            return False, f"NFTORCH CENTER: {e}"
        if rest.strip():
            return False, f"NFTORCH CENTER takes one position, got {text!r}"
        center = (float(lat), float(lon))
    try:
        if controller is not None:
            controller.set_center(center)
        else:
            from .mapping import ScnPlane

            if center is not None:
                ScnPlane(*center)  # checks it
    except ConfigError as e:
        return False, f"NFTORCH CENTER: {e}"
    _STACK_CENTER.update(set=True, center=center)
    return True, _describe(controller)


def _picture(traf, controller: NftorchController) -> TrafficPicture:
    """BlueSky's traffic -> :class:`~nftorch.bsky.plugin.TrafficPicture` in the controller's plane
    (destination: the route's last waypoint; none: NaN, a non-cooperative aircraft)."""
    n = traf.ntraf
    dlat, dlon = np.full(n, np.nan), np.full(n, np.nan)
    for i in range(n):
        route = traf.ap.route[i]
        if route.nwp > 0:
            dlat[i], dlon[i] = route.wplat[-1], route.wplon[-1]
    alt = np.asarray(traf.alt, dtype=float).copy()
    zeros = np.zeros(n)
    lo = np.asarray(traf.perf.limits(zeros.copy(), zeros.copy(), alt.copy(), zeros.copy())[0], dtype=float)
    hi = np.asarray(traf.perf.limits(np.full(n, 1.0e4), zeros.copy(), alt.copy(), zeros.copy())[0], dtype=float)
    coop = ~np.asarray(traf.cr.resooffac, dtype=bool)
    plane = controller.plane_for(traf.lat, traf.lon, dlat, dlon)
    return TrafficPicture.from_latlon(
        list(traf.id), traf.lat, traf.lon, traf.hdg, np.asarray(traf.tas) / aero.kts, np.asarray(traf.ap.tas) / aero.kts,
        dlat, dlon, np.asarray(traf.cd.rpz) / aero.nm / 2.0, coop, lo / aero.kts, hi / aero.kts,
        np.degrees(np.asarray(traf.ap.bankdef)), np.asarray(traf.perf.axmax) / aero.kts, plane=plane)


class NFTORCH(ConflictResolution):
    """nftorch's ground MPC and on-board loop (see the module docstring)."""

    def __init__(self):
        super().__init__()
        self.controller = None

    def reset(self):
        super().reset()
        self.controller = None

    def _controller(self) -> NftorchController:
        if self.controller is None:
            from ..planner import MPCConfig

            self.controller = NftorchController(MPCConfig(seed=int(bs.settings.nftorch_seed)),
                                                workspace_radius_nm=float(bs.settings.nftorch_workspace_nm),
                                                center=current_center())
        return self.controller

    def update(self, conf, ownship, intruder):
        """Every ASAS interval, conflict or not (the base class resolves only while there are conflicts)."""
        if ConflictResolution.selected() is not type(self):
            return
        self.trk, self.tas, self.vs, self.alt = self.resolve(conf, ownship, intruder)
        self.resumenav(conf, ownship, intruder)

    def resolve(self, conf, ownship, intruder):
        """Track (deg), speed (m/s), vertical speed and altitude for every aircraft: nftorch's for those it
        controls, the autopilot's for the others (``self._controlled`` records which)."""
        n = ownship.ntraf
        trk = np.array(ownship.ap.trk, dtype=float)
        tas = np.array(ownship.ap.tas, dtype=float)
        self._controlled = np.zeros(n, dtype=bool)
        if n:
            controller = self._controller()
            cmd = controller.update(float(bs.sim.simt), _picture(ownship, controller), float(ownship.asastimer.dt_act))
            self._controlled = cmd.controlled
            trk = np.where(cmd.controlled, cmd.trk_deg, trk)
            tas = np.where(cmd.controlled, cmd.tas_kt * aero.kts, tas)
        return trk, tas, np.array(ownship.ap.vs, dtype=float), np.array(ownship.ap.alt, dtype=float)

    def resumenav(self, conf, ownship, intruder):
        """``active`` = controlled by nftorch; an aircraft released since the last interval goes direct to
        its next active waypoint (the base class's recovery)."""
        controlled = getattr(self, "_controlled", np.zeros(ownship.ntraf, dtype=bool))
        released = np.flatnonzero(np.asarray(self.active, dtype=bool) & ~controlled)
        self.active[:] = controlled
        for idx in released:
            route = ownship.ap.route[idx]
            iwp = route.findact(idx)
            if iwp != -1:
                route.direct(idx, route.wpname[iwp])
