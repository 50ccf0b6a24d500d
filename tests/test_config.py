"""The planner's configuration: its groups, the one mapping of flat options, the modes, the JSON
round trip (old flat campaign files included) and the command line generated from it."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import pytest

from nftorch import MPCConfig, MPCPlanner, ModelConfig
from nftorch.config_args import STRUCTURED, add_config_arguments, field_doc, given_options, settings
from nftorch.errors import ConfigError
from nftorch.modes import Repair, Select
from nftorch.planner.config import GROUPS, OPTIONS, FaultsConfig, RepairConfig, SearchConfig, WindPlanning
from nftorch.wind import WindConfig

CAMPAIGN = Path(__file__).resolve().parents[1] / "experiments/results/campaign/traffic-2-30/campaign.json"


def test_every_grouped_setting_has_one_flat_option():
    leaves = {f"{g}.{f.name}" for g, cls in GROUPS.items() for f in dataclasses.fields(cls)}
    assert sorted(OPTIONS.values()) == sorted(leaves)  # each leaf once, nothing else
    top = {f.name for f in dataclasses.fields(MPCConfig)}
    assert not top & set(OPTIONS)  # a flat option never shadows a field


def test_flat_options_and_groups_build_the_same_config():
    flat = MPCConfig().with_options(samples=30, repair_rounds=0, repair_mode="search", link_aware=False,
                                    wind_samples=4, refine_steps=2, speed_envelope="off", horizon=4)
    nested = MPCConfig(horizon=4, search=SearchConfig(samples=30), repair=RepairConfig(rounds=0, mode=Repair.SEARCH),
                       faults=FaultsConfig(link_aware=False), wind=WindPlanning(samples=4),
                       refine=dataclasses.replace(MPCConfig().refine, steps=2),
                       model=dataclasses.replace(MPCConfig().model, speed_envelope="off"))
    assert flat == nested
    assert MPCPlanner(samples=30, repair_rounds=0).config == MPCConfig().with_options(samples=30, repair_rounds=0)
    # a group first, then a flat option changes it
    assert MPCConfig().with_options(search=SearchConfig(rounds=2), samples=40).search == SearchConfig(samples=40, rounds=2)
    with pytest.raises(ConfigError, match="unknown planner option.*no_such"):
        MPCConfig().with_options(no_such=1)
    with pytest.raises(ConfigError, match="search must be a SearchConfig"):
        MPCConfig(search={"samples": 3})


def test_the_paper_preset_is_the_default_with_the_papers_settings():
    paper = MPCConfig.paper(samples=50)
    assert (paper.search.proposal, paper.search.select, paper.search.rounds, paper.repair.rounds) == (
        "uniform", "chain", 1, 0)
    assert (paper.fallback.tolerance, paper.faults.link_aware, paper.faults.survey_margin_sigmas) == (0.0, False, 0.0)
    assert paper.search.samples == 50 and MPCConfig.paper().search.samples == 300  # Table 2's maxsteps
    assert (MPCConfig().search.samples, MPCConfig().search.rounds) == (60, 2)  # the default's budget
    assert (paper.search.verify, MPCConfig().search.verify) == (0, 300)  # the float64 check is not the paper's


def test_modes_take_their_strings_and_are_written_as_strings():
    cfg = MPCConfig().with_options(repair_mode="min-conflict-merge", select="chain", proposal="uniform")
    assert cfg.repair.mode is Repair.MIN_CONFLICT_MERGE and cfg.search.select is Select.CHAIN
    assert cfg.repair.mode == "min-conflict-merge" and str(cfg.search.select) == "chain"
    d = json.loads(json.dumps(cfg.to_dict()))
    assert d["repair"]["mode"] == "min-conflict-merge" and d["search"]["select"] == "chain"
    with pytest.raises(ConfigError, match="acceptance must be one of correct, printed, got 'sometimes'"):
        SearchConfig(acceptance="sometimes")


@pytest.mark.parametrize("config", [
    MPCConfig(), MPCConfig.paper(),
    MPCConfig().with_options(wind_model=WindConfig(uniform_kt=(20.0, 0.0)), wind_samples=3, wind_quantile=0.9,
                             proposal="checkpoints/proposal.pt", select="chain", samples=12),
])
def test_a_config_survives_its_json(config):
    assert MPCConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


def test_a_campaign_file_written_before_the_grouping_reads_as_todays_config():
    old = json.loads(CAMPAIGN.read_text())["planner"]  # the committed 2,000-encounter campaign: flat
    assert "samples" in old and "search" not in old
    # the vehicle it was flown on: the default before issue 33 (fields added since take their old values)
    # and the search it was flown with: no float64 check of the cleared plan (fields added since take
    # their old values)
    assert MPCConfig.from_dict({**old, "seed": 0}) == MPCConfig(model=ModelConfig.legacy(),
                                                                search=SearchConfig(samples=300, rounds=6, verify=0,
                                                                                    escalate_rounds=0))
    assert MPCConfig.from_dict({"model": {"bank_limit_deg": 25.0}}).model == ModelConfig(bank_limit_deg=25.0)
    assert MPCConfig.from_dict(MPCConfig().to_dict()) == MPCConfig()  # today's files read as written
    written = MPCConfig().to_dict()  # a grouped file written before search.verify: the planner that flew it
    del written["search"]["verify"]
    assert MPCConfig.from_dict(written) == MPCConfig(search=SearchConfig(verify=0))
    before = MPCConfig().to_dict()  # written when the default searched 300 in 6 rounds: read as written
    before["search"].update(samples=300, rounds=6)
    del before["search"]["escalate_rounds"], before["search"]["escalate_size"]  # nor did it escalate
    old_search = MPCConfig.from_dict(before).search
    assert (old_search.samples, old_search.rounds, old_search.escalate_rounds) == (300, 6, 0)
    assert MPCConfig.from_dict({"search": {"samples": 30}}).search.verify == 300  # a partial one: today's
    # a knob that no longer exists is accepted only at the value it always had
    with pytest.raises(ConfigError, match="repair_polish no longer exists"):
        MPCConfig.from_dict({**old, "repair_polish": 2})
    with pytest.raises(ConfigError, match="unknown field.*sampels"):
        MPCConfig.from_dict({"sampels": 3})


def test_every_setting_is_documented_where_it_is_defined():
    for s in settings():
        assert len(field_doc(s.owner, s.field)) > 20, s.name
    for cls in (MPCConfig, *GROUPS.values()):
        for f in dataclasses.fields(cls):
            if f.name not in GROUPS:
                assert field_doc(cls, f.name), f"{cls.__name__}.{f.name}"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="t")
    add_config_arguments(p)
    return p


def test_every_scalar_setting_is_a_flag():
    flags = {a.dest for a in _parser()._actions}
    names = {s.name for s in settings()}
    scalar = {f.name for f in dataclasses.fields(MPCConfig) if f.name not in GROUPS} | set(OPTIONS)
    assert names == scalar - STRUCTURED
    assert {f"config_{n}" for n in names} <= flags


def _other_value(setting, current):
    """A valid command-line value different from ``current``."""
    kind = setting.kind
    if isinstance(current, bool):
        return None, ("--no-" if current else "--") + setting.name.replace("_", "-")
    if hasattr(kind, "choices"):
        return next(c for c in kind.choices() if c != current), None
    overrides = {"cost": "distance", "dtype": "float64", "law": "dnf-saturated", "proposal": "uniform",
                 "sampling_time_min": "1.5", "dt_min": "0.05", "wind_quantile": "0.5", "turn_rate_limit_bank_deg": "25"}
    if setting.name in overrides:
        return overrides[setting.name], None
    if current is None:
        return "0.2", None
    return (str(current + 1) if isinstance(current, int) else str(current * 0.5)), None


def test_a_flag_sets_its_setting_and_nothing_else():
    from nftorch.config_args import get

    base = MPCConfig()
    for s in settings():
        value, flag = _other_value(s, get(base, s.name))
        argv = [flag] if flag else [f"--{s.name.replace('_', '-')}", value]
        options = given_options(_parser().parse_args(argv))
        assert list(options) == [s.name], argv
        changed = base.with_options(**options)
        assert get(changed, s.name) != get(base, s.name), argv
        assert changed.with_options(**{s.name: get(base, s.name)}) == base, argv  # only that one
    # the proposal flag no longer switches the selection to the chain behind the user's back
    assert base.with_options(**given_options(_parser().parse_args(["--proposal", "x.pt"]))).search.select == "candidate"
