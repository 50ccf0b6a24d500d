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
``nftorch_workspace_nm`` (300: nftorch's workspace disc around (0, 0)) and ``nftorch_seed`` (0: the
planner's seed). The planner is ``MPCConfig(seed=nftorch_seed)``, its vehicle within BlueSky's limits
(:meth:`~nftorch.bsky.plugin.NftorchController.vehicle`).
"""

from __future__ import annotations

import numpy as np

import bluesky as bs
from bluesky.tools import aero
from bluesky.traffic.asas import ConflictResolution

from .plugin import NftorchController, TrafficPicture

bs.settings.set_variable_defaults(nftorch_workspace_nm=300.0, nftorch_seed=0)


def init_plugin():
    """BlueSky's plugin entry point (the plugin file calls it): the class is registered on import."""
    config = {"plugin_name": "NFTORCH", "plugin_type": "sim"}
    return config


def _picture(traf) -> TrafficPicture:
    """BlueSky's traffic -> :class:`~nftorch.bsky.plugin.TrafficPicture` (destination: the route's last
    waypoint; none: NaN, a non-cooperative aircraft)."""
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
    return TrafficPicture.from_latlon(
        list(traf.id), traf.lat, traf.lon, traf.hdg, np.asarray(traf.tas) / aero.kts, np.asarray(traf.ap.tas) / aero.kts,
        dlat, dlon, np.asarray(traf.cd.rpz) / aero.nm / 2.0, coop, lo / aero.kts, hi / aero.kts,
        np.degrees(np.asarray(traf.ap.bankdef)), np.asarray(traf.perf.axmax) / aero.kts)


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
                                                workspace_radius_nm=float(bs.settings.nftorch_workspace_nm))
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
            cmd = self._controller().update(float(bs.sim.simt), _picture(ownship), float(ownship.asastimer.dt_act))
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
