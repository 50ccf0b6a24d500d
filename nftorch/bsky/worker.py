"""The BlueSky child process of :func:`nftorch.bsky.runner.run_bluesky`::

    python path/to/nftorch/bsky/worker.py --worker JOB.json OUT.npz

Run as a file, by an interpreter that has BlueSky (and NumPy) but perhaps not torch or nftorch: it
imports neither, only the standard library, NumPy and ``bluesky``, except for ``RESO NFTORCH``, whose
plugin file (written into the work directory's ``plugins/`` before BlueSky starts) imports nftorch and
torch. No module of this directory is named like a package BlueSky imports, so running it from here
shadows nothing."""

from __future__ import annotations

import json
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

    class Envelope(PerfBase):
        """Performance limits = the scenario's TAS envelope, nothing else."""

        def create(self, n=1):
            super().create(n)
            self.vmin[-n:] = lo
            self.vmax[-n:] = hi

        def limits(self, intent_v, intent_vs, intent_h, ax):
            return np.clip(intent_v, self.vmin, self.vmax), intent_vs, intent_h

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
    if job.get("scn"):
        # a .scn file, parsed by BlueSky's own reader; all its commands are at t = 0 (IC would
        # reset the simulator, and with it the performance model chosen above)
        from bluesky.stack.simstack import readscn

        lines = readscn(job["scn"])
        if any(t != 0.0 for t, _ in lines):
            raise RuntimeError("only .scn files with every command at 00:00:00 are supported")
        job["commands"] = [c for _, c in lines if c.strip().upper() != "OP"]
        if job.get("plugin_source"):  # RESO NFTORCH flies the file's traffic: its RESO line selects nftorch
            job["commands"] = [x for c in job["commands"] for x in
                               (["PLUGIN LOAD NFTORCH", "RESO NFTORCH"] if c.strip().upper().startswith("RESO ") else [c])]
    run(job["commands"])
    # bearing check of the geo functions in use, called as StateBased.detect calls them (ownship
    # and intruder are the same arrays): the bearing of (j, i) must be that of (i, j) + 180
    plat, plon = np.asmatrix(np.array([0.0, 1.0])), np.asmatrix(np.array([0.0, 0.0]))
    q, _ = geo.kwikqdrdist_matrix(plat, plon, plat, plon)
    q = np.asarray(q)
    bearing_ok = abs(((q[1, 0] - q[0, 1]) % 360.0) - 180.0) < 1e-6
    traf = bs.traf
    ids = job["callsigns"]
    if list(traf.id) != ids:
        raise RuntimeError(f"aircraft not created as asked: {traf.id}")
    tas_back = (np.asarray(traf.tas) / aero.kts).tolist()
    tas_err = max(abs(a - b) for a, b in zip(tas_back, job["speeds_kt"]))
    if tas_err > 0.05:
        raise RuntimeError(f"BlueSky TAS {tas_back} differs from the scenario's {job['speeds_kt']} kt")
    alt_back = (np.asarray(traf.alt) / aero.ft).tolist()
    cd, cr = traf.cd, traf.cr
    report = {
        "bluesky_version": __import__("importlib.metadata").metadata.version(BLUESKY_DIST),
        "settings": job["settings"],
        "geo_functions": geo.kwikqdrdist_matrix.__module__,
        "bearing_check_ok": bool(bearing_ok),
        "cd_method": type(cd._refobj if hasattr(cd, "_refobj") else cd).__name__,
        "cr_method": type(cr._refobj if hasattr(cr, "_refobj") else cr).__name__,
        "perf_model": PerfBase.selected().__name__,
        "rpz_nm": (np.asarray(cd.rpz) / aero.nm).tolist(),
        "dtlookahead_s": np.asarray(cd.dtlookahead).tolist(),
        "resofach": float(cr.resofach),
        "simdt_s": float(bs.sim.simdt),
        "tas_readback_kt": tas_back,
        "cas_kt": (np.asarray(traf.cas) / aero.kts).tolist(),
        "mach": np.asarray(traf.M).tolist(),
        "alt_readback_ft": alt_back,
        "envelope_tas_kt": job["envelope_kt"],
        "vmin_vmax_kt": [(np.asarray(traf.perf.vmin) / aero.kts).tolist(),
                         (np.asarray(traf.perf.vmax) / aero.kts).tolist()],
        "vmin_vmax_as": {"ENVELOPE": "TAS", "OPENAPTAS": "TAS", "OPENAP": "CAS"}.get(job["perf"], "unknown"),
        "commands": job["commands"],
    }
    if job["perf"] in ("OPENAP", "OPENAPTAS"):  # OpenAP's own limits, for the run to check ours against
        from bluesky.traffic.performance.openap.perfoap import OpenAP

        cas_lo, cas_hi = OpenAP._construct_v_limits(traf.perf)
        report["openap"] = {"actype": list(traf.perf.actype),
                            "cas_limits_kt": [(cas_lo / aero.kts).tolist(), (cas_hi / aero.kts).tolist()],
                            "mmo": np.asarray(traf.perf.mmo).tolist()}
    if report["vmin_vmax_as"] == "TAS":
        vlo, vhi = report["vmin_vmax_kt"]
        if any(a > b for a, b in zip(vlo, vhi)):
            raise RuntimeError(f"the performance model's TAS limits {list(zip(vlo, vhi))} kt are empty at "
                               f"{alt_back[0]:g} ft (the type cannot fly the envelope {job['envelope_kt']} kt)")
        report["filed_outside_limits"] = [cs for cs, v, a, b in zip(ids, job["speeds_kt"], vlo, vhi)
                                          if not a - 1e-6 <= v <= b + 1e-6]
    want_rpz = np.asarray(job["expect_rpz_nm"])
    if not np.allclose(report["rpz_nm"], want_rpz, atol=1e-9):
        raise RuntimeError(f"protected zones {report['rpz_nm']} nm are not the requested {want_rpz.tolist()}")
    if not np.allclose(report["dtlookahead_s"], job["expect_dtlook_s"], atol=1e-9):
        raise RuntimeError(f"look-ahead {report['dtlookahead_s']} s is not the requested {job['expect_dtlook_s']}")
    if not bearing_ok and not job["allow_traps"]:
        raise RuntimeError(f"geo functions {report['geo_functions']} have the one-sided bearing bug")
    if abs(bs.sim.simdt - float(job["settings"]["simdt"])) > 1e-9:
        raise RuntimeError(f"simdt {bs.sim.simdt} is not the requested {job['settings']['simdt']}")
    init_s = time.perf_counter() - t0

    k_per_nm = job["deg_per_nm"]
    dest = np.asarray(job["dest"], dtype=float)
    delta2 = job["arrival_radius_nm"] ** 2
    n = len(ids)
    max_steps = int(round(job["max_minutes"] * 60.0 / float(job["settings"]["simdt"])))
    rows = {k: [] for k in ("lat", "lon", "tas_kt", "hdg_deg", "alt_ft", "alive")}
    last = {"lat": np.zeros(n), "lon": np.zeros(n), "tas_kt": np.zeros(n), "hdg_deg": np.zeros(n),
            "alt_ft": np.zeros(n)}
    arrival = np.full(n, -1, dtype=np.int64)
    alive = np.ones(n, dtype=bool)
    sim_t = [0.0]

    def record(k):
        idx = {cs: j for j, cs in enumerate(traf.id)}
        arrived_now = []
        for i, cs in enumerate(ids):
            j = idx.get(cs)
            if j is not None:
                last["lat"][i], last["lon"][i] = traf.lat[j], traf.lon[j]
                last["tas_kt"][i], last["hdg_deg"][i] = traf.tas[j] / aero.kts, traf.hdg[j]
                last["alt_ft"][i] = traf.alt[j] / aero.ft
                x, y = last["lon"][i] / k_per_nm, last["lat"][i] / k_per_nm
                if (x - dest[i, 0]) ** 2 + (y - dest[i, 1]) ** 2 < delta2:
                    arrived_now.append(i)
        for i in arrived_now:
            arrival[i] = k
            alive[i] = False
            traf.delete(traf.id.index(ids[i]))
        for key in last:
            rows[key].append(last[key].copy())
        rows["alive"].append(alive.copy())

    t1 = time.perf_counter()
    record(0)
    with contextlib.redirect_stdout(log):
        for k in range(1, max_steps + 1):
            if not alive.any():
                break
            bs.sim.step()
            record(k)
        sim_t[0] = bs.sim.simt
    run_s = time.perf_counter() - t1
    report.update({
        "init_s": init_s, "run_s": run_s, "simulated_s": sim_t[0],
        "bluesky_conflict_pairs": sorted(sorted(p) for p in {frozenset(p) for p in cd.confpairs_all}),
        "bluesky_los_pairs": sorted(sorted(p) for p in {frozenset(p) for p in cd.lospairs_all}),
        "echo": [t for t, _ in echoes][-50:],
    })
    if job.get("plugin_source"):  # what nftorch did inside BlueSky (RESO NFTORCH)
        controller = getattr(cr, "controller", None)
        report["nftorch"] = {"plans": controller.plans if controller else 0,
                             "refused": controller.refused if controller else [],
                             "log": controller.log if controller else []}
    arrays = {key: np.asarray(v) for key, v in rows.items()}
    np.savez(out_path, arrival_index=arrival, report=np.array(json.dumps(report)), **arrays)
    return 0


if __name__ == "__main__":  # pragma: no cover - the BlueSky child process
    if len(sys.argv) == 4 and sys.argv[1] == "--worker":
        sys.exit(_worker(sys.argv[2], sys.argv[3]))
    print("usage: worker.py --worker JOB.json OUT.npz (started by nftorch.bsky.run_bluesky; the command line is "
          "nftorch export-scn or experiments/compare_bluesky.py)", file=sys.stderr)
    sys.exit(2)
