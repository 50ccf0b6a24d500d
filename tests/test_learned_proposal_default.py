"""The learned proposal of the default resolver (issue 34): the local search with a learned redraw
kernel, the checkpoint's planner and goal domain, and train_proposal.py --preset default's data."""

import math
from pathlib import Path

import pytest
import torch
from experiment_scripts import load_experiment

from nftorch import MPCConfig, MPCPlanner, random_encounter
from nftorch.errors import CheckpointError, ConfigError
from nftorch.goals import GoalDomain
from nftorch.learned_proposal import (
    LearnedLocalProposal, LearnedMixture, ProposalNet, ProposalNetConfig, check_planner, load_proposal,
    planner_digest, planner_meta, save_checkpoint,
)
from nftorch.proposals import LocalProposal, PlanContext, make_proposal
from nftorch.simulation import build_closed_loop, initial_state

ROOT = Path(__file__).resolve().parents[1]


def peaked_net(horizon=2, at=0.9) -> ProposalNet:
    """A net whose every aircraft's mixture is a narrow peak at ``z = at`` (whatever the state)."""
    net = ProposalNet(ProposalNetConfig(horizon=horizon, hidden=16, heads=2, components=2))
    k, d = 2, 2 * horizon
    with torch.no_grad():
        last = net.head[-1]
        last.weight.zero_()
        last.bias.zero_()
        last.bias[k: k + k * d] = math.log(at / (1 - at))  # mu = logit(at) (tanh-squashed: close to it)
        last.bias[k + k * d:] = -20.0  # log s at its lower bound
    return net.eval()


def context(n=5, horizon=2, involved=(0, 2), seed=3) -> PlanContext:
    sc = random_encounter(n, seed=seed)
    loop = build_closed_loop(sc, dtype=torch.float32)
    ctx = PlanContext(initial_state(sc, torch.float32)[0], torch.ones(n, dtype=torch.bool), loop.destinations,
                      loop.radii, horizon, sc.workspace_radius_nm)
    g = torch.Generator().manual_seed(seed)
    ctx.anchors = torch.rand(3, n, horizon, 2, generator=g) * 0.5  # all anchors below 0.5
    ctx.involved = torch.zeros(n, dtype=torch.bool)
    ctx.involved[list(involved)] = True
    return ctx


def reference_local_sample(context, n, generator, p_involved=0.2, p_other=0.02):
    """LocalProposal.sample as it was written before it was split into start/redraw_kernel."""
    anchors = context.anchors
    m, a = anchors.shape[:2]
    dtype = context.state.dtype
    pick = torch.randint(m, (n, a), generator=generator)
    z = anchors.to(dtype)[pick, torch.arange(a)]
    involved = context.involved & context.active
    p = torch.where(involved, p_involved, p_other).to(dtype)
    redraw = torch.rand(n, a, generator=generator, dtype=dtype) < p
    if bool(involved.any()):
        idx = involved.nonzero().flatten()
        forced = idx[torch.randint(len(idx), (n,), generator=generator)]
        redraw[torch.arange(n), forced] = True
    scale = torch.tensor((0.05, 0.15, math.inf), dtype=dtype)
    scale = scale[torch.randint(3, (n, a, 1, 1), generator=generator)]
    step = torch.randn(z.shape, generator=generator, dtype=dtype) * scale
    uniform = torch.rand(z.shape, generator=generator, dtype=dtype)
    fresh = torch.where(torch.isinf(scale), uniform, (z + step.nan_to_num(0.0)).clamp(0.0, 1.0))
    return torch.where(redraw[..., None, None], fresh, z)


def test_local_proposal_draws_as_before_and_the_learned_one_with_weight_1_is_it():
    ctx = context(n=6, involved=(1, 3, 4))
    for seed in range(3):
        want = reference_local_sample(ctx, 40, torch.Generator().manual_seed(seed))
        z, log_g = LocalProposal().sample(ctx, 40, torch.Generator().manual_seed(seed))
        assert torch.equal(z, want) and (log_g == 0).all()
        z1, _ = LearnedLocalProposal(peaked_net(), local_weight=1.0).sample(ctx, 40, torch.Generator().manual_seed(seed))
        assert torch.equal(z1, want)


def test_learned_kernel_redraws_the_local_proposals_aircraft_into_the_nets_plans():
    ctx = context(n=5, involved=(0, 2))
    prop = LearnedLocalProposal(peaked_net(at=0.9), local_weight=0.0, p_involved=0.5, p_other=0.0)
    z, log_g = prop.sample(ctx, 200, torch.Generator().manual_seed(0))
    assert z.shape == (200, 5, 2, 2) and (log_g == 0).all()
    changed = (z.unsqueeze(1) != ctx.anchors.unsqueeze(0)).flatten(3).any(-1).all(1)  # (n, A): no anchor's plan
    assert not changed[:, [1, 3, 4]].any()  # aircraft not involved keep an anchor (p_other = 0)
    assert changed.any(-1).all()  # at least one involved aircraft redrawn per candidate
    assert 0.3 < changed[:, [0, 2]].float().mean() < 0.9  # p_involved 0.5 plus the forced one
    assert ((z - 0.9).abs() < 0.02)[changed].all()  # every redrawn plan is the net's (anchors are < 0.5)
    # mixed half and half: about half of the redrawn plans are the net's, the rest the local kernel's
    mixed = LearnedLocalProposal(peaked_net(at=0.9), local_weight=0.5, p_involved=0.5, p_other=0.0)
    z2, _ = mixed.sample(ctx, 400, torch.Generator().manual_seed(1))
    ch2 = (z2.unsqueeze(1) != ctx.anchors.unsqueeze(0)).flatten(3).any(-1).all(1)
    net_share = ((z2 - 0.9).abs() < 0.02).flatten(2).all(-1)[ch2].float().mean()
    assert 0.35 < float(net_share) < 0.65


def test_the_net_runs_once_per_state_across_rounds_and_repair():
    ctx = context()
    prop = LearnedLocalProposal(peaked_net(), local_weight=0.0)
    calls = []
    real = prop.learned.net.forward
    prop.learned.net.forward = lambda *a, **k: calls.append(1) or real(*a, **k)
    g = torch.Generator().manual_seed(0)
    prop.sample(ctx, 10, g)
    later = PlanContext(ctx.state, ctx.active, ctx.destinations, ctx.radii, ctx.horizon, ctx.length_scale_nm,
                        anchors=ctx.anchors[:2].clone(), involved=ctx.involved)
    prop.sample(later, 10, g)  # a later round: other anchors, the same state
    single = prop.single_redraw()
    z, _ = single.sample(later, 10, g)  # the repair's draw shares the net and its cache
    assert len(calls) == 1
    moved = PlanContext(ctx.state + 0.01, ctx.active, ctx.destinations, ctx.radii, ctx.horizon,
                        ctx.length_scale_nm, anchors=ctx.anchors, involved=ctx.involved)
    prop.sample(moved, 10, g)
    assert len(calls) == 2


def test_single_redraw_changes_exactly_one_involved_aircraft_with_the_learned_kernel():
    ctx = context(n=5, involved=(1, 3))
    ctx.anchors = ctx.anchors[:1]
    single = LearnedLocalProposal(peaked_net(at=0.9), local_weight=0.0).single_redraw()
    assert (single.p_involved, single.p_other) == (0.0, 0.0)
    z, _ = single.sample(ctx, 50, torch.Generator().manual_seed(0))
    changed = (z != ctx.anchors[0]).flatten(2).any(-1)  # (n, A)
    assert (changed.sum(-1) == 1).all() and not changed[:, [0, 2, 4]].any()
    assert ((z - 0.9).abs() < 0.02)[changed].all()


def default_checkpoint(path, config=None, preset="default", horizon=6, **meta):
    config = config or MPCConfig()
    m = {"kernel": "local", "planner": planner_meta(config, preset), "domain": config.to_dict()["domain"],
         "local_weight": 0.3, **meta}
    return save_checkpoint(path, peaked_net(horizon=horizon), m)


def test_a_default_checkpoint_builds_the_learned_local_search_and_refuses_another_planner(tmp_path):
    path = default_checkpoint(tmp_path / "d.pt")
    prop = make_proposal(str(path), MPCConfig())
    assert isinstance(prop, LearnedLocalProposal) and prop.needs_anchors and prop.local_weight == 0.3
    make_proposal(path, MPCConfig().with_options(samples=30, seed=4, max_minutes=20.0, dtype="float64",
                                                 search_rounds=3))  # budget, seed, precision: the same planner
    assert planner_digest(MPCConfig().with_options(samples=30)) == planner_digest(MPCConfig())
    for other, what in ((MPCConfig(cost="distance"), "cost 'detour' vs 'distance'"),
                        (MPCConfig().with_options(repair_rounds=0), "repair.rounds 6 vs 0"),
                        (MPCConfig.paper(), "differs in")):
        with pytest.raises(ConfigError, match=f"d.pt: proposal trained for the default planner .*{what}") as e:
            make_proposal(path, other)
        assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="d.pt: proposal trained on the goal domain .*bearing_deg.: 30.0") as e:
        make_proposal(path, MPCConfig(domain=GoalDomain(bearing_deg=20.0)))
    assert "\n" not in str(e.value)
    with pytest.raises(CheckpointError, match="meta kernel"):
        load_proposal(save_checkpoint(tmp_path / "k.pt", peaked_net(), {"kernel": "other"}))
    assert load_proposal(path, local_weight=0.8).local_weight == 0.8


def test_a_checkpoint_without_a_named_planner_is_the_paper_planners(tmp_path):
    """Checkpoints written before issue 34 (no meta["planner"]): issue 5's, of the paper planner."""
    old = save_checkpoint(tmp_path / "old.pt", peaked_net(horizon=6),
                          {"uniform_weight": 0.05, "cost": "distance", "horizon": 6,
                           "domain": {"range_nm": [20.0, 150.0], "bearing_deg": 30.0, "reference": "destination",
                                      "margin_nm": 5.0, "capture": True}})
    prop = make_proposal(old, MPCConfig.paper(cost="distance", samples=100))
    assert isinstance(prop, LearnedMixture) and prop.uniform_weight == 0.05
    with pytest.raises(ConfigError, match="old.pt: proposal trained for the paper planner") as e:
        make_proposal(old, MPCConfig())
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="paper planner"):
        check_planner({}, MPCConfig())


def test_the_default_planner_plans_with_a_default_checkpoint(tmp_path):
    path = default_checkpoint(tmp_path / "d.pt", config=MPCConfig(horizon=3), horizon=3)
    cfg = MPCConfig(horizon=3, max_minutes=9.0).with_options(samples=24, proposal=str(path))
    planner = MPCPlanner(cfg)
    assert isinstance(planner.proposal, LearnedLocalProposal)
    res = planner.run(random_encounter(3, seed=2), progress=False)
    again = MPCPlanner(cfg).run(random_encounter(3, seed=2), progress=False)
    assert res.mpc_steps == 3 and torch.equal(res.applied_z, again.applied_z)


# ----------------------------------------------------------------------------- train_proposal.py
def test_encounter_specs():
    tp = load_experiment("train_proposal")
    assert tp.parse_encounters("traffic-2..4:1-2") == ["traffic-2-s1", "traffic-3-s1", "traffic-4-s1",
                                                       "traffic-2-s2", "traffic-3-s2", "traffic-4-s2"]
    assert tp.parse_encounters("traffic-10..30/10:7,9+paper3") == [
        "traffic-10-s7", "traffic-20-s7", "traffic-30-s7", "traffic-10-s9", "traffic-20-s9", "traffic-30-s9", "paper3"]
    for bad in ("traffic-4..2:1", "traffic-2..4:", "traffic-2..4:1+traffic-2-s1", "traffic-2..x:1"):
        with pytest.raises(ConfigError, match="encounters"):
            tp.parse_encounters(bad)


def test_the_dataset_key_names_the_planner():
    tp = load_experiment("train_proposal")
    a = tp.Args(preset="default", encounters="traffic-2..3:1")
    data_planner = MPCConfig().with_options(samples=300, search_rounds=6)  # the default with the data's larger search
    assert tp.data_config(a)["planner"] == {k: v for k, v in data_planner.to_dict().items() if k != "seed"}
    assert tp.data_config(a)["planner_digest"] == planner_digest(data_planner)
    paths = {tp.data_path(a), tp.data_path(tp.Args(preset="default", max_minutes=60.0)),
             tp.data_path(tp.Args(preset="default", cost="distance")), tp.data_path(tp.Args(preset="paper")),
             tp.data_path(tp.Args(preset="paper", samples=100))}
    assert len(paths) == 5
    assert tp.data_path(a) == tp.data_path(tp.Args(preset="default", encounters="traffic-5..9:4"))  # one dataset grows


def test_recorded_steps_are_the_default_resolvers_own(tmp_path):
    tp = load_experiment("train_proposal")
    args = tp.Args(preset="default", cost="detour", horizon=3, samples=24, max_minutes=30.0, data=str(tmp_path))
    rec = tp.run_encounter("random-3-s1", args)
    plain = MPCPlanner(tp.planner_config(args, 1)).run(random_encounter(3, 1), progress=False)
    assert torch.equal(rec["z"], plain.applied_z.float())  # recording changes nothing in the run
    assert rec["redrawn"].any() and rec["searched"].any()
    direct = torch.stack([torch.tensor([r, 0.5]).expand(3, 3, 2) for r in (1.0, 0.85, 0.7)])
    for k in range(rec["steps"]):
        if not rec["searched"][k]:
            assert not rec["redrawn"][k].any()
            continue
        anchors = torch.cat((rec["warm"][k].unsqueeze(0), direct.float()))
        same = (rec["z"][k].unsqueeze(0) == anchors).flatten(2).all(-1).any(0)  # (A,) an anchor's plan
        assert torch.equal(rec["redrawn"][k], ~same & rec["active"][k])
    ex = tp.stack_examples({"scenarios": {"random-3-s1": rec}}, ["random-3-s1"], 3)
    assert int(ex["target"].sum()) == int(rec["redrawn"][~rec["fallback"]].sum())


def test_issue_5s_checkpoint_is_the_paper_planners():
    path = ROOT / "checkpoints" / "proposal_paper.pt"
    prop = load_proposal(path)
    assert isinstance(prop, LearnedMixture) and prop.meta["planner"]["preset"] == "paper"
    prop.check_config(MPCConfig.paper(cost="distance", samples=30))
    with pytest.raises(ConfigError, match="proposal_paper.pt: proposal trained for the paper planner"):
        prop.check_config(MPCConfig())


def test_a_setting_added_since_the_training_at_its_old_value_is_the_same_planner(tmp_path):
    sig = planner_meta(MPCConfig(), "default")
    del sig["signature"]["repair"]["max_violation"]  # as a checkpoint written before the setting existed
    sig["digest"] = "000000000000"
    path = save_checkpoint(tmp_path / "d.pt", peaked_net(horizon=6),
                           {"kernel": "local", "planner": sig, "domain": MPCConfig().to_dict()["domain"]})
    make_proposal(path, MPCConfig())
    with pytest.raises(ConfigError, match="repair.rounds 6 vs 2"):
        make_proposal(path, MPCConfig().with_options(repair_rounds=2))


def test_eval_flies_the_chosen_variants_on_fresh_encounters_only(tmp_path):
    cfg = MPCConfig(horizon=3)
    path = default_checkpoint(tmp_path / "p.pt", config=cfg, horizon=3)
    (tmp_path / "p.json").write_text('{"data": {"seeds": {"train": ["random-3-s1"], "val": [], "test": []}}}')
    ev = load_experiment("eval_proposal")
    common = ["--checkpoint", str(path), "--budgets", "4,8", "--max-minutes", "6"]
    with pytest.raises(ConfigError, match="random-3-s1 were flown for its training data"):
        ev.main(common + ["--encounters", "random-3-s1", "--out", str(tmp_path / "a")])
    res = ev.main(common + ["--encounters", "random-3-s7", "--variants", "learned-4", "--small-rounds", "2",
                            "--out", str(tmp_path / "b")])
    assert set(res["summary"]) == {"learned-4", "local-8"}  # the reference always flies
    assert "search rounds 2 below K=8" in (tmp_path / "b" / "table.md").read_text()
