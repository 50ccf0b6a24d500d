"""The learned proposal (issue 5): a proper, exact, equivariant density; safe checkpoints; MH chain.
The default resolver's learned redraw kernel (issue 34): tests/test_learned_proposal_default.py."""

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from experiment_scripts import load_experiment

from nftorch import MPCConfig, MPCPlanner, random_encounter
from nftorch.errors import CheckpointError, ConfigError
from nftorch.learned_proposal import (
    LearnedLocalProposal, LearnedProposal, ProposalNet, ProposalNetConfig, count_parameters, load_net, load_proposal,
    save_checkpoint,
)
from nftorch.proposals import DefensiveMixture, PlanContext, UniformProposal, make_proposal
from nftorch.sampler import annealing_sampler
from nftorch.simulation import build_closed_loop, initial_state

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Small tensors: one intra-op thread is faster, and much faster on a shared, oversubscribed machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def make_net(horizon=2, scale=0.4, seed=0, **kw) -> ProposalNet:
    """A random net whose head is far enough from the uniform initialisation to be non-trivial."""
    torch.manual_seed(seed)
    net = ProposalNet(ProposalNetConfig(horizon=horizon, hidden=16, heads=2, components=3, **kw))
    with torch.no_grad():
        net.head[-1].weight.normal_(0.0, scale)
        net.head[-1].bias.normal_(0.0, scale)
    return net.eval()


def context(n_aircraft=4, horizon=2, seed=1, inactive=(), dtype=torch.float32) -> PlanContext:
    sc = random_encounter(n_aircraft, seed=seed)
    loop = build_closed_loop(sc, dtype=dtype)
    active = torch.ones(n_aircraft, dtype=torch.bool)
    active[list(inactive)] = False
    return PlanContext(initial_state(sc, dtype)[0], active, loop.destinations, loop.radii, horizon,
                       sc.workspace_radius_nm)


def permuted(ctx: PlanContext, perm: torch.Tensor) -> PlanContext:
    return PlanContext(ctx.state[perm], ctx.active[perm], ctx.destinations[perm], ctx.radii[perm], ctx.horizon,
                       ctx.length_scale_nm)


def grid(m: int) -> torch.Tensor:
    g = (torch.arange(m, dtype=torch.float64) + 0.5) / m
    return torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 1, 1, 2)


def integral(prop, ctx, lo=(0.0, 0.0), hi=(1.0, 1.0), m: int = 500, span: float = 18.0) -> float:
    """``int g(z) dz`` over the box ``[lo, hi]`` of ``[0, 1]^2`` by the midpoint rule in logit space
    (``z = sigmoid(u)``), which resolves the integrable edge singularities of a squashed density."""
    def axis(a, b):
        ua = -span if a <= 0 else math.log(a / (1 - a))
        ub = span if b >= 1 else math.log(b / (1 - b))
        return ua + (torch.arange(m, dtype=torch.float64) + 0.5) * ((ub - ua) / m), (ub - ua) / m

    (u0, d0), (u1, d1) = axis(lo[0], hi[0]), axis(lo[1], hi[1])
    uu = torch.stack(torch.meshgrid(u0, u1, indexing="ij"), -1).reshape(-1, 1, 1, 2)
    z = torch.sigmoid(uu)
    jac = (z * (1 - z)).prod(-1).reshape(-1)
    return float((prop.log_prob(ctx, z).double().exp() * jac).sum() * d0 * d1)


def test_small_network():
    assert count_parameters(ProposalNet()) <= 100_000


def test_density_integrates_to_one_exactly_on_a_grid():
    """1 aircraft, N = 1: the density over [0, 1]^2 integrates to 1; so does the mixture."""
    prop = LearnedProposal(make_net(horizon=1))
    ctx = context(1, horizon=1)
    assert integral(prop, ctx) == pytest.approx(1.0, abs=2e-3)
    lp = prop.log_prob(ctx, grid(100))
    assert lp.max() - lp.min() > 0.5  # non-trivial (not the uniform density)
    assert integral(DefensiveMixture(prop, 0.3), ctx) == pytest.approx(1.0, abs=2e-3)


@pytest.mark.parametrize("uniform_weight", [None, 0.3])
def test_samples_follow_the_density(uniform_weight):
    """Box frequencies of 20k samples match the density's integrals over the boxes (1 aircraft, N = 1),
    for the net alone and in the defensive mixture."""
    prop = LearnedProposal(make_net(horizon=1, seed=3, scale=0.8))
    if uniform_weight is not None:
        prop = DefensiveMixture(prop, uniform_weight)
    ctx = context(1, horizon=1)
    z, _ = prop.sample(ctx, 20_000, torch.Generator().manual_seed(0))
    z = z.reshape(-1, 2).double()
    for lo, hi in (((0, 0), (0.5, 0.5)), ((0.5, 0), (1, 0.3)), ((0.2, 0.6), (0.9, 1.0))):
        emp = ((z[:, 0] >= lo[0]) & (z[:, 0] < hi[0]) & (z[:, 1] >= lo[1]) & (z[:, 1] < hi[1])).double().mean()
        assert float(emp) == pytest.approx(integral(prop, ctx, lo, hi, m=200), abs=0.012)


def test_importance_check_many_aircraft():
    """E_uniform[g(z)] = 1 for a joint density over 3 active aircraft (one inactive)."""
    prop = LearnedProposal(make_net(horizon=1, scale=0.15))
    ctx = context(4, horizon=1, inactive=(2,))
    z = torch.rand(100_000, 4, 1, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    est = prop.log_prob(ctx, z).double().exp()
    assert est.mean().item() == pytest.approx(1.0, abs=4 * est.std().item() / math.sqrt(len(est)) + 1e-3)


@pytest.mark.parametrize("n_aircraft", [1, 2, 5, 12])
def test_samples_in_cube_and_log_prob_matches(n_aircraft):
    prop = LearnedProposal(make_net(horizon=3))
    ctx = context(n_aircraft, horizon=3, seed=4, inactive=(0,) if n_aircraft > 1 else ())
    z, log_g = prop.sample(ctx, 64, torch.Generator().manual_seed(1))
    assert z.shape == (64, n_aircraft, 3, 2) and log_g.shape == (64,) and z.dtype == torch.float32
    assert ((z >= 0) & (z <= 1)).all() and torch.isfinite(log_g).all()
    assert torch.allclose(prop.log_prob(ctx, z), log_g, atol=1e-5)
    mix = DefensiveMixture(prop, 0.2)
    zm, lm = mix.sample(ctx, 64, torch.Generator().manual_seed(1))
    assert ((zm >= 0) & (zm <= 1)).all() and torch.isfinite(lm).all() and torch.allclose(mix.log_prob(ctx, zm), lm)


def test_inactive_aircraft_are_uniform_with_log_density_zero():
    prop = LearnedProposal(make_net(horizon=2))
    ctx = context(3, horizon=2, inactive=(1,))
    z, log_g = prop.sample(ctx, 8, torch.Generator().manual_seed(2))
    z2 = z.clone()
    z2[:, 1] = torch.rand(8, 2, 2, generator=torch.Generator().manual_seed(9))
    assert torch.allclose(prop.log_prob(ctx, z2), log_g)
    assert (prop.per_aircraft_log_prob(ctx, z)[:, 1] == 0).all()


def test_outside_the_cube_has_zero_density():
    prop = DefensiveMixture(LearnedProposal(make_net(horizon=1)), 0.2)
    ctx = context(2, horizon=1)
    z = torch.full((2, 2, 1, 2), 0.5)
    z[0, 1, 0, 0] = 1.2
    lp = prop.log_prob(ctx, z)
    assert lp[0] == -math.inf and torch.isfinite(lp[1])


def test_permutation_equivariance():
    prop = LearnedProposal(make_net(horizon=2))
    ctx = context(6, horizon=2, seed=7, inactive=(4,))
    z = torch.rand(16, 6, 2, 2, generator=torch.Generator().manual_seed(0))
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    per = prop.per_aircraft_log_prob(ctx, z)
    per_p = prop.per_aircraft_log_prob(permuted(ctx, perm), z[:, perm])
    assert torch.allclose(per[:, perm], per_p, atol=1e-4)
    assert torch.allclose(prop.log_prob(ctx, z), prop.log_prob(permuted(ctx, perm), z[:, perm]), atol=1e-4)


def test_reproducible_under_a_seeded_generator():
    prop = DefensiveMixture(LearnedProposal(make_net()), 0.2)
    ctx = context(3)
    a = prop.sample(ctx, 32, torch.Generator().manual_seed(5))
    b = prop.sample(ctx, 32, torch.Generator().manual_seed(5))
    c = prop.sample(ctx, 32, torch.Generator().manual_seed(6))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]) and not torch.equal(a[0], c[0])


def test_defensive_mixture_log_density():
    net = LearnedProposal(make_net())
    ctx = context(3)
    z = torch.rand(10, 3, 2, 2, generator=torch.Generator().manual_seed(0))
    lp = net.log_prob(ctx, z).double()
    for w in (0.0, 0.2, 1.0):
        got = DefensiveMixture(net, w).log_prob(ctx, z).double()
        want = torch.log((1 - w) * lp.exp() + w)
        assert torch.allclose(got, want, atol=1e-5)
    assert torch.all(DefensiveMixture(UniformProposal(), 0.3).log_prob(ctx, z) == 0)
    with pytest.raises(ConfigError):
        DefensiveMixture(net, 1.5)


def test_checkpoint_round_trip_weights_only(tmp_path):
    net = make_net(horizon=2)
    path = save_checkpoint(tmp_path / "p.pt", net, {"uniform_weight": 0.1, "note": "x", "seeds": [1, 2]})
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == "nftorch-proposal" and raw["config"]["horizon"] == 2
    prop = load_proposal(path)
    assert isinstance(prop, DefensiveMixture) and prop.uniform_weight == 0.1
    ctx = context(3)
    z = torch.rand(4, 3, 2, 2, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(prop.base.log_prob(ctx, z), LearnedProposal(net).log_prob(ctx, z))
    for spec in (str(path), path):
        p = make_proposal(spec)
        assert isinstance(p, DefensiveMixture) and str(path) in p.name
    assert load_proposal(path, uniform_weight=0.5).uniform_weight == 0.5


def test_bad_checkpoints_raise_checkpoint_error_naming_the_file(tmp_path):
    missing = tmp_path / "missing.pt"
    with pytest.raises(CheckpointError, match="missing.pt.*not found"):
        load_proposal(missing)
    with pytest.raises(CheckpointError, match="missing.pt"):
        MPCPlanner(MPCConfig().with_options(proposal=str(missing)))
    corrupt = tmp_path / "corrupt.pt"
    good = save_checkpoint(tmp_path / "good.pt", make_net())
    corrupt.write_bytes(good.read_bytes()[:300])
    with pytest.raises(CheckpointError, match="corrupt.pt.*corrupt"):
        load_proposal(corrupt)
    unsafe = tmp_path / "unsafe.pt"
    torch.save({"format": "nftorch-proposal", "obj": ConfigError("x")}, unsafe)
    with pytest.raises(CheckpointError, match="unsafe.pt"):
        load_proposal(unsafe)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="other.pt.*not an nftorch proposal"):
        load_proposal(other)
    wrong = tmp_path / "wrong.pt"
    ck = torch.load(good, weights_only=True)
    ck["config"]["hidden"] = 32
    torch.save(ck, wrong)
    with pytest.raises(CheckpointError, match="wrong.pt.*shape"):
        load_proposal(wrong)
    with pytest.raises(CheckpointError, match="good.pt.*horizon N=2.*N=6"):
        load_net(good, horizon=6)
    prop = load_proposal(good)
    with pytest.raises(CheckpointError, match="good.pt.*horizon N=2.*N=3"):
        prop.sample(context(2, horizon=3), 4, torch.Generator().manual_seed(0))
    with pytest.raises(ConfigError, match="unknown proposal"):
        make_proposal("nope")


def test_planner_runs_with_a_checkpoint(tmp_path):
    path = save_checkpoint(tmp_path / "p.pt", make_net(horizon=2))
    sc = random_encounter(3, seed=2)
    planner = MPCPlanner(MPCConfig.paper(samples=12, horizon=2, max_minutes=9.0, proposal=str(path), seed=1))
    res = planner.run(sc, progress=False)
    assert res.mpc_steps == 3 and res.applied_z.shape == (3, 3, 2, 2)
    again = MPCPlanner(MPCConfig.paper(samples=12, horizon=2, max_minutes=9.0, proposal=path, seed=1)).run(sc, progress=False)
    assert torch.equal(res.applied_z, again.applied_z)
    assert str(path) in planner.config.to_dict()["search"]["proposal"]


def test_mh_chain_with_learned_g_targets_pi():
    """Independence MH with the learned (mixture) g over a toy cost: chain averages match pi ~ C^-J."""
    prop = DefensiveMixture(LearnedProposal(make_net(horizon=1, scale=0.6, seed=2)), 0.2)
    ctx = context(1, horizon=1)

    def cost(z):  # (n, 2) -> (n,), positive, varies by a factor ~5 over the square
        return 0.2 + ((z[:, 0] - 0.7) ** 2 + (z[:, 1] - 0.3) ** 2)

    from nftorch.sampler import AnnealingSchedule
    j = 2.0
    z, log_g = prop.sample(ctx, 30_000, torch.Generator().manual_seed(0))
    zf = z.reshape(-1, 2).double()
    chain = annealing_sampler(cost(zf), log_g, torch.Generator().manual_seed(1), AnnealingSchedule("constant", j, j))
    states = zf[torch.as_tensor(chain.states[500:])]
    g = grid(300).reshape(-1, 2)
    pi = cost(g) ** -j
    want = (pi.unsqueeze(-1) * g).sum(0) / pi.sum()
    assert torch.allclose(states.mean(0), want, atol=0.02)
    # the proposal alone is visibly biased away from pi (so the check is not vacuous)
    assert (zf.mean(0) - want).abs().max() > 0.03
    assert 0.05 < chain.acceptance_rate < 0.95


# ----------------------------------------------------------------------------- experiment scripts
def test_train_and_eval_in_process(tmp_path):
    train = load_experiment("train_proposal")
    info = train.main(["--preset", "paper", "--quick", "--out", str(tmp_path), "--n-train", "2", "--n-val", "1",
                       "--n-test", "1", "--samples", "8", "--max-minutes", "6"])
    ckpt = tmp_path / "proposal.pt"
    assert ckpt.exists() and (tmp_path / "proposal.json").exists() and info["epochs_run"] == 2
    assert torch.load(ckpt, weights_only=True)["config"]["horizon"] == 2
    # reused data, resumed (finished) training: same result without regenerating
    again = train.main(["--preset", "paper", "--quick", "--out", str(tmp_path), "--n-train", "2", "--n-val", "1",
                        "--n-test", "1", "--samples", "8", "--max-minutes", "6"])
    assert again["data"]["generation_wall_this_run_s"] < 5 and again["metrics"] == info["metrics"]
    ev = load_experiment("eval_proposal")
    res = ev.main(["--quick", "--checkpoint", str(ckpt), "--out", str(tmp_path / "eval"), "--n-scenarios", "1",
                   "--max-minutes", "6", "--budgets", "3,5"])
    assert (tmp_path / "eval" / "table.md").exists() and (tmp_path / "eval" / "samples_to_quality.png").exists()
    assert set(res["per_step"]) == {"3", "5"} and set(res["per_step"]["3"]) >= {"uniform chain@3",
                                                                  "learned chain@3", "learned best-of-K@3"}


def test_train_and_eval_scripts_quick_subprocess(tmp_path):
    """The scripts as a user runs them (about 10 s on an idle machine; the in-process test above
    covers the same paths faster)."""
    run = lambda *a: subprocess.run([sys.executable, *a], cwd=ROOT, capture_output=True, text=True, timeout=600)
    r = run("experiments/train_proposal.py", "--quick", "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr[-2000:]
    r = run("experiments/eval_proposal.py", "--quick", "--checkpoint", str(tmp_path / "proposal.pt"),
            "--out", str(tmp_path / "eval"))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Learned redraw kernel on the default resolver" in r.stdout and "| learned |" in r.stdout


def test_zero_and_all_uniform_draws():
    ctx = context(2, horizon=2)
    net = LearnedProposal(make_net())
    z, lg = net.sample(ctx, 0, torch.Generator().manual_seed(0))
    assert z.shape == (0, 2, 2, 2) and lg.shape == (0,)
    for w in (0.0, 1.0):
        z, lg = DefensiveMixture(net, w).sample(ctx, 5, torch.Generator().manual_seed(0))
        assert z.shape == (5, 2, 2, 2) and torch.isfinite(lg).all()
    assert (DefensiveMixture(net, 1.0).sample(ctx, 5, torch.Generator().manual_seed(0))[1] == 0).all()


def _fake_examples(m=40, a=3, horizon=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    state = torch.cat((torch.rand(m, a, 2, generator=g) - 0.5, torch.rand(m, a, 1, generator=g) * 6,
                       torch.full((m, a, 1), 454.0 / 18000.0)), -1)
    dest = torch.cat((torch.rand(m, a, 2, generator=g) - 0.5, torch.zeros(m, a, 1)), -1)
    active = torch.rand(m, a, generator=g) < 0.8
    return {"state": state, "active": active, "target": active, "dest": dest,
            "radii": torch.full((m, a), 2.5 / 300), "R": torch.full((m,), 300.0),
            "z": torch.rand(m, a, 2 * horizon, generator=g), "scenario": torch.zeros(m)}


def test_training_resumes_exactly_after_an_interruption(tmp_path, monkeypatch):
    tp = load_experiment("train_proposal")
    args = tp.Args(epochs=3, batch=16, hidden=16, components=2, heads=2, horizon=2, patience=10)
    ex_train, ex_val = _fake_examples(), _fake_examples(seed=1)

    def fresh_net():
        torch.manual_seed(0)
        return ProposalNet(ProposalNetConfig(horizon=2, hidden=16, heads=2, components=2))

    straight = fresh_net()
    st_a = tp.train(args, straight, ex_train, ex_val, tmp_path / "a.pt")
    saves, real_save = [], tp.save_torch

    def save_then_stop(path, obj):
        real_save(path, obj)
        saves.append(path)
        if len(saves) == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(tp, "save_torch", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        tp.train(args, fresh_net(), ex_train, ex_val, tmp_path / "b.pt")
    monkeypatch.setattr(tp, "save_torch", real_save)
    resumed = fresh_net()
    st_b = tp.train(args, resumed, ex_train, ex_val, tmp_path / "b.pt")
    assert [h["epoch"] for h in st_b["history"]] == [0, 1, 2] and st_b["history"] == st_a["history"]
    for k, v in straight.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k])


def test_data_generation_keeps_finished_scenarios(tmp_path, monkeypatch):
    tp = load_experiment("train_proposal")
    args = tp.Args(preset="paper", data=str(tmp_path), quick=True, samples=4, horizon=2, workers=1)
    calls = []

    def fake_run(seed, a):
        calls.append(seed)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return {"seed": seed, "steps": 1}

    monkeypatch.setattr(tp, "run_scenario", fake_run)
    with pytest.raises(KeyboardInterrupt):
        tp.generate(args, [5, 6, 7])
    assert list(torch.load(tp.data_path(args), weights_only=True)["scenarios"]) == ["5"]
    data = tp.generate(args, [5, 6, 7])
    assert calls == [5, 6, 6, 7] and sorted(data["scenarios"]) == ["5", "6", "7"]
    other = dataclasses.replace(args, max_minutes=9.0)  # another planner: another dataset file
    assert tp.data_path(other) != tp.data_path(args)
    tp.save_torch(tp.data_path(other), {**data, "config": tp.data_config(args)})  # a file under the wrong name
    with pytest.raises(ConfigError, match="dataset made with"):
        tp.generate(other, [5])


def test_committed_checkpoint_loads_and_plans():
    path = ROOT / "checkpoints" / "proposal.pt"
    if not path.exists():
        pytest.skip("no trained checkpoint (run experiments/train_proposal.py)")
    assert path.stat().st_size < 1_000_000
    raw = torch.load(path, weights_only=True)
    net, meta = load_net(path, horizon=6)
    assert count_parameters(net) <= 100_000 and raw["config"]["horizon"] == 6
    # the default resolver's redraw kernel, naming its planner, goal domain, data and commit
    assert meta["kernel"] == "local" and meta["planner"]["preset"] == "default" and 0.0 <= meta["local_weight"] <= 1.0
    assert meta["data"]["examples"]["train"] > 0 and meta["commit"] and meta["domain"]["extend"] is True
    prop = make_proposal(path, MPCConfig().with_options(samples=30))  # refused once the default changes: retrain
    assert isinstance(prop, LearnedLocalProposal)
    plan, info = MPCPlanner(MPCConfig().with_options(samples=16, proposal=str(path), seed=0)).plan(random_encounter(4, seed=3))
    assert plan.z.shape == (4, 6, 2) and math.isfinite(info.best_cost)


def test_proposals_register_like_costs_and_paths_load_by_suffix(tmp_path):
    import nftorch
    from nftorch.proposals import PROPOSAL_LOADERS, PROPOSALS, UniformProposal, make_proposal, register_proposal

    assert nftorch.register_proposal is register_proposal and PROPOSALS["uniform"] is UniformProposal
    assert PROPOSAL_LOADERS[".pt"] is load_proposal  # registered by nftorch.learned_proposal

    @register_proposal
    class Mine(UniformProposal):
        name = "test-mine"

    try:
        assert isinstance(make_proposal("test-mine"), Mine)
    finally:
        PROPOSALS.pop("test-mine")
    with pytest.raises(ConfigError, match="path ending in .pt"):
        make_proposal(str(tmp_path / "p.json"))
