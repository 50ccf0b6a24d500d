"""BlueSky (bluesky-simulator 1.1.1) interop: the planar -> BlueSky mapping, ``.scn`` export, and
a headless BlueSky run of a scenario in a subprocess.

One job per module: :mod:`~nftorch.bsky.mapping` (mapping and ISA formulas), :mod:`~nftorch.bsky.scn`
(stack commands, ``.scn`` text and the ``export-scn`` command), :mod:`~nftorch.bsky.scn_import` (BlueSky
``.scn`` files in: ``import-scn``), :mod:`~nftorch.bsky.super` (BlueSky's ``SYN SUPER`` geometry, the
built-in ``super-N``), :mod:`~nftorch.bsky.runner` (the run in a child process, read back as a
trajectory), :mod:`~nftorch.bsky.worker` (the child process itself), :mod:`~nftorch.bsky.plugin` and
:mod:`~nftorch.bsky.reso` (nftorch as BlueSky's ``RESO NFTORCH``: the controller and installer, and the
``ConflictResolution`` subclass) and :mod:`~nftorch.bsky.gym` (nftorch as the policy of BlueSky-Gym's
conflict-resolution environments). The names below are re-exported here.

Importing this module needs neither BlueSky nor its dependencies; only :func:`run_bluesky` does,
and it runs BlueSky in a child process (BlueSky keeps global state, and may live in another
virtual environment: ``python=...``). Install it with ``pip install -e ".[bluesky]"``.

The mapping (:class:`BlueSkyMapping`), used both by the run and by the export:

* position: ``lat = y_nm * deg_per_nm``, ``lon = x_nm * deg_per_nm`` around (0, 0) with
  ``deg_per_nm = 1/60`` (1 nm = one arc-minute). BlueSky flies on a sphere of radius 6371 km, on
  which one arc-minute is 1.000674 nm, and a degree of longitude shrinks with ``cos(lat)``. So a
  BlueSky distance is the planar one times a factor in ``[0.99686, 1.000674]`` for
  ``|y| <= 300 nm`` (``[0.99898, 1.000674]`` within 200 nm, where the built-ins fly): an error of
  at most 0.31 % (0.10 %), i.e. 0.016 nm (0.005 nm) on a 5 nm separation, and BlueSky's 454 kt
  covers 0.07 % fewer planar nm per hour. :func:`mapping_error_bounds` gives the numbers for any
  workspace. Positions read back from BlueSky are mapped with the exact inverse, and every metric
  is computed in the planar frame by :func:`nftorch.metrics.compute_metrics`, as for nftorch's
  own runs.
* heading: compass (clockwise from north) ``= (90 - mathematical) mod 360``.
* altitude and speed: every aircraft at one flight level (FL330), with the scenario's speed as
  true airspeed: ``CRE`` takes a calibrated airspeed, computed with BlueSky's own ISA formulas
  (:func:`tas_to_cas_kt`); the run reads BlueSky's TAS back and refuses to go on if it differs.
  The type is ``BlueSkyMapping.actype`` (the A321) for every aircraft; only a performance model
  (``perf="OPENAP"``) reads it.
* route: each aircraft to its destination by one waypoint at the same flight level
  (``ADDWPT acid lat lon FL330``; ``DEST`` is not used: it adds a waypoint at altitude 0, which
  makes VNAV descend). A non-cooperative aircraft with a recorded ``track`` flies the track instead
  (:func:`~nftorch.bsky.scn.track_waypoints`): from its start at its entry, a waypoint every 0.5 min
  (:data:`~nftorch.bsky.scn.TRACK_WAYPOINT_EVERY_MIN`) and one at the track's end (its destination),
  each with the speed (CAS) of the leg after it, the leg's length along the track over its duration,
  so BlueSky keeps the recording's timing (``SPD`` of the first leg, ``VNAV ON``). BlueSky's autopilot flies it with
  its own turns (fly-by waypoints at its 25 deg bank: a recorded turn's corner is cut) and
  acceleration; the metrics leave it out of the vehicle's figures, as a replayed aircraft in
  nftorch's runs (:attr:`~nftorch.metrics.Metrics.replayed`).
* protected zone: BlueSky compares a pair's distance with ``max(rpz_i, rpz_j)``; with
  ``rpz_i = 2 r_i`` that is exactly ``r_i + r_j`` when radii are equal (all built-ins) and a
  conservative (larger) zone otherwise.
* arrival: as in nftorch, an aircraft within ``Delta = 2 nm`` (planar) of its destination has
  arrived and leaves: the run deletes it from BlueSky at that step. So has one that BlueSky flies past
  its destination: BlueSky's LNAV ends the route when the aircraft is abeam its last waypoint (its
  ``actwp.reached``) and switches off, and an aircraft still resolving there may be further than
  ``Delta`` (under MVP, ``flow-5-s1-nc20``: 1 of 159, 2.8 nm off; ``flow-5-s1`` as drawn before
  1165033: 2, 2.2-2.3 nm off, and they flew through the sector's traffic); it would fly on straight for ever
  (nftorch's aircraft capture their destination). The report lists them (``arrived_past_route_end``:
  id, time, distance).
* entries (``enter_min > 0``, a flow or a recorded day): the aircraft is created (its ``CRE``,
  ``ADDWPT``, ... commands) at the first simulator step whose time reaches its nftorch entry time,
  ``round(enter_min / 0.1 min)`` substeps of nftorch's 0.1 min vehicle substep
  (:func:`~nftorch.bsky.scn.entry_steps`; on ``flow-D-sSEED``'s 0.1 min grid that is ``enter_min``
  itself, on a recorded day it is what ``simulate`` and the MPC loop fly), and read back then (id,
  TAS, zone, look-ahead, limits). Before it, the run's trajectory holds it at its start state, not
  ``active``; so :func:`~nftorch.metrics.compute_metrics` (with each aircraft's entry sample, which is
  :func:`~nftorch.metrics.scenario_entry_samples`'s on that grid) and
  :func:`~nftorch.sector_metrics.flown_sector_metrics` count it between its entry and its arrival only,
  as they count nftorch's runs. A ``.scn`` file (``export-scn``) writes it under the time stamp
  ``enter_min * 60`` s; flown from the file (``run_bluesky(..., scn=...)``) it is created at the first
  step that reaches the stamp, as BlueSky's own scenario stack does (the same step on the 0.1 min grid).
* non-cooperative aircraft (``cooperative: false``): ``RESOOFF acid``. In BlueSky 1.1.1's MVP
  (``bluesky/traffic/asas/mvp.py``, ``MVP.resolve``) each aircraft of a conflict pair, as ownship,
  subtracts the *full* horizontal resolution ``dv_mvp`` of the pair (the one that alone brings the
  predicted miss distance to ``RFACH x`` the zone; only the vertical component is halved "since
  cooperative"), so a cooperative pair manoeuvres about twice what is needed. ``RESOOFF`` (its
  ``resooffac``) zeroes the non-cooperative aircraft's own resolution and leaves the others' unchanged:
  they resolve against it as against anyone, each taking its full ``dv_mvp``, which by itself resolves
  the conflict if the intruder holds its velocity; nothing is doubled or added for an intruder that
  does not resolve (``NORESO``, ``noresoac``, is the opposite flag: nobody avoids that aircraft; not
  used). While in conflict, BlueSky's ``resumenav`` still switches the non-cooperative aircraft to its
  resolution's track and speed, which for it are its own current ground velocity: it holds its track
  until past the closest point of approach instead of following LNAV, the same on a straight route to
  its destination (nftorch's non-cooperative aircraft fly straight at theirs), and off its recorded
  track if it flies one. Under ``RESO NFTORCH`` a non-cooperative aircraft has its route (or track) and
  ``RESOOFF`` as well: the plugin reads ``RESOOFF`` (``resooffac``) as not cooperative, predicts it
  from its state and never commands it, so BlueSky's autopilot flies its route throughout (nftorch's
  controller does not switch it to a resolution track while in conflict, as MVP's ``resumenav`` does).
* long runs: ``run_bluesky(..., log_every_s=6.0)`` logs every 12th step (nftorch's 0.1 min sample)
  instead of every 0.5 s ``simdt``; the flight is the same (arrivals are checked and entries created
  every step). Sector metrics of such a log detect every 0.1 min (``interval_min`` 0.1), not at
  BlueSky's 1 s instants: :data:`~nftorch.sector_metrics.BLUESKY_DETECTION` needs the default
  0.5 s log (on a 6 s log it is refused, 1 s not being a multiple of 0.1 min). The report's
  ``bluesky_conflicts`` / ``bluesky_losses`` are BlueSky's own counts (``len(cd.confpairs_all)``,
  new pairs per detection) over the whole run, whatever the log.

Traps of bluesky-simulator 1.1.1 and what :func:`run_bluesky` does about them
(:data:`FAIR_SETTINGS`):

* the compiled geo functions (``prefer_compiled = True`` in the shipped settings): given the same
  arrays for both position sets, as ``StateBased.detect`` passes them (ownship = intruder =
  traffic), the compiled ``kwikqdrdist_matrix`` mirrors the bearing like the distance, so pair
  (j, i) gets the bearing of (i, j) and conflict detection is one-sided (ring-8 under MVP: 5
  losses of separation, down to 0.07 nm). The run writes its own settings file with
  ``prefer_compiled = False`` (the Python geo functions are right), selects ``ASAS STATEBASED``,
  and checks the bearings of the functions in use before flying. (The compiled detector
  ``CSTATEBASED`` is right even with the compiled geo functions: the ``.scn`` export uses it.)
* the OpenAP performance model: OpenAP holds its speed limits ``vmin``/``vmax`` as CAS (A321 in
  cruise: 136.1-322.7 kt) and converts them in its own commanded-speed limiter, but MVP caps the
  ground speed it commands with them as they are, i.e. as TAS: every MVP speed command is at most
  322.7 kt TAS, below the [366, 540] kt envelope at FL330 (ring-8: 12.9 % of the samples outside,
  down to 319 kt; traffic-40-s7000: 24.5 %, down to 256 kt). ``PERF OFF`` breaks: before any
  aircraft exists it selects the bare ``PerfBase``, and the next ``CRE`` recurses without end
  (RecursionError); with aircraft it fails on an AttributeError. The run selects a performance
  model of its own. ``perf="ENVELOPE"``: a ``PerfBase`` whose ``vmin``/``vmax`` are the scenario's
  TAS envelope, enforced by MVP's cap and by the commanded-speed limiter (nothing else is limited;
  BlueSky's default acceleration 2 m/s^2 and bank 25 deg). ``perf="OPENAP"``: ``OpenAPTAS``, BlueSky's
  OpenAP with ``vmin``/``vmax`` as TAS, its CAS limits and MMO at the aircraft's altitude within
  the scenario's envelope (:func:`~nftorch.bsky.mapping.performance_tas_limits_kt`; the run checks
  BlueSky's limits against it), for MVP's cap and the limiter alike; thrust-limited acceleration (at
  least 0.5 m/s^2), drag and vertical limits stay OpenAP's, the bank BlueSky's 25 deg. With
  ``allow_traps`` it is BlueSky's OpenAP as shipped. (``LEGACY`` is BlueSky's as shipped: its
  ``vmin`` is CAS too.)
* what OpenAP lets the A321 fly: at FL330, 231.9-459.5 kt TAS (its MMO 0.79 is 459.5 kt there;
  540 kt would be M0.93, beyond every OpenAP type: those with MMO 0.87 reach 506 kt). So an
  ``OPENAP`` run's aircraft fly [366, 459.5] kt, the part of the envelope both allow, and one filed
  faster than M0.79 slows to 459.5 kt at OpenAP's acceleration (~40 s from 500 kt) and flies it
  from there on: it does not fly its filed speed (the report's ``filed_outside_limits``; the
  traffic generator files 400-500 kt, so 19 of traffic-40-s7000's 40 aircraft). A type with MMO
  0.87 (``BlueSkyMapping(actype="B789")``: [366, 506] kt at FL330) flies every speed the generators
  file; the default stays the A321, the paper's type and the one the traffic benchmark's fuel
  figures assume.
* ``ZONER``, ``DTLOOK`` and ``RFACH`` set values of the *selected* detection/resolution
  implementation: selecting one afterwards (``ASAS STATEBASED``) silently brings back the
  settings-file defaults. The commands select the methods first, and the run checks the zone and
  look-ahead in force.

The ``.scn`` export (:func:`export_scn`) writes the same commands with timestamps (``ASAS
CSTATEBASED``; late entries under their own), plus, optionally, nftorch's executed trajectory as waypoints with speeds; its
comments explain the performance-model trap, which a ``.scn`` cannot avoid.
"""


from .mapping import (FT_M, KTS_MS, NM_M, R_EARTH_M, BlueSkyMapping, cas_to_tas_kt, compass_to_math_deg,
                      mach_to_tas_kt, mapping_error_bounds, math_to_compass_deg, performance_tas_limits_kt,
                      tas_to_cas_kt, tas_to_mach)
from .runner import BLUESKY_VERSION, FAIR_SETTINGS, BlueSkyRun, bluesky_available, default_workdir, run_bluesky
from .scn import (ENTRY_DT_MIN, add_export_arguments, aircraft_command_groups, aircraft_commands, bluesky_callsign,
                  build_export_parser, conflict_commands, entry_steps, entry_time_s, export_scn, export_scn_main,
                  run_export_scn, scn_text, track_waypoints, trajectory_waypoints)
from .worker import BLUESKY_DIST

__all__ = [
    "BLUESKY_DIST",
    "BLUESKY_VERSION",
    "BlueSkyMapping",
    "BlueSkyRun",
    "ENTRY_DT_MIN",
    "FAIR_SETTINGS",
    "FT_M",
    "KTS_MS",
    "NM_M",
    "R_EARTH_M",
    "add_export_arguments",
    "aircraft_command_groups",
    "aircraft_commands",
    "bluesky_available",
    "bluesky_callsign",
    "build_export_parser",
    "cas_to_tas_kt",
    "compass_to_math_deg",
    "conflict_commands",
    "default_workdir",
    "entry_steps",
    "entry_time_s",
    "export_scn",
    "export_scn_main",
    "mach_to_tas_kt",
    "mapping_error_bounds",
    "math_to_compass_deg",
    "performance_tas_limits_kt",
    "run_bluesky",
    "run_export_scn",
    "scn_text",
    "tas_to_cas_kt",
    "tas_to_mach",
    "track_waypoints",
    "trajectory_waypoints",
]
