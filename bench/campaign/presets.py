"""Campaigns a command builds instead of a file: ``canloop compare``'s eco-ACC against the
baseline over seeds.

The comparison is not a full matrix: the eco-ACC's runs take the cloud options (``--cloud``,
``--link``) and the baseline's IDM takes no plan, so its runs always have the cloud off
(no planner started for them). Everything else (signals, traffic, duration) is the same
for both. Each run is a :class:`RunSpec` with the same stable key a campaign file would
give it, so a comparison resumes like any campaign.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from bench.analysis.comparison import BASELINE, ECO
from bench.campaign.spec import Campaign, RunSpec, default_execution, make_run
from bench.scenarios import SCENARIOS

CONTROLLERS = (ECO, BASELINE)
CLOUD_OPTIONS = ("cloud", "link")  # the eco-ACC's only: the baseline takes no plan


@dataclass(frozen=True)
class ComparedRun:
    """One run of a comparison and its place in the table."""

    seed: int
    controller: str
    run: RunSpec

    @property
    def name(self) -> str:
        return f"seed-{self.seed}-{self.controller}"


def compare_campaign(
    scenario: str,
    seeds: Sequence[int],
    *,
    clock: str,
    options: Mapping[str, str | None],
    duration: float | None = None,
    execution: str | None = None,
    dbc: Path | None = None,
) -> tuple[Campaign, tuple[ComparedRun, ...]]:
    """Eco then baseline for each seed. ``options``: the scenario's options (None: its
    default); the cloud options go to the eco-ACC's runs only. ``dbc``: one other than the
    bench's. ScenarioOptionError or ValueError (one line) for anything that cannot run,
    before anything runs."""
    if dbc is not None and not dbc.is_file():
        raise ValueError(f"--dbc {dbc}: no such file")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds {list(seeds)}: each seed once")
    takes_cloud = any(o.name == "cloud" for o in SCENARIOS[scenario].options)
    execution = execution or default_execution(clock)
    if execution == "co-scheduled" and clock != "virtual":
        raise ValueError("--exec co-scheduled runs in virtual time only (--clock virtual)")
    given = {k: str(v) for k, v in options.items() if v is not None}
    compared = []
    for seed in seeds:
        for controller in CONTROLLERS:
            values = {**given, "seed": str(seed), "controller": controller}
            if controller == BASELINE:
                for option in CLOUD_OPTIONS:
                    values.pop(option, None)
                if takes_cloud:
                    values["cloud"] = "off"
            run = make_run(
                scenario,
                values,
                plan=None,
                clock=clock,
                duration=duration,
                execution=execution,
                dbc=dbc,
            )
            compared.append(ComparedRun(seed, controller, run))
    campaign = Campaign(
        Path(f"compare-{scenario}"), scenario, clock, tuple(c.run for c in compared)
    )
    return campaign, tuple(compared)
