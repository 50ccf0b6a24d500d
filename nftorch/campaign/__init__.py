"""Safety campaigns: thousands of encounters, resumable, on a local process pool or on Ray.

::

    from nftorch.campaign import run_campaign, report
    summary = run_campaign("traffic-2..30:0-1999", "runs/campaign", workers=2)
    doc = report("runs/campaign")        # report.md, report.json and figures in the directory

Modules: :mod:`.spec` (SPEC -> encounters and their seeds), :mod:`.config` (campaign.json),
:mod:`.worker` (one encounter -> one row), :mod:`.outcome` (the row's fields), :mod:`.engine`
(local pool, Ray), :mod:`.store` (results.jsonl, append-only, resumable), :mod:`.runner`
(run_campaign, rerun), :mod:`.report` and :mod:`.stats` (Clopper-Pearson), :mod:`.cli`.
"""

from .report import write_report as report
from .runner import CampaignSummary, rerun_encounter, run_campaign
from .spec import Encounter, parse_spec
from .stats import clopper_pearson, upper_bound

__all__ = ["run_campaign", "report", "rerun_encounter", "CampaignSummary", "Encounter", "parse_spec",
           "clopper_pearson", "upper_bound"]
