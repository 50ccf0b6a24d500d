"""The BlueSky child process of :func:`nftorch.bsky.runner.run_bluesky`::

    python path/to/nftorch/bsky/worker.py --worker JOB.json OUT.npz

Run as a file, by an interpreter that has BlueSky (and NumPy) but perhaps not torch or nftorch: it
imports neither, only the standard library, NumPy and ``bluesky``, except for ``RESO NFTORCH``, whose
plugin file (written into the work directory's ``plugins/`` before BlueSky starts) imports nftorch and
torch. No module of this directory is named like a package BlueSky imports, so running it from here
shadows nothing."""

from __future__ import annotations

import json
import math
import re
import sys
import time
from pathlib import Path
from typing import Any

#: the BlueSky distribution and the version nftorch is tested with
BLUESKY_DIST = "bluesky-simulator"
BLUESKY_VERSION = "1.1.1"


def _write_settings(path: Path, settings: dict[str, Any], workdir: Path) -> None:
    lines = ["# written by nftorch.bsky for a fair headless run"]
    paths = {"log_path": "output", "scenario_path": "scenario", "cache_path": "cache",
             "navdata_path": "navdata", "perf_path": "performance", "perf_path_bada": "performance/BADA",
             "plugin_path": "plugins", "gfx_path": "graphics"}
    for k, v in {**paths, **settings}.items():
        lines.append(f"{k} = {v!r}")
    path.write_text("\n".join(lines) + "\n")


#: the performance models :func:`envelope_perf` defined, kept alive (BlueSky refers to them weakly)
_DEFINED: list[type] = []


def envelope_perf(lo_ms: float, hi_ms: float) -> type:  # pragma: no cover - runs where BlueSky runs
    """Define BlueSky's ``ENVELOPE`` performance model (``PERF ENVELOPE``): a ``PerfBase`` whose speed
    limits are the TAS envelope ``[lo_ms, hi_ms]`` (m/s) and nothing else. Call it after ``bs.init``;
    defining the class registers it with BlueSky.

    BlueSky finds performance models through ``PerfBase.__subclasses__()``, which holds its subclasses
    weakly: a class nobody refers to is collected and ``PERF ENVELOPE`` then answers "doesn't exist"
    and leaves the previous model flying. The class is therefore kept here (``_DEFINED``)."""
    import numpy as np
    from bluesky.traffic.performance.perfbase import PerfBase

    class Envelope(PerfBase):
        """Performance limits = the scenario's TAS envelope, nothing else."""

        def create(self, n=1):
            super().create(n)
            self.vmin[-n:] = lo_ms
            self.vmax[-n:] = hi_ms

        def limits(self, intent_v, intent_vs, intent_h, ax):
            return np.clip(intent_v, self.vmin, self.vmax), intent_vs, intent_h

    _DEFINED.append(Envelope)
    return Envelope


def _worker(job_path: str, out_path: str) -> int:  # pragma: no cover - runs in the child process
    import contextlib
    import io

    import numpy as np

    job = json.loads(Path(job_path).read_text())
    workdir = Path(job["workdir"])
    workdir.mkdir(parents=True, exist_ok=True)
    cfg = Path(job_path).with_name("settings.cfg")  # per run: runs may share the work directory
    _write_settings(cfg, job["settings"], workdir)
    if job.get("plugin_source"):  # RESO NFTORCH: BlueSky finds plugins in <workdir>/plugins/ at init
        (workdir / "plugins").mkdir(parents=True, exist_ok=True)
        (workdir / "plugins" / job["plugin_file"]).write_text(job["plugin_source"])
    t0 = time.perf_counter()
    log = io.StringIO()
    with contextlib.redirect_stdout(log):
        import bluesky as bs

        bs.init(mode="sim", detached=True, workdir=str(workdir), configfile=str(cfg))
        from bluesky.tools import aero, geo
        from bluesky.traffic.performance.perfbase import PerfBase

    echoes: list[tuple[str, int]] = []
    bs.net.send = lambda topic, data="", to_group=b"": echoes.append(
        (data.get("text", ""), int(data.get("flags", 0)))) if topic == "ECHO" and isinstance(data, dict) else None

    lo, hi = (v * aero.kts for v in job["envelope_kt"])

    envelope_perf(lo, hi)  # PERF ENVELOPE

    if job["perf"] == "OPENAPTAS":
        from bluesky.traffic.performance.openap.perfoap import OpenAP

        class OpenAPTAS(OpenAP):
            """BlueSky's OpenAP with its speed limits as TAS, within the scenario's TAS envelope.

            OpenAP holds ``vmin``/``vmax`` as CAS and converts in its own ``limits``, but MVP caps the
            ground speed it commands with them as they are (a TAS cap of 323 kt for the A321). Here they
            are TAS: the CAS limits and the MMO at the aircraft's altitude, intersected with the
            envelope, so MVP's cap and the commanded-speed limiter agree. Thrust, drag, the
            thrust-limited acceleration and the vertical limits are OpenAP's."""

            def _construct_v_limits(self, mask=True):
                vmin, vmax = super()._construct_v_limits(mask)  # CAS, m/s
                sel = slice(None) if isinstance(mask, bool) else mask
                alt, mmo = bs.traf.alt[sel], self.mmo[sel]
                vmax = np.minimum(aero.vcas2tas(vmax, alt), aero.vmach2tas(mmo, alt))
                return np.maximum(aero.vcas2tas(vmin, alt), lo), np.minimum(vmax, hi)

            def limits(self, intent_v, intent_vs, intent_h, ax):
                _, allow_vs, allow_h = super().limits(intent_v, intent_vs, intent_h, ax)
                return np.clip(intent_v, self.vmin, self.vmax), allow_vs, allow_h

    def run(cmds):
        n0 = len(echoes)
        for c in cmds:
            bs.stack.stack(c)
        bs.stack.process()
        bad = [(t, f) for t, f in echoes[n0:] if f != 0 or "error" in t.lower() or "not found" in t.lower()]
        if bad:
            raise RuntimeError(f"BlueSky refused commands: {bad}")

    run([f"PERF {job['perf']}"])
    if PerfBase.selected().__name__.upper() != job["perf"]:
        raise RuntimeError(f"performance model not selected: {PerfBase.selected().__name__}")
    simdt = float(job["settings"]["simdt"])
    stride = int(job["log_stride"])
    timed = [(int(k), list(c)) for k, c in job["timed"]]  # (simulator step, commands) after t = 0
    if job.get("scn"):
        # a .scn file, parsed by BlueSky's own reader; a command stamped t is stacked at the first
        # simulator step whose time reaches t (as BlueSky's scenario stack does; IC would reset the
        # simulator, and with it the performance model chosen above)
        from bluesky.stack.simstack import readscn

        at: dict[int, list[str]] = {}
        for t, c in readscn(job["scn"]):
            if c.strip().upper() != "OP":
                at.setdefault(max(0, math.ceil(t / simdt - 1e-6)), []).append(c)
        if job.get("plugin_source"):  # RESO NFTORCH flies the file's traffic: its RESO line selects nftorch
            at = {k: [x for c in cs for x in (["PLUGIN LOAD NFTORCH", "RESO NFTORCH"]
                                               if c.strip().upper().startswith("RESO ") else [c])]
                  for k, cs in at.items()}
        job["commands"] = at.pop(0, [])
        timed = sorted(at.items())
    ids = job["callsigns"]
    index = {cs: i for i, cs in enumerate(ids)}
    n = len(ids)
    traf = bs.traf
    cd, cr = traf.cd, traf.cr
    nan = [None] * n
    back = {k: list(nan) for k in ("tas_readback_kt", "cas_kt", "mach", "alt_readback_ft", "rpz_nm",
                                   "dtlookahead_s", "vmin_kt", "vmax_kt")}
    oap = {k: list(nan) for k in ("actype", "cas_lo_kt", "cas_hi_kt", "mmo")}
    slot: list[int] = []  # scenario index of each aircraft in BlueSky, in BlueSky's order
    created_step = np.full(n, -1, dtype=np.int64)
    alive = np.zeros(n, dtype=bool)
    lnav = np.zeros(n, dtype=bool)  # BlueSky's LNAV at the last step: it goes off at the end of the route
    route_end: list[dict] = []
    all_commands: list[str] = []

    def created_by(cmds):
        out = []
        for c in cmds:
            words = re.split(r"[\s,]+", c.strip())
            if words and words[0].upper() in ("CRE", "CREATE") and len(words) > 1:
                out.append(words[1].upper())
        return out

    def create(k, cmds):
        """Stack one step's commands; read back the aircraft they create (ids, TAS, zone, look-ahead,
        limits) and refuse any that is not as asked."""
        run(cmds)
        all_commands.extend(cmds)
        new = created_by(cmds)
        if not new:
            return
        m = len(new)
        if (any(cs not in index or created_step[index[cs]] >= 0 for cs in new)
                or len(traf.id) != len(slot) + m or list(traf.id[-m:]) != new):
            raise RuntimeError(f"aircraft not created as asked: {traf.id} (wanted {new} at step {k})")
        idx = [index[cs] for cs in new]
        sl = slice(len(traf.id) - m, None)
        vals = {"tas_readback_kt": np.asarray(traf.tas[sl]) / aero.kts, "cas_kt": np.asarray(traf.cas[sl]) / aero.kts,
                "mach": np.asarray(traf.M[sl]), "alt_readback_ft": np.asarray(traf.alt[sl]) / aero.ft,
                "rpz_nm": np.asarray(cd.rpz[sl]) / aero.nm, "dtlookahead_s": np.asarray(cd.dtlookahead[sl]),
                "vmin_kt": np.asarray(traf.perf.vmin[sl]) / aero.kts, "vmax_kt": np.asarray(traf.perf.vmax[sl]) / aero.kts}
        for key, v in vals.items():
            for i, x in zip(idx, v.tolist()):
                back[key][i] = x
        want = np.asarray(job["speeds_kt"])[idx]
        if np.max(np.abs(vals["tas_readback_kt"] - want)) > 0.05:
            raise RuntimeError(f"BlueSky TAS {vals['tas_readback_kt'].tolist()} of {new} differs from the "
                               f"scenario's {want.tolist()} kt")
        if job["perf"] in ("OPENAP", "OPENAPTAS"):  # OpenAP's own limits, for the run to check ours against
            from bluesky.traffic.performance.openap.perfoap import OpenAP

            cas_lo, cas_hi = OpenAP._construct_v_limits(traf.perf)
            for key, v in (("actype", list(traf.perf.actype)[sl]), ("cas_lo_kt", (cas_lo[sl] / aero.kts).tolist()),
                           ("cas_hi_kt", (cas_hi[sl] / aero.kts).tolist()),
                           ("mmo", np.asarray(traf.perf.mmo[sl]).tolist())):
                for i, x in zip(idx, v):
                    oap[key][i] = x
        if not np.allclose(vals["rpz_nm"], np.asarray(job["expect_rpz_nm"])[idx], atol=1e-9):
            raise RuntimeError(f"protected zones {vals['rpz_nm'].tolist()} nm of {new} are not the requested "
                               f"{np.asarray(job['expect_rpz_nm'])[idx].tolist()}")
        if not np.allclose(vals["dtlookahead_s"], job["expect_dtlook_s"], atol=1e-9):
            raise RuntimeError(f"look-ahead {vals['dtlookahead_s'].tolist()} s of {new} is not the requested "
                               f"{job['expect_dtlook_s']}")
        if tas_limits_as == "TAS" and np.any(vals["vmin_kt"] > vals["vmax_kt"]):
            raise RuntimeError(f"the performance model's TAS limits {list(zip(vals['vmin_kt'], vals['vmax_kt']))} kt "
                               f"are empty at {vals['alt_readback_ft'][0]:g} ft (the type cannot fly the envelope "
                               f"{job['envelope_kt']} kt)")
        slot.extend(idx)
        created_step[idx] = k
        alive[idx] = True
        lnav[idx] = np.asarray(traf.swlnav[sl], dtype=bool)

    tas_limits_as = {"ENVELOPE": "TAS", "OPENAPTAS": "TAS", "OPENAP": "CAS"}.get(job["perf"], "unknown")
    create(0, job["commands"])
    # bearing check of the geo functions in use, called as StateBased.detect calls them (ownship
    # and intruder are the same arrays): the bearing of (j, i) must be that of (i, j) + 180
    plat, plon = np.asmatrix(np.array([0.0, 1.0])), np.asmatrix(np.array([0.0, 0.0]))
    q, _ = geo.kwikqdrdist_matrix(plat, plon, plat, plon)
    q = np.asarray(q)
    bearing_ok = abs(((q[1, 0] - q[0, 1]) % 360.0) - 180.0) < 1e-6
    report = {
        "bluesky_version": __import__("importlib.metadata").metadata.version(BLUESKY_DIST),
        "settings": job["settings"],
        "geo_functions": geo.kwikqdrdist_matrix.__module__,
        "bearing_check_ok": bool(bearing_ok),
        "cd_method": type(cd._refobj if hasattr(cd, "_refobj") else cd).__name__,
        "cr_method": type(cr._refobj if hasattr(cr, "_refobj") else cr).__name__,
        "perf_model": PerfBase.selected().__name__,
        "resofach": float(cr.resofach),
        "simdt_s": float(bs.sim.simdt),
        "log_every_s": stride * simdt,
        "envelope_tas_kt": job["envelope_kt"],
        "vmin_vmax_as": tas_limits_as,
    }
    if not bearing_ok and not job["allow_traps"]:
        raise RuntimeError(f"geo functions {report['geo_functions']} have the one-sided bearing bug")
    if abs(bs.sim.simdt - simdt) > 1e-9:
        raise RuntimeError(f"simdt {bs.sim.simdt} is not the requested {job['settings']['simdt']}")
    init_s = time.perf_counter() - t0

    k_per_nm = job["deg_per_nm"]
    dest = np.asarray(job["dest"], dtype=float)
    delta2 = job["arrival_radius_nm"] ** 2
    max_steps = int(round(job["max_minutes"] * 60.0 / simdt))
    start = np.asarray(job["start"], dtype=float).reshape(n, 4)  # before its creation: at its start state
    last = {"lat": start[:, 0].copy(), "lon": start[:, 1].copy(), "tas_kt": start[:, 2].copy(),
            "hdg_deg": start[:, 3].copy(), "alt_ft": np.full(n, float(job["altitude_ft"]))}
    rows = {k: [] for k in (*last, "alive")}
    arrival = np.full(n, -1, dtype=np.int64)  # log row of the arrival
    deleted_s = np.full(n, np.inf)  # when it was deleted from BlueSky
    sim_t = [0.0]

    def take(sel, j):
        """``last`` of the aircraft ``sel`` (scenario indices) from BlueSky's rows ``j``."""
        last["lat"][sel], last["lon"][sel] = np.asarray(traf.lat)[j], np.asarray(traf.lon)[j]
        last["tas_kt"][sel], last["hdg_deg"][sel] = np.asarray(traf.tas)[j] / aero.kts, np.asarray(traf.hdg)[j]
        last["alt_ft"][sel] = np.asarray(traf.alt)[j] / aero.ft

    def step(k):
        """Arrivals at simulator step ``k`` (deleted from BlueSky), then the log row if ``k`` is one."""
        if len(traf.id) != len(slot):
            raise RuntimeError(f"BlueSky has {len(traf.id)} aircraft, the run {len(slot)}")
        row = -(-k // stride)  # the first log row at or after step k
        if slot:
            s = np.asarray(slot)
            x, y = np.asarray(traf.lon) / k_per_nm, np.asarray(traf.lat) / k_per_nm
            d2 = (x - dest[s, 0]) ** 2 + (y - dest[s, 1]) ** 2
            # arrived: within Delta of its destination, or past it: BlueSky switched LNAV off on reaching
            # the last waypoint of its route (abeam it, perhaps further than Delta after a resolution)
            now = np.asarray(traf.swlnav, dtype=bool)
            ended = lnav[s] & ~now & np.asarray(traf.actwp.swlastwp, dtype=bool)
            lnav[s] = now
            hit = np.flatnonzero((d2 < delta2) | ended)
            for j in np.flatnonzero(ended & ~(d2 < delta2)).tolist():
                route_end.append({"id": ids[s[j]], "t_s": k * simdt, "distance_nm": float(np.sqrt(d2[j]))})
            if hit.size:
                take(s[hit], hit)
                for i in sorted(s[hit].tolist()):  # in scenario order, one at a time
                    arrival[i] = row
                    deleted_s[i] = k * simdt
                    alive[i] = False
                    j = traf.id.index(ids[i])
                    traf.delete(j)
                    del slot[j]
        if k % stride == 0:
            if slot:
                take(np.asarray(slot), slice(None))
            late = np.flatnonzero((arrival == k // stride) & (deleted_s < k * simdt))
            if late.size:  # arrived since the last row: logged where it flies at the row's time (dead reckoning)
                go = last["tas_kt"][late] * (k * simdt - deleted_s[late]) / 3600.0 * k_per_nm
                h = np.radians(last["hdg_deg"][late])
                last["lat"][late] += go * np.cos(h)
                last["lon"][late] += go * np.sin(h)
                deleted_s[late] = k * simdt
            for key in last:
                rows[key].append(last[key].copy())
            rows["alive"].append(alive.copy())

    t1 = time.perf_counter()
    step(0)
    if bs.sim.state == bs.INIT:  # sim.step starts the clock only once there is traffic: start it now
        bs.sim.op()
    pending = list(timed)
    with contextlib.redirect_stdout(log):
        k = 0
        while k < max_steps and (alive.any() or pending):
            k += 1
            bs.sim.step()
            while pending and pending[0][0] <= k:
                create(k, pending.pop(0)[1])
            step(k)
        while k % stride:  # the last log row: the run ends on one
            k += 1
            bs.sim.step()
            step(k)
        sim_t[0] = bs.sim.simt
    run_s = time.perf_counter() - t1
    if abs(sim_t[0] - k * simdt) > 1e-6:
        raise RuntimeError(f"BlueSky's clock {sim_t[0]} s is not the run's {k * simdt} s")
    entry = np.where(created_step >= 0, -(-created_step // stride), -1)
    report.update({
        "tas_readback_kt": back["tas_readback_kt"], "cas_kt": back["cas_kt"], "mach": back["mach"],
        "alt_readback_ft": back["alt_readback_ft"], "rpz_nm": back["rpz_nm"], "dtlookahead_s": back["dtlookahead_s"],
        "vmin_vmax_kt": [back["vmin_kt"], back["vmax_kt"]],
        "commands": all_commands,
        "created_s": [None if c < 0 else float(c * simdt) for c in created_step.tolist()],
        "not_created": [cs for cs, c in zip(ids, created_step.tolist()) if c < 0],
        "arrived_past_route_end": route_end,
        "init_s": init_s, "run_s": run_s, "simulated_s": sim_t[0],
        "bluesky_conflict_pairs": sorted(sorted(p) for p in {frozenset(p) for p in cd.confpairs_all}),
        "bluesky_los_pairs": sorted(sorted(p) for p in {frozenset(p) for p in cd.lospairs_all}),
        "bluesky_conflicts": len(cd.confpairs_all), "bluesky_losses": len(cd.lospairs_all),
        "echo": [t for t, _ in echoes][-50:],
    })
    if job["perf"] in ("OPENAP", "OPENAPTAS"):
        report["openap"] = {"actype": oap["actype"], "cas_limits_kt": [oap["cas_lo_kt"], oap["cas_hi_kt"]],
                            "mmo": oap["mmo"]}
    if tas_limits_as == "TAS":
        report["filed_outside_limits"] = [cs for cs, v, a, b in zip(ids, job["speeds_kt"], back["vmin_kt"], back["vmax_kt"])
                                          if a is not None and not a - 1e-6 <= v <= b + 1e-6]
    if job.get("plugin_source"):  # what nftorch did inside BlueSky (RESO NFTORCH)
        controller = getattr(cr, "controller", None)
        report["nftorch"] = {"plans": controller.plans if controller else 0,
                             "refused": controller.refused if controller else [],
                             "log": controller.log if controller else []}
    arrays = {key: np.asarray(v) for key, v in rows.items()}
    np.savez(out_path, arrival_index=arrival, entry_index=entry, report=np.array(json.dumps(report)), **arrays)
    return 0


if __name__ == "__main__":  # pragma: no cover - the BlueSky child process
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        sys.exit(_worker(sys.argv[2], sys.argv[3]))
    print("usage: worker.py --worker JOB.json OUT.npz (started by nftorch.bsky.run_bluesky; the command line is "
          "nftorch export-scn or experiments/compare_bluesky.py)", file=sys.stderr)
    sys.exit(2)
