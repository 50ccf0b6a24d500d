"""A headless BlueSky run of a scenario (:func:`run_bluesky`): the job for the child process
(:mod:`nftorch.bsky.worker`, run as a file by this interpreter or ``python=``) and its log read back as an
nftorch :class:`~nftorch.rollout.Trajectory` with metrics (see :mod:`nftorch.bsky` for the traps handled)."""

from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..units import nm_per_min_to_kt
from . import worker
from .mapping import BlueSkyMapping, compass_to_math_deg, math_to_compass_deg, performance_tas_limits_kt
from .plugin import PLUGIN_FILE, PLUGIN_NAME, PLUGIN_SOURCE
from .scn import ENTRY_DT_MIN, aircraft_command_groups, bluesky_callsign, conflict_commands, entry_steps
from .worker import BLUESKY_DIST, BLUESKY_VERSION


#: BlueSky settings of a fair run (written to the run's own settings.cfg) and why
FAIR_SETTINGS: dict[str, Any] = {
    "prefer_compiled": False,  # the compiled kwikqdrdist_matrix has the bearing bug
    "performance_model": "openap",  # loaded, then replaced by the run's perf before any aircraft exists
    "simdt": 0.5,  # s (shipped 0.05: 10x slower; tracks within 0.6 nm, min separation within 0.4 nm)
    "asas_dt": 1.0,  # s, conflict detection/resolution interval (shipped default)
    "asas_dtlookahead": 300.0,  # s, look-ahead (shipped default; DTLOOK)
    "asas_pzh": 1000.0,  # ft, vertical half-height (all aircraft at one level)
    "asas_marh": 1.05,  # MVP resolves to 1.05 x the protected zone (shipped default; RFACH)
    "asas_marv": 1.05,
    "performance_dt": 1.0,
    "fms_dt": 1.0,
    "enabled_plugins": [],  # no AREA/DATAFEED: a bare simulator
}



def _check_openap_limits(report: dict, envelope_kt: tuple[float, float]) -> None:
    """Refuse an ``OPENAP`` run whose TAS limits in force are not OpenAP's CAS limits and MMO at the
    aircraft's altitude, within the envelope (:func:`~nftorch.bsky.mapping.performance_tas_limits_kt`)."""
    from ..errors import ConfigError

    oap = report["openap"]
    flown = [h is not None for h in report["alt_readback_ft"]]  # aircraft never created have no limits
    want = [performance_tas_limits_kt((a, b), m, h, envelope_kt)
            for a, b, m, h, f in zip(*oap["cas_limits_kt"], oap["mmo"], report["alt_readback_ft"], flown) if f]
    got = [g for g, f in zip(zip(*report["vmin_vmax_kt"]), flown) if f]
    if report["vmin_vmax_as"] != "TAS" or not all(abs(g - w) < 0.01 for gw, ww in zip(got, want)
                                                  for g, w in zip(gw, ww)):
        raise ConfigError(f"BlueSky's OpenAP speed limits {got} kt are not the TAS limits {want} kt")


def bluesky_available(python: str | None = None) -> tuple[bool, str]:
    """``(True, version)`` if ``bluesky-simulator`` is importable by ``python`` (default: this
    interpreter), else ``(False, reason)``."""
    if python is None or os.path.abspath(python) == os.path.abspath(sys.executable):  # a venv's python links to its base
        from importlib import metadata, util

        try:
            version = metadata.version(BLUESKY_DIST)
        except metadata.PackageNotFoundError:
            return False, f"{BLUESKY_DIST} is not installed (pip install -e \".[bluesky]\")"
        if util.find_spec("bluesky") is None:
            return False, f"{BLUESKY_DIST} {version} is installed but 'bluesky' is not importable"
        return True, version
    import subprocess

    code = f"from importlib import metadata; print(metadata.version({BLUESKY_DIST!r}))"
    try:
        out = subprocess.run([python, "-c", code], capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired) as e:
        return False, f"cannot run {python}: {e}"
    if out.returncode != 0:
        return False, f"{BLUESKY_DIST} is not installed for {python}"
    return True, out.stdout.strip()


def default_workdir() -> Path:
    """BlueSky's work directory (navigation-data cache, output): ``$NFTORCH_BLUESKY_WORKDIR`` or
    ``~/.cache/nftorch/bluesky-<version>``. The first run builds the cache (~20 s)."""
    env = os.environ.get("NFTORCH_BLUESKY_WORKDIR")
    if env:
        return Path(env)
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "nftorch" / f"bluesky-{BLUESKY_VERSION}"


@dataclass
class BlueSkyRun:
    """A headless BlueSky run of a scenario, in nftorch's terms.

    trajectory: the executed trajectory (:class:`~nftorch.rollout.Trajectory`, one candidate,
    samples every ``simdt``); metrics: :func:`~nftorch.metrics.scenario_metrics` of it (as nftorch's runs), with
    ``wall_time_s`` the time BlueSky took to fly it (init excluded); report: the settings in force
    as BlueSky reported them (geo functions, CD/CR/performance implementations, zone, look-ahead,
    TAS read back, ...), and BlueSky's own conflict and LoS counts.
    """

    scenario: Any
    resolution: str
    trajectory: Any
    metrics: Any
    report: dict
    init_time_s: float
    wall_time_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"scenario": self.scenario.to_dict(), "mode": f"bluesky-{self.resolution.lower()}",
                "metrics": self.metrics.to_dict(), "bluesky": self.report,
                "init_time_s": self.init_time_s, "wall_time_s": self.wall_time_s}


def run_bluesky(scenario: Any, resolution: str = "MVP", *, mapping: BlueSkyMapping | None = None,
                settings: dict[str, Any] | None = None, max_minutes: float = 240.0,
                dtlook_s: float | None = None, python: str | None = None,
                workdir: str | os.PathLike | None = None, timeout_s: float = 1800.0,
                detection: str = "STATEBASED", perf: str = "ENVELOPE",
                allow_traps: bool = False, scn: str | os.PathLike | None = None,
                log_every_s: float | None = None, entry_dt_min: float = ENTRY_DT_MIN) -> BlueSkyRun:
    """Fly ``scenario`` in BlueSky headless (a child process) with ``resolution`` ``MVP``, ``OFF`` (the
    unresolved baseline) or ``NFTORCH`` (nftorch's plugin, :mod:`nftorch.bsky.reso`, loaded through BlueSky's
    plugin mechanism; its plan log is the report's ``nftorch``) under :data:`FAIR_SETTINGS` (``settings`` overrides them),
    until every aircraft has arrived or ``max_minutes`` have passed.

    ``detection`` (``STATEBASED`` or the compiled ``CSTATEBASED``) and ``perf`` choose BlueSky's
    implementations. ``perf``: ``ENVELOPE`` (no performance model: the scenario's TAS envelope),
    ``OPENAP`` (BlueSky's OpenAP for ``mapping.actype``, its speed limits as TAS and within the
    envelope: :func:`~nftorch.bsky.mapping.performance_tas_limits_kt`, checked after the run) or
    BlueSky's ``LEGACY`` as shipped. The run refuses geo functions with the bearing bug unless
    ``allow_traps`` (used to show what the traps do); with ``allow_traps``, ``OPENAP`` is BlueSky's
    as shipped too (its CAS limits capping MVP's TAS).
    With ``scn`` (a file from :func:`export_scn` of this scenario), BlueSky flies that file's
    commands instead of the mapping's (its settings lines then come from the file; a command stamped
    ``t`` is stacked at the first simulator step whose time reaches ``t``).

    Entries: an aircraft with ``enter_min > 0`` is created (its ``CRE``/``ADDWPT``/... commands) at the
    first simulator step whose time reaches its nftorch entry time, substep ``round(enter_min /
    entry_dt_min)`` of nftorch's 0.1 min substep (:func:`~nftorch.bsky.scn.entry_steps`); its id, TAS,
    zone, look-ahead and limits are read back then. Before it the trajectory holds it at its start state,
    not ``active``; from its arrival on (within the mapping's arrival radius of its destination, or past
    it: BlueSky ended its route abeam it; deleted from BlueSky) frozen, not ``active``. The run ends when
    every aircraft has entered and arrived, or after ``max_minutes``. A non-cooperative aircraft
    (``cooperative: false``) gets ``RESOOFF``, under ``NFTORCH`` too: it flies its route, or its
    recorded ``track`` as waypoints with speeds (:func:`~nftorch.bsky.scn.track_waypoints`), and does
    not resolve, the others do resolve against it; the plugin never commands it (:mod:`nftorch.bsky`,
    "Non-cooperative aircraft"). The metrics leave an aircraft flying a recorded track out of the
    vehicle's figures, as for nftorch's runs (:attr:`~nftorch.metrics.Metrics.replayed`).

    ``log_every_s``: the trajectory's sample interval, a whole number of ``simdt`` steps (None: every
    step, as :data:`~nftorch.sector_metrics.BLUESKY_DETECTION` assumes). The flight does not depend on
    it: arrivals are checked and entries created every simulator step; an aircraft arriving between two
    samples arrives at the next one, logged where it would be then (dead-reckoned from its deletion at
    its speed and heading, so that every sample's positions are of one time). ``log_every_s=6`` samples
    at nftorch's 0.1 min."""
    import subprocess
    import tempfile

    import numpy as np
    import torch

    from ..errors import ConfigError
    from ..metrics import compute_metrics, replayed_mask
    from ..rollout import Trajectory
    from ..scenario import resolve_scenario

    scenario = resolve_scenario(scenario)
    mapping = mapping or BlueSkyMapping()
    cfg = dict(FAIR_SETTINGS, **(settings or {}))
    dtlook_s = cfg["asas_dtlookahead"] if dtlook_s is None else dtlook_s
    ok, why = bluesky_available(python)
    if not ok:
        raise ConfigError(f"BlueSky is not available: {why}")
    if perf.upper() not in ("ENVELOPE", "OPENAP", "LEGACY"):
        raise ConfigError(f"perf must be ENVELOPE, OPENAP or LEGACY, got {perf!r}")
    if detection.upper() not in ("STATEBASED", "CSTATEBASED"):
        raise ConfigError(f"detection must be STATEBASED or CSTATEBASED, got {detection!r}")
    simdt = float(cfg["simdt"])
    stride = 1 if log_every_s is None else round(float(log_every_s) / simdt)
    if log_every_s is not None and not (stride >= 1 and abs(stride * simdt - float(log_every_s)) < 1e-9):
        raise ConfigError(f"log_every_s must be a whole number of simdt = {simdt:g} s steps, got {log_every_s!r}")
    if not (entry_dt_min > 0 and math.isfinite(entry_dt_min)):
        raise ConfigError(f"entry_dt_min must be a positive number of minutes, got {entry_dt_min!r}")
    scenario.check_entries_before(float(max_minutes), "the BlueSky run (max_minutes)")
    nftorch_reso = resolution.upper() == "NFTORCH"
    setup = conflict_commands(scenario, "OFF" if nftorch_reso else resolution, dtlook_s, cfg["asas_marh"],
                              detection.upper())
    groups = aircraft_command_groups(scenario, mapping)
    if nftorch_reso:  # BlueSky's plugin mechanism: the plugin file, PLUGIN LOAD, then RESO (before ZONER & co.)
        at = setup.index("RESO OFF")
        setup[at:at + 1] = [f"PLUGIN LOAD {PLUGIN_NAME}", f"RESO {PLUGIN_NAME}"]
        # a non-cooperative aircraft keeps its route (or track) and RESOOFF, as under MVP: the plugin
        # reads RESOOFF as not cooperative and never commands it (BlueSky's autopilot flies it)
    steps = entry_steps(scenario, simdt, entry_dt_min)
    timed: dict[int, list[str]] = {}
    for k, g in zip(steps, groups):
        timed.setdefault(k, []).extend(g)
    commands = setup + timed.pop(0, [])
    starts = []
    for a in scenario.aircraft:
        lat, lon = mapping.to_latlon(a.x_nm, a.y_nm)
        starts.append([float(lat), float(lon), float(a.speed_kt), float(math_to_compass_deg(a.heading_deg))])
    job = {
        "settings": cfg,
        "workdir": str(Path(workdir) if workdir else default_workdir()),
        "commands": commands,
        "timed": sorted(timed.items()),
        "log_stride": int(stride),
        "start": starts,
        "perf": "OPENAPTAS" if perf.upper() == "OPENAP" and not allow_traps else perf.upper(),
        "allow_traps": bool(allow_traps),
        "envelope_kt": list(scenario.speed_limits_kt),
        "callsigns": [bluesky_callsign(a.id) for a in scenario.aircraft],
        "speeds_kt": [a.speed_kt for a in scenario.aircraft],
        "dest": [[a.dest_x_nm, a.dest_y_nm] for a in scenario.aircraft],
        "deg_per_nm": mapping.deg_per_nm,
        "arrival_radius_nm": mapping.arrival_radius_nm,
        "max_minutes": float(max_minutes),
        "altitude_ft": mapping.altitude_ft,
        "scn": str(Path(scn).resolve()) if scn is not None else None,
        "expect_rpz_nm": [2.0 * a.radius_nm for a in scenario.aircraft] if len({a.radius_nm for a in scenario.aircraft}) > 1
        else [2.0 * scenario.aircraft[0].radius_nm] * scenario.n_aircraft,
        "expect_dtlook_s": float(dtlook_s),
    }
    if nftorch_reso:
        job.update(plugin_file=PLUGIN_FILE, plugin_source=PLUGIN_SOURCE)
    with tempfile.TemporaryDirectory(prefix="nftorch-bluesky-") as tmp:
        jpath, opath = Path(tmp) / "job.json", Path(tmp) / "out.npz"
        jpath.write_text(json.dumps(job))
        env = dict(os.environ, MPLBACKEND="Agg")
        if nftorch_reso:  # the plugin imports this nftorch, with one torch thread
            root = str(Path(__file__).resolve().parents[2])
            env.update(OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p))
        cmd = [python or sys.executable, str(Path(worker.__file__).resolve()), "--worker", str(jpath), str(opath)]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
        except subprocess.TimeoutExpired:
            raise ConfigError(f"BlueSky run of {scenario.name!r} did not finish in {timeout_s:g} s") from None
        if proc.returncode != 0 or not opath.exists():
            tail = "\n".join((proc.stdout + proc.stderr).strip().splitlines()[-25:])
            raise ConfigError(f"BlueSky run failed (exit {proc.returncode}):\n{tail}")
        with np.load(opath, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    report = json.loads(str(data.pop("report")))
    if job["perf"] == "OPENAPTAS":
        _check_openap_limits(report, scenario.speed_limits_kt)

    # logged lat/lon/TAS/heading -> planar Trajectory (internal units): held at the start state before
    # its creation, frozen from its arrival on, active in between
    R = scenario.workspace_radius_nm
    lat, lon, tas, hdg, alive = data["lat"], data["lon"], data["tas_kt"], data["hdg_deg"], data["alive"]
    x, y = mapping.to_planar(lat, lon)  # (K+1, A)
    theta = np.unwrap(np.radians(compass_to_math_deg(hdg)), axis=0)
    states = np.stack((x / R, y / R, theta, tas / nm_per_min_to_kt(R)), -1).transpose(1, 0, 2)  # (A, K+1, 4)
    active = alive.T.copy()  # (A, K+1): True while flying; False before the entry and from the arrival sample on
    arrived_at = data["arrival_index"]
    for i, k in enumerate(arrived_at):
        if k >= 0:
            states[i, k + 1:] = states[i, k]
            active[i, k:] = False
    st = torch.from_numpy(states).unsqueeze(0)
    dt_min = stride * simdt / 60.0
    traj = Trajectory(states=st, inputs=torch.zeros(1, st.shape[1], st.shape[2] - 1, 2, dtype=st.dtype),
                      active=torch.from_numpy(active).unsqueeze(0),
                      goals=torch.zeros(1, st.shape[1], 1, 3, dtype=st.dtype), dt=dt_min,
                      steps_per_segment=st.shape[2] - 1, length_scale_nm=R)
    # each aircraft counted from the sample it was created at (scenario_metrics' round(enter_min / dt)
    # on entries on nftorch's 0.1 min grid; one never created: after the last sample)
    entry = data["entry_index"]
    entry_step = None if not scenario.has_entries else torch.from_numpy(
        np.where(entry >= 0, entry, st.shape[2])).long()
    metrics = compute_metrics(traj, scenario.ids, scenario.radii(dtype=torch.float64), scenario.speed_limits_kt,
                              scenario.direct_distance_nm(),
                              destinations_nm=scenario.destinations(dtype=torch.float64)[:, :2], entry_step=entry_step,
                              replayed=replayed_mask(scenario))
    metrics.wall_time_s = float(report["run_s"])
    return BlueSkyRun(scenario, resolution.upper(), traj, metrics, report, float(report["init_s"]),
                      float(report["run_s"]))
