"""nftorch as the policy of BlueSky-Gym's ``SectorCREnv-v0`` and ``HorizontalCREnv-v0``, beside flying
straight and BlueSky's MVP through the same adapter (:mod:`nftorch.bsky.gym`).

Every policy flies the same seeded episodes (seed ``s`` seeds numpy's global generator, which the
environments draw from, and ``reset(seed=s)``; nftorch's planner is seeded with ``s`` too). Per episode:
the environment's own ``total_reward``, ``total_intrusions`` (intruder-steps within 5 nm of the agent)
and ``average_drift`` (rad), the steps, whether the waypoint was reached (the horizontal one) and the
agent's closest approach at the action instants. Writes table.md, results.json (every episode), episodes.jsonl
(appended as the run goes) and bluesky_gym.png into ``--out`` (a ``--quick`` run into runs/bluesky_gym).

    python experiments/bluesky_gym.py                      # 100 episodes (seeds 0-99) per env and policy
    python experiments/bluesky_gym.py --quick              # 2 episodes, runs/bluesky_gym

Needs the ``[gym]`` extra (bluesky-gym 0.2.0, bluesky-simulator 1.1.1).
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

_HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(_HERE))
from common import explicit_options, fmt, markdown_table, parse_args  # noqa: E402

# this script's name is the package's: its folder off the path, so that `import bluesky_gym` is bluesky-gym
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]

from nftorch.io import atomic_write_text, write_result_json  # noqa: E402


@dataclass
class Args:
    """nftorch, MVP and flying straight as policies of BlueSky-Gym's conflict-resolution environments."""

    episodes: int = 100
    """seeded episodes per environment and policy"""
    seed0: int = 0
    """the first seed: episodes use seeds seed0 .. seed0 + episodes - 1"""
    envs: str = "SectorCREnv-v0,HorizontalCREnv-v0"
    """comma-separated environment ids"""
    policies: str = "straight,mvp,nftorch"
    """comma-separated policies (nftorch, nftorch-mvp: nftorch with MVP as its escape over fallback plans, mvp, straight)"""
    out: str = "experiments/results/bluesky_gym"
    """output directory"""
    tuned: str = ""
    """the seeds the adapter's choices were tuned on (written into table.md)"""
    quick: bool = False
    """tiny budget for the smoke test: 2 episodes (explicit options win)"""


QUICK = {"episodes": 2}
LABELS = {"nftorch": "nftorch (MPC + on-board loop)", "mvp": "BlueSky MVP", "straight": "straight (zero action)"}


STANDARD = ("seed", "reward", "intrusions", "drift_rad", "steps", "reached", "closest_nm")


def summarize(eps: list[dict]) -> dict:
    r = np.array([e["reward"] for e in eps])
    n = np.array([e["intrusions"] for e in eps])
    d = np.array([e["drift_rad"] for e in eps])
    c = np.array([e["closest_nm"] for e in eps])
    return {"episodes": len(eps), "reward_mean": float(r.mean()), "reward_sd": float(r.std(ddof=1)) if len(r) > 1 else 0.0,
            "intrusions_mean": float(n.mean()), "episodes_with_intrusion": int((n > 0).sum()),
            "drift_mean_rad": float(d.mean()), "closest_min_nm": float(c.min()), "closest_median_nm": float(np.median(c)),
            "steps_mean": float(np.mean([e["steps"] for e in eps])),
            "reached": int(sum(e["reached"] for e in eps)),
            # the policy's own counters, summed over the episodes (nftorch: plans, refused, fallback, ...)
            "policy_totals": {k: int(sum(e[k] for e in eps)) for k in eps[0] if k not in STANDARD}}


def paired(a: list[dict], b: list[dict]) -> dict:
    """nftorch (a) against another policy (b) on the same seeds."""
    ia = np.array([e["intrusions"] for e in a])
    ib = np.array([e["intrusions"] for e in b])
    ra = np.array([e["reward"] for e in a])
    rb = np.array([e["reward"] for e in b])
    return {"fewer_intrusions": int((ia < ib).sum()), "more_intrusions": int((ia > ib).sum()),
            "reward_higher": int((ra > rb).sum()), "reward_diff_mean": float((ra - rb).mean())}


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = list(results)
    fig, axes = plt.subplots(len(envs), 3, figsize=(12, 3.6 * len(envs)), squeeze=False)
    for row, env in zip(axes, envs):
        pols = list(results[env])
        for ax, key, title in zip(row, ("reward", "intrusions", "drift_rad"),
                                  ("episode reward", "intrusions per episode", "mean drift (rad)")):
            data = [[e[key] for e in results[env][p]] for p in pols]
            ax.boxplot(data, showmeans=True)
            ax.set_xticks(range(1, len(pols) + 1), pols)
            ax.set_title(f"{env}: {title}", fontsize=9)
            ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    args = parse_args(Args)
    if args.quick:
        given = explicit_options(Args, sys.argv[1:])
        args = Args(**{**asdict(args), **{k: v for k, v in QUICK.items() if k not in given}})
    torch.set_num_threads(1)
    os.environ.setdefault("MPLBACKEND", "Agg")
    from nftorch.bsky import gym as ngym

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "episodes.jsonl").unlink(missing_ok=True)
    seeds = list(range(args.seed0, args.seed0 + args.episodes))
    envs = [e for e in args.envs.split(",") if e]
    pols = [p for p in args.policies.split(",") if p]
    results: dict[str, dict[str, list[dict]]] = {}
    load = [os.getloadavg()[0]]
    for env_id in envs:
        env = ngym.make_env(env_id)
        results[env_id] = {}
        for name in pols:
            policy = ngym.POLICIES[name]()
            eps = []
            results[env_id][name] = eps
            for s in seeds:
                eps.append(ngym.run_episode(env, policy, s))
                print(f"{env_id} {name} seed {s}: reward {eps[-1]['reward']:.3f} intrusions {eps[-1]['intrusions']} "
                      f"drift {eps[-1]['drift_rad']:.3f}", flush=True)
                with open(out / "episodes.jsonl", "a", encoding="utf-8") as f:  # the run so far, episode by episode
                    f.write(json.dumps({"env": env_id, "policy": name, **eps[-1]}) + "\n")
            load.append(os.getloadavg()[0])
            text = write(out, results, seeds, load, args.tuned)  # after each policy: a long run keeps what it has done
        env.close()
    print(text)
    print(json.dumps({"out": str(out)}))
    return 0


def write(out: Path, results: dict, seeds: list[int], load: list[float], tuned: str = "") -> str:
    """table.md, results.json and bluesky_gym.png of the environments done so far; returns the table."""
    from nftorch.bsky import gym as ngym

    summary = {env: {p: summarize(eps) for p, eps in res.items()} for env, res in results.items()}
    vs = {env: {p: paired(res["nftorch"], res[p]) for p in res if p != "nftorch"}
          for env, res in results.items() if "nftorch" in res}
    # every other nftorch policy (nftorch-mvp) against the non-nftorch ones, episode by episode
    vs_more = {env: {a: {p: paired(res[a], res[p]) for p in res if not p.startswith("nftorch")}
                     for a in res if a.startswith("nftorch") and a != "nftorch"} for env, res in results.items()}
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parent).stdout.strip()
    except OSError:
        commit = ""
    from importlib.metadata import version

    meta = {"command": "python experiments/bluesky_gym.py " + " ".join(sys.argv[1:]), "commit": commit,
            "seeds": [seeds[0], seeds[-1]], "episodes": len(seeds),
            "versions": {k: version(k) for k in ("bluesky-gym", "bluesky-simulator", "gymnasium", "numpy", "torch")},
            "python": platform.python_version(), "load_1min": [round(x, 2) for x in load],
            "windfield_patch": "nftorch.bsky.gym.patch_windfield (BlueSky 1.1.1 under numpy >= 2.3)",
            "other_radius_nm": ngym.OTHER_RADIUS_NM, "separation_buffer_nm": ngym.SEPARATION_BUFFER_NM,
            "gym_law": ngym.GYM_LAW, "plan_period_min": ngym.GYM_PLAN_PERIOD_MIN, "reduced_replan_s": ngym.REDUCED_REPLAN_S,
            "tuned_on": tuned}
    write_result_json(out / "results.json", {"meta": meta, "summary": summary, "nftorch_vs": vs,
                                             **({"variants_vs": vs_more} if any(vs_more.values()) else {}),
                                             "episodes": results})

    headers = ["environment", "policy", "episodes", "reward mean (sd)", "intrusions / episode",
               "episodes with an intrusion", "mean drift (rad)", "closest (nm): min / median", "steps mean", "reached"]
    rows = []
    for env, res in summary.items():
        for p, s in res.items():
            rows.append([env, LABELS.get(p, p), s["episodes"], fmt(s['reward_mean'], '.3f') + f" ({fmt(s['reward_sd'], '.3f')})",
                         fmt(s["intrusions_mean"], ".3f"), s["episodes_with_intrusion"], fmt(s["drift_mean_rad"], ".4f"),
                         fmt(s['closest_min_nm'], '.2f') + " / " + fmt(s['closest_median_nm'], '.2f'), fmt(s["steps_mean"], ".1f"),
                         s["reached"] if env.startswith("Horizontal") else "-"])
    pairs = [(env, "nftorch", p, v) for env, d in vs.items() for p, v in d.items()]
    pairs += [(env, a, p, v) for env, d in vs_more.items() for a, dd in d.items() for p, v in dd.items()]
    prow = [[env, a, p, v["fewer_intrusions"], v["more_intrusions"], v["reward_higher"], fmt(v["reward_diff_mean"], ".3f")]
            for env, a, p, v in pairs]
    text = (f"# BlueSky-Gym: nftorch, BlueSky MVP and flying straight as the policy\n\n"
            f"`{meta['command']}` at `{commit[:7]}`; seeds {seeds[0]}-{seeds[-1]} (the same episodes for every policy); "
            f"bluesky-gym {meta['versions']['bluesky-gym']}, bluesky-simulator {meta['versions']['bluesky-simulator']}, "
            f"numpy {meta['versions']['numpy']} (BlueSky's wind field patched: docs/bluesky.md, \"BlueSky-Gym\"). "
            f"Load (1 min) {min(load):.1f}-{max(load):.1f}. nftorch: law "
            f"{', '.join(f'{ngym.GYM_LAW[e]} ({e})' for e in results)}, planning buffer "
            f"{ngym.SEPARATION_BUFFER_NM} nm, T = {ngym.GYM_PLAN_PERIOD_MIN} min."
            + (f" Tuned on: {tuned}." if tuned else "") + "\n\n"
            + markdown_table(headers, rows, ["", "", "right", "right", "right", "right", "right", "right", "right", "right"])
            + "\n\nIntrusions: the environments' count, intruder-steps within 5 nm of the agent. Drift: heading minus the "
              "bearing to the waypoint. Closest: the agent's closest approach at the ends of the actions (where the environments count intrusions).\n\n"
              "## nftorch against the others, episode by episode (same seeds)\n\n"
            + markdown_table(["environment", "policy", "against", "fewer intrusions", "more intrusions",
                              "reward higher", "reward difference mean"], prow,
                             ["", "", "", "right", "right", "right", "right"])
            + "\n\nbluesky-gym 0.2.0 ships no baseline figures for these environments (package source and README); "
              "none is compared.\n")
    atomic_write_text(out / "table.md", text)
    plot(results, out / "bluesky_gym.png")
    return text


if __name__ == "__main__":
    raise SystemExit(main())
