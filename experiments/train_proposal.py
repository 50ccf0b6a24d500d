"""Train the learned proposal of issue 5 (:mod:`nftorch.learned_proposal`) by maximum likelihood.

    python experiments/train_proposal.py                       # data (reused if present) + training
    python experiments/train_proposal.py --quick --out /tmp/p  # smoke test: tiny data, 2 epochs

1. **Data.** Runs the MPC (uniform proposal, ``--samples`` per step, cost ``--cost``, planner seed =
   scenario seed, no warm start, so that every chosen ``z`` is the best of ``--samples`` fresh
   uniform proposals; ``--workers`` processes) on seeded random encounters ``random_encounter(2 + seed % 7, seed)`` (2..8
   aircraft): seeds ``0 .. n_train + n_val - 1`` for training/validation, ``test_seed_start ..``
   for the held-out test set. Every MPC step gives one example (the state planned from, which
   aircraft fly, destinations, radii, the chosen ``z``: ``RunResult.step_states()``,
   ``step_active()``, ``applied_z``). The dataset file (``--data``/``proposal_N{N}_K{K}_{cost}.pt``)
   is rewritten atomically after every scenario, so an interrupted generation keeps the finished
   scenarios and resumes with the next; it is reused when present.
2. **Training.** Maximum likelihood of the chosen ``z`` of every flying aircraft (steps that fell
   back to an infeasible plan are left out), AdamW with a cosine learning rate, the mirror
   symmetry of the problem as augmentation (reflect the scene across the x axis and map
   ``z_bearing -> 1 - z_bearing``; the closed loop is exactly mirror symmetric). Validation
   scenarios are held out by scenario, not by step; the epoch with the best validation
   likelihood is kept (early stopping after ``--patience`` epochs without improvement). The
   training state is written atomically after every epoch (``<data>/proposal_train_state_<key>.pt``,
   ``<key>`` a hash of the training options), so an interrupted run resumes where it stopped, and a
   finished one is not redone (``--fresh`` retrains).
3. **Outputs.** ``<out>/proposal.pt`` (``torch.load(weights_only=True)``-safe: state dict, config,
   meta) and ``<out>/proposal.json`` (config, data seeds, metrics, library versions), and a summary.

Likelihoods are reported as mean log-density per flying aircraft and step, in nats over its
``[0, 1]^(2N)`` cube: the uniform proposal scores exactly 0, higher is better.

Cost of the defaults (measured on the shared 2-core machine, other jobs running, load average
~2.7): generating the 128 scenarios took 4 min 24 s wall with the 2 workers (516 CPU-s), training
26 s; with the committed dataset present only the training runs. Under heavier contention (load
6-9) generation was about 3x slower; with torch's default 2 intra-op threads per process instead
of 1 it was over 10x slower, hence ``--threads 1``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import platform
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import explicit_options, parse_args  # noqa: E402

import nftorch  # noqa: E402
from nftorch import MPCConfig, MPCPlanner, random_encounter, resolve_scenario  # noqa: E402
from nftorch.errors import ConfigError  # noqa: E402
from nftorch.io import atomic_write_bytes, atomic_write_text, dumps_strict  # noqa: E402
from nftorch.learned_proposal import (  # noqa: E402
    DEFAULT_LOCAL_WEIGHT, ProposalNet, ProposalNetConfig, count_parameters, mixture_log_prob, planner_digest,
    planner_meta, save_checkpoint, EPS,
)
from nftorch.proposals import LocalProposal  # noqa: E402

DATA_FORMAT = "nftorch-proposal-data"
DATA_VERSION = 1  # the paper preset's records
DEFAULT_DATA_VERSION = 1  # the default preset's records (bump when what a record holds changes)
PRESETS = ("default", "paper")
STATE_FORMAT = "nftorch-proposal-train-state"


@dataclass
class Args:
    """Train the learned proposal on the default resolver's runs (or, --preset paper, issue 5's)."""

    preset: str = "default"
    """the planner it is trained for: default (the redraw kernel of MPCConfig()'s local search, on
    --encounters) or paper (issue 5: the density of all of z on the uniform paper planner, random
    encounters)"""
    encounters: str = ""
    """default preset: encounters flown for the data, e.g. traffic-2..20:1-3 (N = 2..20, seeds 1..3),
    groups joined by + (plain names too); empty: traffic-2..20:1-3"""
    val_fraction: float = 0.15
    """default preset: share of the encounters held out for validation (by encounter)"""
    local_weight: float = DEFAULT_LOCAL_WEIGHT
    """default preset: share of the local proposal's own kernel in a redraw, stored in the checkpoint"""
    out: str = "checkpoints"
    """where proposal.pt and proposal.json are written"""
    data: str = "experiments/data"
    """dataset directory (the dataset file and the training state live here)"""
    n_train: int = 104
    """paper preset: training scenarios (random encounters, seeds from 0)"""
    n_val: int = 16
    """paper preset: validation scenarios, drawn from the same seed range (split by scenario)"""
    n_test: int = 8
    """paper preset: held-out test scenarios (seeds from test_seed_start, never used for training)"""
    test_seed_start: int = 100000
    """paper preset: first seed of the held-out test scenarios"""
    samples: int = 300
    """proposals per MPC step of the data-generating planner (a larger search than the default's 60, so that
    the kernel learns from better plans than its own budget finds)"""
    search_rounds: int = 6
    """default preset: search rounds of the data-generating planner (6 rounds of 50: the committed checkpoint's
    data, drawn when 300 in 6 was the default)"""
    horizon: int = 6
    """MPC horizon N the proposal is trained for"""
    cost: str = ""
    """MPC cost of the data-generating planner (empty: the preset's, detour / distance)"""
    max_minutes: float = 240.0
    """time cap of each data-generating MPC run"""
    epochs: int = 200
    """training epochs (at most)"""
    patience: int = 40
    """stop after this many epochs without a better validation likelihood"""
    batch: int = 256
    """MPC steps per minibatch"""
    lr: float = 3e-3
    """peak learning rate (cosine decay to 5% over the epochs)"""
    weight_decay: float = 1e-4
    """AdamW weight decay"""
    hidden: int = 32
    """network width"""
    components: int = 16
    """mixture components per aircraft"""
    heads: int = 4
    """attention heads of the neighbour pooling"""
    uniform_weight: float = 0.05
    """paper preset: weight of the uniform proposal in the defensive mixture stored with the checkpoint
    (0.05 beat 0.2 on the validation scenarios, for the chain and for best-of-K)"""
    mirror: bool = True
    """mirror augmentation (--no-mirror to disable)"""
    seed: int = 0
    """seed of initialisation, shuffling and augmentation"""
    threads: int = 1
    """torch intra-op threads (0: torch's default; 1 is fastest for these small tensors, and far faster
    than 2 when the cores are shared)"""
    workers: int = 2
    """parallel data-generating processes (each with one torch thread); the data do not depend on it"""
    data_only: bool = False
    """generate (or complete) the dataset, then stop"""
    fresh: bool = False
    """ignore a saved training state and train from scratch (the dataset is still reused)"""
    quick: bool = False
    """smoke test: default preset random-3-s1 and random-4-s2, 24 samples, horizon 3, 45 min; paper
    preset 3+1+1 tiny scenarios (2-3 aircraft), samples 16, horizon 2, 15 min; both 2 epochs, 1 worker;
    writes to --out (default runs/train_proposal) and keeps its data there too"""


QUICK = {"n_train": 3, "n_val": 1, "n_test": 1, "samples": 16, "horizon": 2, "max_minutes": 15.0,
         "epochs": 2, "hidden": 16, "components": 2, "heads": 2, "batch": 16, "workers": 1}
QUICK_DEFAULT = {**QUICK, "samples": 24, "horizon": 3, "max_minutes": 45.0, "encounters": "random-3-s1+random-4-s2",
                 "val_fraction": 0.5}
PRESET_COST = {"default": "detour", "paper": "distance"}


def parse_encounters(spec: str) -> list[str]:
    """Scenario names of ``spec``: groups joined by ``+``, each ``PREFIX-A..B[/STEP]:SEEDS`` (``SEEDS``
    as ``S1-S2`` or ``S1,S2,...``; ``PREFIX-N-sS`` for N = A, A + STEP, .. <= B and every seed, seed
    by seed) or a plain name."""
    names: list[str] = []
    for group in (g.strip() for g in spec.split("+")):
        if not group:
            continue
        m = re.fullmatch(r"([a-z][a-z0-9]*)-(\d+)\.\.(\d+)(?:/(\d+))?:([\d,\-]+)", group)
        if m is None:
            if ".." in group or ":" in group:
                raise ConfigError(f"encounters: cannot read {group!r} (expected e.g. traffic-2..20:1-3)")
            names.append(group)
            continue
        prefix, lo, hi, step, seeds = m.group(1), int(m.group(2)), int(m.group(3)), int(m.group(4) or 1), m.group(5)
        if "-" in seeds:
            a, _, b = seeds.partition("-")
            if not a or not b or "," in seeds:
                raise ConfigError(f"encounters: bad seed range {seeds!r} in {group!r}")
            seed_list = list(range(int(a), int(b) + 1))
        else:
            seed_list = [int(x) for x in seeds.split(",") if x]
        if lo > hi or not seed_list or step < 1:
            raise ConfigError(f"encounters: empty group {group!r}")
        names += [f"{prefix}-{n}-s{sd}" for sd in seed_list for n in range(lo, hi + 1, step)]  # seed-major
    if len(set(names)) != len(names):
        raise ConfigError(f"encounters: {spec!r} names an encounter twice")
    return names


def seed_of(name: str) -> int:
    """The seed in a ``...-sSEED`` name (the planner seed of its run), else 0."""
    m = re.search(r"-s(\d+)$", name)
    return int(m.group(1)) if m else 0


def planner_config(args: Args, seed: int = 0) -> MPCConfig:
    """The data-generating planner of ``args.preset`` (planner seed ``seed``)."""
    cost = args.cost or PRESET_COST[args.preset]
    if args.preset == "paper":
        # no warm start: every chosen z is then the best of `samples` fresh uniform proposals (with it,
        # about half the steps keep the shifted previous plan, whose repeated last segment, and the
        # nominal z = 0.5 plan of the first step, are point masses a density would chase)
        return MPCConfig.paper(samples=args.samples, horizon=args.horizon, cost=cost,
                               max_minutes=args.max_minutes, seed=seed, warm_start=False)
    return MPCConfig(cost=cost, horizon=args.horizon, max_minutes=args.max_minutes,
                     seed=seed).with_options(samples=args.samples, search_rounds=args.search_rounds)


def n_aircraft_of(seed: int, quick: bool = False) -> int:
    """Aircraft count of scenario ``seed``: 2..8 cycling with the seed (2..3 in quick mode)."""
    return 2 + seed % (2 if quick else 7)


def split_seeds(args: Args) -> dict[str, list]:
    """Scenario keys of the train / val / test sets: the paper preset's seeds (val drawn by a seeded
    permutation, test from ``test_seed_start``), the default preset's encounter names (val a seeded
    ``val_fraction`` of them, no test set: evaluate on fresh encounters, experiments/eval_proposal.py)."""
    if args.preset == "default":
        names = parse_encounters(args.encounters)
        perm = np.random.default_rng(12345 + args.seed).permutation(len(names))
        n_val = min(len(names) - 1, max(1, round(args.val_fraction * len(names)))) if len(names) > 1 else 0
        val = sorted((names[i] for i in perm[:n_val]), key=names.index)
        train = [n for n in names if n not in val]
        return {"train": train, "val": val, "test": []}
    pool = np.arange(args.n_train + args.n_val)
    perm = np.random.default_rng(12345 + args.seed).permutation(pool)
    val = sorted(int(s) for s in perm[: args.n_val])
    train = sorted(int(s) for s in perm[args.n_val:])
    test = list(range(args.test_seed_start, args.test_seed_start + args.n_test))
    return {"train": train, "val": val, "test": test}


# ------------------------------------------------------------------------------------- data
def data_config(args: Args) -> dict[str, Any]:
    """What determines the dataset (a stored file must match it): the data-generating planner's
    whole config (its seed aside, which is each encounter's) and digest, and the record version."""
    planner = planner_config(args).to_dict()
    planner.pop("seed")
    if args.preset == "paper":
        return {"samples": args.samples, "horizon": args.horizon, "cost": args.cost, "max_minutes": args.max_minutes,
                "proposal": "uniform", "warm_start": 0, "planner_seed": "scenario seed", "quick": int(args.quick),
                "planner": planner, "planner_digest": planner_digest(planner_config(args))}
    return {"preset": "default", "version": DEFAULT_DATA_VERSION, "planner": planner,
            "planner_digest": planner_digest(planner_config(args)), "planner_seed": "encounter seed",
            "quick": int(args.quick)}


def data_path(args: Args) -> Path:
    key = hashlib.sha256(json.dumps(data_config(args), sort_keys=True).encode()).hexdigest()[:10]
    quick = "_quick" if args.quick else ""
    if args.preset == "paper":
        return Path(args.data) / f"proposal_paper_N{args.horizon}_K{args.samples}_{args.cost}{quick}_{key}.pt"
    return Path(args.data) / f"proposal_default_N{args.horizon}{quick}_{key}.pt"


def load_dataset(path: Path, config: dict[str, Any]) -> dict[str, Any]:
    """The stored dataset at ``path`` (or an empty one); ConfigError if it was made differently."""
    if not path.exists():
        return {"format": DATA_FORMAT, "version": DATA_VERSION, "config": config, "scenarios": {}}
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ConfigError(f"{path}: unreadable dataset ({exc}); delete it to regenerate") from None
    if not isinstance(data, dict) or data.get("format") != DATA_FORMAT or data.get("version") != DATA_VERSION:
        raise ConfigError(f"{path}: not an nftorch proposal dataset of version {DATA_VERSION}")
    if data.get("config") != config:
        raise ConfigError(f"{path}: dataset made with {data.get('config')}, this run needs {config}; "
                          "delete it or choose another --data directory")
    return data


def run_scenario(seed: int, args: Args) -> dict[str, Any]:
    """One data-generating MPC run of the paper preset: the per-step examples of scenario ``seed``
    (internal units)."""
    scenario = random_encounter(n_aircraft_of(seed, args.quick), seed)
    planner = MPCPlanner(planner_config(args, seed))
    started = time.perf_counter()
    result = planner.run(scenario, progress=False)
    if not result.complete:  # run() returns a partial result on Ctrl-C: never store it as finished
        raise KeyboardInterrupt
    loop = planner.closed_loop(scenario, torch.float64)  # the planner's own destinations / radii (internal)
    fallback = torch.zeros(result.mpc_steps, dtype=torch.bool)
    fallback[result.fallback_steps] = True
    costs = torch.tensor([info.best_cost for info in result.plan_infos], dtype=torch.float64)
    return {
        "seed": seed,
        "n_aircraft": scenario.n_aircraft,
        "length_scale_nm": float(scenario.workspace_radius_nm),
        "states": result.step_states().float().clone(),  # (S, A, 4)
        "active": result.step_active().clone(),  # (S, A)
        "z": result.applied_z.float().clone(),  # (S, A, N, 2)
        "destinations": loop.destinations.float().clone(),  # (A, 3)
        "radii": loop.radii.float().clone(),  # (A,)
        "fallback": fallback,  # (S,)
        "best_cost": costs,  # (S,)
        "best_index": torch.tensor([info.best_index for info in result.plan_infos]),  # (S,)
        "steps": result.mpc_steps,
        "all_arrived": int(result.metrics.all_arrived),
        "los_count": int(result.metrics.los_count),
        "gen_time_s": time.perf_counter() - started,
    }


class RecordingLocal(LocalProposal):
    """The local proposal, drawing exactly as it does, that keeps the context of each step's first
    call (round 0: the anchors, the involved aircraft)."""

    name = "local"

    def __init__(self):
        super().__init__()
        self.first = None

    def sample(self, context, n, generator):
        if self.first is None:
            self.first = context
        return super().sample(context, n, generator)


def run_encounter(name: str, args: Args) -> dict[str, Any]:
    """One run of the default resolver on encounter ``name`` (planner seed: its seed): per step the
    state planned from, the flying, involved and redrawn aircraft, the warm start and the chosen ``z``."""
    scenario = resolve_scenario(name)
    recorder = RecordingLocal()
    planner = MPCPlanner(planner_config(args, seed_of(name)).with_options(proposal=recorder))
    steps: list[dict[str, Any]] = []
    plan = planner.plan

    def recording_plan(*a, **kw):
        recorder.first = None
        out = plan(*a, **kw)
        ctx = recorder.first
        steps.append({"searched": ctx is not None, "ctx": ctx, "z": out[0].z, "fallback": out[1].fallback,
                      "plan_time_s": out[1].plan_time_s})
        return out

    planner.plan = recording_plan  # run() calls self.plan each step
    started = time.perf_counter()
    result = planner.run(scenario, progress=False)
    if not result.complete:
        raise KeyboardInterrupt
    a, n_seg = scenario.n_aircraft, args.horizon
    states, active = result.step_states().float(), result.step_active()
    warm = torch.zeros(len(steps), a, n_seg, 2)
    involved = torch.zeros(len(steps), a, dtype=torch.bool)
    redrawn = torch.zeros(len(steps), a, dtype=torch.bool)
    for k, st in enumerate(steps):
        ctx = st["ctx"]
        if ctx is None:
            continue
        anchors = ctx.anchors.to(st["z"].dtype)
        warm[k] = anchors[0].float()
        involved[k] = ctx.involved.cpu()
        redrawn[k] = (st["z"].unsqueeze(0) != anchors).flatten(2).any(-1).all(0) & ctx.active.cpu()
        states[k] = ctx.state.float().cpu()  # the state the planner saw
    loop = planner.closed_loop(scenario, torch.float64)
    return {
        "name": name,
        "seed": seed_of(name),
        "n_aircraft": a,
        "length_scale_nm": float(scenario.workspace_radius_nm),
        "states": states.clone(),  # (S, A, 4)
        "active": active.clone(),  # (S, A)
        "z": result.applied_z.float().clone(),  # (S, A, N, 2)
        "warm": warm,  # (S, A, N, 2), the first anchor (zeros on steps that drew nothing)
        "involved": involved,  # (S, A)
        "redrawn": redrawn,  # (S, A): chosen plan is none of the anchors
        "searched": torch.tensor([st["searched"] for st in steps]),  # (S,) the step drew candidates
        "destinations": loop.destinations.float().clone(),
        "radii": loop.radii.float().clone(),
        "fallback": torch.tensor([bool(st["fallback"]) for st in steps]),
        "plan_time_s": torch.tensor([st["plan_time_s"] for st in steps], dtype=torch.float64),
        "steps": result.mpc_steps,
        "all_arrived": int(result.metrics.all_arrived),
        "los_count": int(result.metrics.los_count),
        "gen_time_s": time.perf_counter() - started,
    }


def save_torch(path: Path, obj: Any) -> None:
    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getvalue())


def _run_one(key, args: Args) -> dict[str, Any]:
    return run_encounter(key, args) if args.preset == "default" else run_scenario(key, args)


def _run_in_worker(key, args: Args) -> dict[str, Any]:
    torch.set_num_threads(1)
    return _run_one(key, args)


def _key(rec: dict[str, Any]) -> str:
    return str(rec.get("name", rec["seed"]))


def generate(args: Args, seeds: list) -> dict[str, Any]:
    """The dataset with every scenario of ``seeds`` (seeds of the paper preset, encounter names of
    the default; finished ones are reused; resumable)."""
    path = data_path(args)
    data = load_dataset(path, data_config(args))
    todo = [s for s in seeds if str(s) not in data["scenarios"]]
    if not todo:
        return data
    bar = tqdm(total=len(todo), desc="scenarios", unit="scen")

    def store(rec: dict[str, Any]) -> None:
        data["scenarios"][_key(rec)] = rec
        save_torch(path, data)  # atomic: an interruption keeps every finished scenario
        bar.update(1)
        bar.set_postfix(scenario=_key(rec), steps=rec["steps"])

    if args.workers <= 1:
        for seed in todo:
            store(_run_one(seed, args))
    else:
        from concurrent.futures import ProcessPoolExecutor, as_completed
        from multiprocessing import get_context

        with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
            for fut in as_completed([pool.submit(_run_in_worker, s, args) for s in todo]):
                store(fut.result())
    bar.close()
    return data


def stack_examples(data: dict[str, Any], seeds: list, horizon: int) -> dict[str, torch.Tensor]:
    """The training examples of scenarios ``seeds``, padded to the largest aircraft count: every MPC
    step that did not fall back and has a target aircraft. The targets are the flying aircraft
    (paper preset records) or the redrawn ones (default preset records, which have ``redrawn``).

    Returns ``state`` ``(M, A, 4)``, ``active`` ``(M, A)`` (False on padding), ``target`` ``(M, A)``,
    ``dest`` ``(M, A, 3)``, ``radii`` ``(M, A)``, ``R`` ``(M,)``, ``z`` ``(M, A, 2N)``, ``scenario`` ``(M,)``.
    """
    recs = [data["scenarios"][str(s)] for s in seeds]
    keys = ("state", "active", "target", "dest", "radii", "R", "z", "scenario")
    if not recs:
        return {k: torch.zeros(0) for k in keys}
    a_max = max(r["n_aircraft"] for r in recs)
    out: dict[str, list[torch.Tensor]] = {k: [] for k in keys}
    for index, r in enumerate(recs):
        target = r["redrawn"] if "redrawn" in r else r["active"]
        keep = ~r["fallback"] & target.any(-1)
        s, a = int(keep.sum()), r["n_aircraft"]
        pad = a_max - a

        def padded(t: torch.Tensor, value=0.0) -> torch.Tensor:
            return torch.nn.functional.pad(t, (0, 0) * (t.dim() - 2) + (0, pad), value=value)

        out["state"].append(padded(r["states"][keep]))
        out["active"].append(padded(r["active"][keep], False))
        out["target"].append(padded(target[keep], False))
        out["dest"].append(padded(r["destinations"].expand(s, -1, -1)))
        out["radii"].append(padded(r["radii"].expand(s, -1)))
        out["R"].append(torch.full((s,), r["length_scale_nm"]))
        out["z"].append(padded(r["z"][keep].flatten(-2)))
        out["scenario"].append(torch.full((s,), int(r["seed"]) if "name" not in r else index))
    return {k: torch.cat(v) for k, v in out.items()}


def mirror_batch(batch: dict[str, torch.Tensor], flip: torch.Tensor) -> dict[str, torch.Tensor]:
    """Reflect the scenes with ``flip`` ``(B,)`` True across the x axis (y, headings, z_bearing)."""
    f = flip.view(-1, 1)
    sign = torch.where(f, -1.0, 1.0)
    state, dest, z = batch["state"].clone(), batch["dest"].clone(), batch["z"].clone()
    state[..., 1] *= sign
    state[..., 2] *= sign
    dest[..., 1] *= sign
    dest[..., 2] *= sign
    zb = z[..., 1::2]
    z[..., 1::2] = torch.where(f.unsqueeze(-1), 1.0 - zb, zb)
    return {**batch, "state": state, "dest": dest, "z": z}


def per_aircraft_log_prob(net: ProposalNet, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """``(B, A)`` log-density of each aircraft's chosen ``z`` (garbage on inactive rows)."""
    mix = net(batch["state"], batch["active"], batch["dest"], batch["radii"], batch["R"])
    return mixture_log_prob(mix, batch["z"].clamp(EPS, 1.0 - EPS))


def take(ex: dict[str, torch.Tensor], idx: torch.Tensor) -> dict[str, torch.Tensor]:
    return {k: v[idx] for k, v in ex.items()}


@torch.no_grad()
def evaluate(net: ProposalNet, ex: dict[str, torch.Tensor], uniform_weight: float) -> dict[str, float]:
    """Mean log-density per target aircraft-step (net alone), and per step of the joint density of
    the targets (net alone, and in the defensive mixture with ``uniform_weight``); uniform scores 0."""
    net.eval()
    lp = []
    for idx in torch.arange(len(ex["R"])).split(256):
        b = take(ex, idx)
        lp.append(torch.where(b["target"], per_aircraft_log_prob(net, b), 0.0))
    if not lp:
        return {"loglik_per_aircraft_step": math.nan, "loglik_per_step": math.nan,
                "mixture_loglik_per_step": math.nan, "steps": 0, "aircraft_steps": 0}
    lp = torch.cat(lp).double()
    n_act = ex["target"].sum()
    joint = lp.sum(-1)
    w = uniform_weight
    mixed = torch.logaddexp(math.log1p(-w) + joint, torch.full_like(joint, math.log(w))) if 0 < w < 1 else joint
    return {"loglik_per_aircraft_step": float(lp.sum() / n_act), "loglik_per_step": float(joint.mean()),
            "mixture_loglik_per_step": float(mixed.mean()), "steps": int(len(joint)),
            "aircraft_steps": int(n_act)}


# ------------------------------------------------------------------------------------- training
def train_key(args: Args) -> dict[str, Any]:
    """What determines the training run (a saved state must match it to be resumed)."""
    keys = ("preset", "encounters", "val_fraction", "n_train", "n_val", "samples", "horizon", "cost", "max_minutes",
            "epochs", "batch", "lr", "weight_decay", "hidden", "components", "heads", "mirror", "seed", "patience",
            "quick")
    return {**{k: getattr(args, k) for k in keys}, "data": data_path(args).name}


def lr_at(args: Args, epoch: int) -> float:
    return args.lr * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * epoch / max(1, args.epochs))))


def train(args: Args, net: ProposalNet, train_ex, val_ex, state_path: Path) -> dict[str, Any]:
    """Train ``net`` in place (ends with the best-validation weights); returns the training state."""
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    gen = torch.Generator().manual_seed(args.seed)
    st: dict[str, Any] = {"format": STATE_FORMAT, "key": train_key(args), "epoch": 0, "history": [],
                          "best_val": -math.inf, "best_epoch": -1, "best_state": None, "done": 0,
                          "train_time_s": 0.0}
    if state_path.exists() and not args.fresh:
        try:
            saved = torch.load(state_path, map_location="cpu", weights_only=True)
        except Exception as exc:
            print(f"ignoring unreadable training state {state_path}: {exc}")
            saved = None
        if isinstance(saved, dict) and saved.get("key") == st["key"]:
            net.load_state_dict(saved["model"])
            opt.load_state_dict(saved["optim"])
            gen.set_state(saved["gen"])
            st = {k: saved[k] for k in st}
            print(f"resuming training from {state_path} at epoch {st['epoch']}")
        elif saved is not None:
            print(f"training state {state_path} belongs to another configuration: starting fresh")
    m = len(train_ex["R"])
    bar = tqdm(range(st["epoch"], args.epochs), desc="epochs", unit="ep", initial=st["epoch"], total=args.epochs)
    for epoch in bar:
        if st["done"]:
            break
        started = time.perf_counter()
        for group in opt.param_groups:
            group["lr"] = lr_at(args, epoch)
        net.train()
        total, count = 0.0, 0
        for idx in torch.randperm(m, generator=gen).split(args.batch):
            b = take(train_ex, idx)
            if args.mirror:
                b = mirror_batch(b, torch.rand(len(idx), generator=gen) < 0.5)
            act = b["target"]
            if not bool(act.any()):
                continue
            lp = per_aircraft_log_prob(net, b)
            loss = -(torch.where(act, lp, 0.0).sum() / act.sum())
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            total += -float(loss.detach()) * int(act.sum())
            count += int(act.sum())
        val = evaluate(net, val_ex, args.uniform_weight)["loglik_per_aircraft_step"]
        st["train_time_s"] += time.perf_counter() - started
        st["history"].append({"epoch": epoch, "train": total / max(count, 1), "val": val, "lr": lr_at(args, epoch)})
        if val > st["best_val"]:
            st["best_val"], st["best_epoch"] = val, epoch
            st["best_state"] = {k: v.detach().clone() for k, v in net.state_dict().items()}
        st["epoch"] = epoch + 1
        if st["epoch"] >= args.epochs or epoch - st["best_epoch"] >= args.patience:
            st["done"] = 1
        save_torch(state_path, {**st, "model": net.state_dict(), "optim": opt.state_dict(), "gen": gen.get_state()})
        bar.set_postfix(train=f"{total / max(count, 1):.2f}", val=f"{val:.2f}", best=f"{st['best_val']:.2f}@{st['best_epoch']}")
    bar.close()
    if st["best_state"] is not None:
        net.load_state_dict(st["best_state"])
    return st


def versions() -> dict[str, str]:
    return {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "nftorch": nftorch.__version__, "platform": platform.platform()}


def curve_summary(history: list[dict]) -> list[dict]:
    """About ten evenly spaced epochs of the training curve (plus the last)."""
    if not history:
        return []
    picks = sorted(set(np.linspace(0, len(history) - 1, min(10, len(history))).round().astype(int).tolist()))
    return [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in history[i].items()} for i in picks]


def git_commit() -> str:
    """The repository's commit (``git describe --always --dirty``), or ``unknown``."""
    try:
        return subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"], cwd=Path(__file__).parent,
                              capture_output=True, text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(Args, argv)
    given = explicit_options(Args, argv)
    if args.preset not in PRESETS:
        raise ConfigError(f"preset must be one of {', '.join(PRESETS)}, got {args.preset!r}")
    if args.quick:
        quick = QUICK_DEFAULT if args.preset == "default" else QUICK
        args = dataclasses.replace(args, **{k: v for k, v in quick.items() if k not in given})
        if "data" not in given:
            args.data = str(Path(args.out) / "data")
    if not args.cost:
        args.cost = PRESET_COST[args.preset]
    if args.preset == "default" and not args.encounters:
        args.encounters = DEFAULT_ENCOUNTERS
    if args.threads:
        torch.set_num_threads(args.threads)
    if not 0.0 <= args.uniform_weight <= 1.0:
        raise ConfigError(f"uniform_weight must be in [0, 1], got {args.uniform_weight}")
    if not 0.0 <= args.local_weight <= 1.0:
        raise ConfigError(f"local_weight must be in [0, 1], got {args.local_weight}")
    out, data_dir = Path(args.out), Path(args.data)
    seeds = split_seeds(args)

    t0 = time.perf_counter()
    data = generate(args, seeds["train"] + seeds["val"] + seeds["test"])
    gen_wall = time.perf_counter() - t0
    if args.data_only:
        print(f"dataset {data_path(args)}: {len(data['scenarios'])} scenarios ({gen_wall:.0f} s this run)")
        return {"data": str(data_path(args)), "scenarios": len(data["scenarios"])}
    recs = [data["scenarios"][str(s)] for split in seeds.values() for s in split]
    ex = {k: stack_examples(data, seeds[k], args.horizon) for k in seeds}

    torch.manual_seed(args.seed)  # initialisation only; shuffling uses its own generator
    net = ProposalNet(ProposalNetConfig(horizon=args.horizon, components=args.components, hidden=args.hidden,
                                        heads=args.heads))
    t1 = time.perf_counter()
    key = hashlib.sha256(json.dumps(train_key(args), sort_keys=True).encode()).hexdigest()[:10]
    st = train(args, net, ex["train"], ex["val"], data_dir / f"proposal_train_state_{key}.pt")
    train_wall = time.perf_counter() - t1
    metrics = {k: evaluate(net, ex[k], args.uniform_weight) for k in seeds if len(ex[k]["R"])}

    default = args.preset == "default"
    # the planner the proposal is for: the default's; for the paper preset the paper planner with its
    # warm start (the data were generated without it, see planner_config)
    planner = planner_config(args) if default else MPCConfig.paper(cost=args.cost, horizon=args.horizon)
    data_summary = {
        "file": str(data_path(args)), "digest": data_path(args).stem.rsplit("_", 1)[-1],
        "config": data_config(args), "seeds": seeds,
        "scenarios": len(recs), "mpc_steps": int(sum(r["steps"] for r in recs)),
        "fallback_steps": int(sum(int(r["fallback"].sum()) for r in recs)),
        "examples": {k: int(ex[k]["target"].sum()) if len(ex[k]["R"]) else 0 for k in seeds},
        "generation_time_s": float(sum(r["gen_time_s"] for r in recs)),
        "generation_wall_this_run_s": gen_wall,
        "all_arrived_fraction": float(np.mean([r["all_arrived"] for r in recs])) if recs else math.nan,
        "los_scenarios": int(sum(r["los_count"] > 0 for r in recs)),
    }
    if default:
        data_summary["encounters"] = args.encounters
        data_summary["searched_steps"] = int(sum(int(r["searched"].sum()) for r in recs))
    else:
        data_summary["n_aircraft_rule"] = "2 + seed % 7" if not args.quick else "2 + seed % 2"
        data_summary["test_scenarios"] = [f"random-{n_aircraft_of(s, args.quick)}-s{s}" for s in seeds["test"]]
    meta = {"kernel": "local" if default else "full", "planner": planner_meta(planner, args.preset),
            "domain": planner.to_dict()["domain"], "horizon": args.horizon, "cost": args.cost,
            "samples": args.samples, "trained_epochs": st["epoch"], "best_epoch": st["best_epoch"],
            "data": {k: data_summary[k] for k in ("file", "digest", "scenarios", "mpc_steps", "examples")}
            | ({"encounters": args.encounters} if default else {}),
            "commit": git_commit(), "nftorch": str(nftorch.__version__), "torch": str(torch.__version__)}
    if default:
        meta |= {"local_weight": args.local_weight, "p_involved": LocalProposal().p_involved,
                 "p_other": LocalProposal().p_other,
                 "val_loglik_per_aircraft_step": metrics.get("val", {}).get("loglik_per_aircraft_step", math.nan)}
    else:
        meta |= {"uniform_weight": args.uniform_weight,
                 "test_loglik_per_aircraft_step": metrics.get("test", {}).get("loglik_per_aircraft_step", math.nan)}
    ckpt = save_checkpoint(out / "proposal.pt", net, meta)
    sidecar = {
        "checkpoint": str(ckpt), "sha256": hashlib.sha256(ckpt.read_bytes()).hexdigest(),
        "size_bytes": ckpt.stat().st_size, "parameters": count_parameters(net),
        "net_config": dataclasses.asdict(net.config), "training_args": dataclasses.asdict(args),
        "kernel": meta["kernel"], "planner": meta["planner"], "domain": meta["domain"], "commit": meta["commit"],
        **({"local_weight": args.local_weight} if default else {"uniform_weight": args.uniform_weight}),
        "data": data_summary,
        "metrics": metrics, "metric_unit": "nats per target aircraft-step (or per step) over the unit cube; "
                                           "uniform = 0; targets: the redrawn aircraft (default), the flying (paper)",
        "best_epoch": st["best_epoch"], "epochs_run": st["epoch"], "train_time_s": st["train_time_s"],
        "train_wall_this_run_s": train_wall, "curve": curve_summary(st["history"]),
        "versions": versions(), "threads": torch.get_num_threads(),
    }
    atomic_write_text(out / "proposal.json", dumps_strict(sidecar))

    d = sidecar["data"]
    print(f"\nlearned proposal ({args.preset} planner {meta['planner']['digest']}, kernel {meta['kernel']}): "
          f"{sidecar['parameters']} parameters, horizon {args.horizon}, {args.components} components, "
          f"checkpoint {ckpt} ({sidecar['size_bytes'] / 1024:.0f} KiB)")
    print(f"data: {d['scenarios']} scenarios ({len(seeds['train'])} train / {len(seeds['val'])} val / "
          f"{len(seeds['test'])} test), {d['mpc_steps']} MPC steps ({d['fallback_steps']} fallback steps left out), "
          f"examples {d['examples']}, generation {d['generation_time_s']:.0f} s in all ({gen_wall:.0f} s this run)")
    print(f"training: {st['epoch']} epochs, best {st['best_epoch']}, {st['train_time_s']:.0f} s")
    for row in sidecar["curve"]:
        print(f"  epoch {row['epoch']:4d}  train {row['train']:7.3f}  val {row['val']:7.3f}")
    print("log-likelihood (nats; uniform = 0):  per aircraft-step | per step (net) | per step (mixture)")
    for k, v in metrics.items():
        print(f"  {k:5s} {v['loglik_per_aircraft_step']:8.3f} | {v['loglik_per_step']:8.3f} | "
              f"{v['mixture_loglik_per_step']:8.3f}   ({v['steps']} steps)")
    return sidecar


if __name__ == "__main__":
    main()
