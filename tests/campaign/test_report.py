"""report.md: one function per section, in a fixed order; the sections not run say so."""

from __future__ import annotations

import re

from uwb_companion.commands.campaign import swarm_size_table
from uwb_companion.commands.campaign_report import report_markdown
from uwb_companion.sim.campaign import SCALES, CampaignPlan, parse_architecture, run_campaign

_HEADINGS = [
    "# Simulation campaign: the paper's figures and ours",
    "## Configurations",
    "## The paper's statements against our figures",
    "## Figure 11: average errors",
    "## Figures 7, 8b and 9: maximum minimal achievable error",
    "## Figure 10: slices through the δ-ball around non-converging points",
    "## Beyond the paper: the tracker over N packets (local exploration)",
    "## Beyond the paper: swarm size with the solver's real cost",
    "## Files",
]


def test_report_sections_in_order_and_the_ones_not_run_say_so() -> None:
    plan = CampaignPlan(
        architectures=(parse_architecture("a2s6S25"),),
        scale=SCALES["smoke"],
        seed=1,
        solvers=("default",),
        tracker=False,
    )
    tables = run_campaign(plan)
    cost = {"default_batched_s": 2e-5, "default_single_s": 3e-4, "nelder_mead_s": 0.0}
    _, limits = swarm_size_table(cost, 6)
    meta = {"command": "c", "wall_s": 1.5, "workers": 1, "cluster": None, "cpus": 2}
    meta |= {"python": "3.11", "numpy": "2"}
    md = report_markdown(plan, tables, cost, limits, meta, ["fig07_09_maxmin_a2s6S25.png"])
    assert re.findall(r"^#+ .*$", md, flags=re.MULTILINE) == _HEADINGS
    # no nelder-mead: no Figure 10; --no-tracker: no tracker table
    assert "Not run (needs nelder-mead among the solvers and slice_points > 0)." in md
    assert "Not run (`--no-tracker`)." in md
    assert "![fig07_09_maxmin_a2s6S25.png](fig07_09_maxmin_a2s6S25.png)" in md
    # a cost of 0 s (not measured) is left out of the cost table
    assert "nelder-mead, one packet per call" not in md
    assert "| a2s6S25 | default |" in md
