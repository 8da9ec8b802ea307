"""``canloop compare`` as a campaign preset (bench/campaign/presets.py): its runs, their keys,
and a real comparison that is rerun into the same folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench.campaign.presets import compare_campaign
from bench.campaign.runner import check_bus, run_bus
from bench.campaign.spec import expand
from bench.scenarios.base import ScenarioOptionError
from canloop.busspec import parse_bus_spec
from tests.nodes import run_cli


def test_eco_and_baseline_per_seed_the_cloud_options_for_the_eco_acc_only() -> None:
    campaign, compared = compare_campaign(
        "urban", [2, 1], clock="virtual", options={"cloud": "on", "link": "latency=0.3"}
    )
    assert [(c.seed, c.controller) for c in compared] == [
        (2, "eco"), (2, "baseline"), (1, "eco"), (1, "baseline"),
    ]  # fmt: skip
    eco, baseline = compared[0].run, compared[1].run
    assert eco.values["link"] == "latency=0.3" and eco.values["cloud"] == "on"
    assert baseline.values["cloud"] == "off" and "link" not in baseline.values
    assert campaign.runs == tuple(c.run for c in compared)
    assert {r.execution for r in campaign.runs} == {"co-scheduled"}  # virtual time's default
    assert len({r.key for r in campaign.runs}) == 4


def test_a_compared_run_has_the_key_a_campaign_file_gives_the_same_run(tmp_path: Path) -> None:
    """So a comparison's runs are campaign runs like any other (and resume like them)."""
    _campaign, compared = compare_campaign(
        "urban", [3], clock="virtual", options={"traffic": "0.5"}, duration=60.0
    )
    for c in compared:
        options = {"controller": c.controller, "traffic": "0.5"}
        if c.controller == "baseline":
            options["cloud"] = "off"
        raw = {"scenario": "urban", "seeds": [3], "duration": 60.0, "options": options}
        (run,) = expand(raw, tmp_path / "same.toml").runs
        assert run.key == c.run.key and run.cli_arguments() == c.run.cli_arguments()


def test_a_dbc_of_its_own_is_part_of_the_key(tmp_path: Path) -> None:
    dbc = tmp_path / "mine.dbc"
    dbc.write_text('VERSION ""\n')
    plain = compare_campaign("urban", [1], clock="virtual", options={})[1][0].run
    mine = compare_campaign("urban", [1], clock="virtual", options={}, dbc=dbc)[1][0].run
    assert mine.key != plain.key and mine.cli_arguments()[-2:] == ["--dbc", str(dbc)]
    with pytest.raises(ValueError, match="no such file"):
        compare_campaign("urban", [1], clock="virtual", options={}, dbc=tmp_path / "no.dbc")


@pytest.mark.parametrize(
    ("seeds", "clock", "options", "execution", "message"),
    [
        ([1, 1], "virtual", {}, None, "each seed once"),
        ([1], "real", {}, "co-scheduled", "virtual time only"),
        ([1], "virtual", {"traffic": "lots"}, None, "traffic"),
    ],
)
def test_what_cannot_run_is_refused_before_anything_runs(
    seeds: list[int], clock: str, options: dict[str, str], execution: str | None, message: str
) -> None:
    with pytest.raises((ValueError, ScenarioOptionError), match=message):
        compare_campaign("urban", seeds, clock=clock, options=options, execution=execution)


def test_each_run_gets_its_own_embedded_bus_and_a_real_bus_stays_itself() -> None:
    first, second = (run_bus(parse_bus_spec("canloop:mine")) for _ in range(2))
    assert first != second and first.startswith("canloop:mine")
    assert run_bus(None).startswith("canloop:cmp")
    assert run_bus(parse_bus_spec("socketcan:vcan0")) == "socketcan:vcan0"


def test_a_real_bus_takes_one_run_at_a_time_here() -> None:
    real = parse_bus_spec("socketcan:vcan0")
    check_bus(real, executor="local", workers=1)
    for bus in (None, parse_bus_spec("canloop:mine")):
        check_bus(bus, executor="ray", workers=8)
    with pytest.raises(ValueError, match="parallel runs need the embedded bus"):
        check_bus(real, executor="local", workers=2)
    with pytest.raises(ValueError, match=r"--executor ray: runs on .* one at a time"):
        check_bus(real, executor="ray", workers=1)


def test_compare_refuses_ray_on_a_real_bus(tmp_path: Path) -> None:
    result = run_cli("compare", "urban", "--out", str(tmp_path / "c"), "--executor", "ray",
                     "--bus", "socketcan:vcan0")  # fmt: skip
    assert result.returncode == 2 and "one at a time" in result.stderr
    assert not (tmp_path / "c").exists()


def test_compare_refuses_a_folder_that_is_not_a_comparison_s(tmp_path: Path) -> None:
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "mine.txt").write_text("keep me")
    result = run_cli("compare", "urban", "--out", str(tmp_path / "c"))
    assert result.returncode == 2 and "not empty" in result.stderr
    assert [p.name for p in (tmp_path / "c").iterdir()] == ["mine.txt"]


@pytest.mark.slow
def test_a_comparison_is_a_campaign_folder_and_a_rerun_runs_nothing_again(
    tmp_path: Path,
) -> None:
    """Seed 1, 15 s of an empty corridor: both runs are judged (and fail "route completed",
    which a 15 s run cannot), so the comparison exists and exits 0."""
    out = tmp_path / "cmp"
    argv = ("compare", "urban", "--seeds", "1", "--clock", "virtual", "--duration", "15",
            "--traffic", "0", "--out", str(out))  # fmt: skip
    first = run_cli(*argv, timeout=600)
    assert first.returncode == 0, first.stdout[-2000:] + first.stderr[-2000:]
    record = json.loads((out / "comparison.json").read_text())
    assert set(record["runs"]) == {"seed-1-eco", "seed-1-baseline"}
    for name, key in record["runs"].items():
        # the old names are links into the campaign's run folders
        assert (out / name).resolve() == (out / "runs" / key / "run").resolve()
        summary = json.loads((out / name / "summary.json").read_text())
        assert "metrics" in summary and (out / name / "trace.log").is_file()  # --keep all
        assert (out / f"{name}.console.log").read_text()
        assert (out / "runs" / key / "row.json").is_file()
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 3 and "route completed" in rows[0]
    assert "| 1 | eco |" in (out / "comparison.md").read_text()
    assert (out / "campaign.md").is_file() and (out / "results.parquet").is_file()

    rows_before = {k: (out / "runs" / k / "row.json").read_text() for k in record["runs"].values()}
    again = run_cli(*argv, timeout=600)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "2 of 2 runs finished before" in again.stdout
    after = json.loads((out / "comparison.json").read_text())
    assert after["runs"] == record["runs"]
    assert after["seeds"] == record["seeds"] and after["averages"] == record["averages"]
    for key, text in rows_before.items():
        assert (out / "runs" / key / "row.json").read_text() == text
