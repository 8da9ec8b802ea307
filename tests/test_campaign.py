"""Campaigns (bench/campaign): the matrix expansion and its keys, bad files, the results
tables, and a real campaign of ``canloop run`` processes that is killed and resumed."""

from __future__ import annotations

import io
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import psutil
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.campaign.plots import coordinates, grid_axes, pass_grid, write_plots
from bench.campaign.progress import CampaignProgress
from bench.campaign.runner import Progress, make_row, prune, read_rows, run_campaign
from bench.campaign.spec import Campaign, CampaignError, RunSpec, expand, load
from bench.campaign.tables import summary_markdown, write_tables
from bench.cli.main import main

FAULTS = Path(__file__).parent / "files" / "faults" / "catchup_inputs.toml"
CASE = "catalogue:fsra_lead_brake"  # parameters decel and speed
ROOT = Path(__file__).resolve().parent.parent

numbers = st.lists(
    st.integers(min_value=1, max_value=40).map(lambda x: x / 4), min_size=1, max_size=4,
    unique=True,
)  # fmt: skip


@settings(max_examples=40, deadline=None)
@given(decel=numbers, speed=numbers, seeds=st.lists(st.integers(1, 99), min_size=1,
                                                     max_size=3, unique=True))  # fmt: skip
def test_the_matrix_is_the_product_of_its_axes_with_stable_order_free_keys(
    decel: list[float], speed: list[float], seeds: list[int]
) -> None:
    raw: dict[str, Any] = {"scenario": CASE, "seeds": seeds,
                           "params": {"decel": decel, "speed": speed}}  # fmt: skip
    campaign = expand(raw, Path("sweep.toml"))
    assert len(campaign.runs) == len(decel) * len(speed) * len(seeds)
    assert len({r.key for r in campaign.runs}) == len(campaign.runs)
    shuffled = {**raw, "seeds": seeds[::-1], "params": {"speed": speed[::-1], "decel": decel}}
    assert {r.key for r in expand(shuffled, Path("elsewhere.toml")).runs} == {
        r.key for r in campaign.runs
    }
    for run in campaign.runs:
        args = run.cli_arguments()
        assert args[:5] == [CASE, "--clock", "virtual", "--exec", "co-scheduled"]
        assert args.count("--param") == 2 and args.count("--seed") == 1


def test_a_range_a_scalar_and_a_repeated_value() -> None:
    campaign = expand(
        {"scenario": CASE, "params": {"decel": {"from": 1.0, "to": 3.0, "step": 0.5},
                                      "speed": 20}},
        Path("c.toml"),
    )  # fmt: skip
    assert [r.labels()["param_decel"] for r in campaign.runs] == ["1", "1.5", "2", "2.5", "3"]
    assert {r.labels()["param_speed"] for r in campaign.runs} == {"20"}
    same = expand({"scenario": "catchup", "seeds": [1, 1.0, "1"]}, Path("c.toml"))
    assert len(same.runs) == 1  # one run, however it is spelled


def test_the_key_follows_the_fault_plan_s_content_not_its_name(tmp_path: Path) -> None:
    copy = tmp_path / "renamed.toml"
    copy.write_bytes(FAULTS.read_bytes())
    (tmp_path / "c.toml").touch()
    # The plan restarts a node: its process, so the runs are not co-scheduled.
    process = {"scenario": "catchup", "execution": "process"}
    here = expand({**process, "faults": [str(FAULTS)]}, tmp_path / "c.toml")
    there = expand({**process, "faults": ["renamed.toml"]}, tmp_path / "c.toml")
    none = expand({"scenario": "catchup"}, tmp_path / "c.toml")  # co-scheduled: the same key
    assert here.runs[0].key == there.runs[0].key != none.runs[0].key
    assert none.runs[0].key == expand(process, tmp_path / "c.toml").runs[0].key
    assert here.runs[0].cli_arguments()[-2:] == ["--faults", str(FAULTS)]
    with pytest.raises(CampaignError, match=r"c.toml: faults: catchup_inputs.toml has node "
                       r"faults .*: set execution = \"process\""):  # fmt: skip
        expand({"scenario": "catchup", "faults": [str(FAULTS)]}, tmp_path / "c.toml")


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ('scenario = "nope"', "scenario: 'nope' is not a scenario"),
        ('scenario = "catchup"\nseedz = [1]', "seedz: unknown key"),
        ('scenario = "catchup"\n[params]\ndecel = [1]', "params: scenario 'catchup' has no op"),
        (f'scenario = "{CASE}"\n[params]\nnope = [1]', "no parameter nope (parameters: decel"),
        ('scenario = "catchup"\nseeds = {from = 3, to = 1, step = 1}', "seeds: bad range 3..1"),
        ('scenario = "catchup"\nseeds = {from = 1, to = 1e9, step = 1}', "seeds: the range has"),
        ('scenario = "catchup"\nseeds = []', "seeds: an empty list runs nothing"),
        ('scenario = "catchup"\nseeds = [true]', "seeds: True: want a string or a number"),
        ('scenario = "catchup"\nfaults = ["missing.toml"]', "faults: missing.toml: no such file"),
        ('scenario = "catchup"\nclock = "fast"', "clock: 'fast': want one of virtual, real"),
        ('scenario = "catchup"\nexecution = "threads"', "execution: 'threads': want one of"),
        ('scenario = "catchup"\nclock = "real"\nexecution = "co-scheduled"',
         "execution: co-scheduled runs in virtual time only"),
        ('scenario = "catchup"\nduration = -1', "duration: -1: want seconds > 0"),
        ('scenario = "catchup"\nseeds = [1]\n[options]\nseed = [2]', "seeds: given twice"),
        ('scenario = "catchup"\n[options]\nseed = ["x"]', "options: "),
        ("scenario = ", "not TOML"),
    ],
)  # fmt: skip
def test_a_bad_file_is_one_line_naming_file_and_key_and_writes_nothing(
    body: str, message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(body + "\n")
    with pytest.raises(CampaignError) as error:
        load(path)
    text = str(error.value)
    assert text.startswith(f"{path}: ") and message in text and "\n" not in text
    out = tmp_path / "out"
    assert main(["campaign", str(path), "--out", str(out)]) == 2
    assert not out.exists()
    assert capsys.readouterr().err == f"canloop campaign: {text}\n"


def test_a_bad_fault_plan_is_refused_before_anything_runs(tmp_path: Path) -> None:
    (tmp_path / "plan.toml").write_text('[[faults]]\nkind = "stop"\nmessage = "NOPE"\n')
    with pytest.raises(CampaignError, match=r"c\.toml: faults: .*NOPE"):
        expand({"scenario": "catchup", "faults": ["plan.toml"]}, tmp_path / "c.toml")


def _summary(criteria: dict[str, bool], **extra: Any) -> dict[str, Any]:
    return {
        "criteria": {n: {"passed": v, "measured": 1.5, "limit": "x"} for n, v in criteria.items()},
        "metrics": {"gap": 3.0, "label": "text", "flag": True},
        **extra,
    }  # fmt: skip


def test_rows_tables_and_the_report_of_finished_runs(tmp_path: Path) -> None:
    campaign = expand({"scenario": CASE, "params": {"decel": [1, 2, 3]}}, tmp_path / "c.toml")
    good, bad, broken = campaign.runs
    rows = []
    for run, summary, error in (
        (good, _summary({"a": True, "b": True}), None),
        (bad, _summary({"a": True, "b": False}), None),
        (broken, {"aborted": "the PLANT died"}, None),
    ):
        path = tmp_path / f"{run.key}.json"
        path.write_text(json.dumps(summary))
        rows.append(make_row(run, path, 2.0, 1, error))
    assert [r["passed"] for r in rows] == [True, False, False]
    assert rows[1]["failed_criteria"] == "b" and rows[1]["measured:b"] == 1.5
    assert rows[0]["metric:gap"] == 3.0 and "metric:label" not in rows[0]
    assert "metric:flag" not in rows[0]
    assert rows[2]["error"] == "the PLANT died"
    write_tables(rows, tmp_path, campaign)
    table = pq.read_table(tmp_path / "results.parquet").to_pylist()
    assert [r["key"] for r in table] == [r.key for r in campaign.runs]
    assert table[2]["criterion:a"] is None  # every row has every column
    assert (tmp_path / "results.csv").read_text().splitlines()[0].startswith("key,scenario,")
    report = (tmp_path / "campaign.md").read_text()
    assert "3 runs, 3 finished, 1 passed" in report
    assert "| a | 2 | 2 | 100% |" in report and "| b | 1 | 2 | 50% |" in report
    worst = report.split("## Worst runs")[1]
    assert worst.index(broken.key) < worst.index(bad.key)  # not judged comes first
    assert good.key not in worst
    assert "1 not finished" in summary_markdown(rows[:2], campaign)


def test_a_passing_run_keeps_its_summary_and_report_not_its_trace(tmp_path: Path) -> None:
    for name in ("trace.log", "summary.json", "report.png"):
        (tmp_path / name).write_text("x")
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "MAB.log").write_text("x")
    prune(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.png", "summary.json"]


def _grid_rows() -> list[dict[str, Any]]:
    rows = []
    for decel in ("3", "1", "2"):
        for speed in ("20", "15"):
            passed = not (decel == "3" and speed == "20")
            rows.append({"key": f"{decel}-{speed}", "scenario": CASE, "param_decel": decel,
                         "param_speed": speed, "faults": "none", "passed": passed,
                         "failed_criteria": "" if passed else "gap", "criterion:gap": passed,
                         "measured:gap": float(decel) * float(speed), "wall_s": 1.0,
                         "error": "", "folder": "x"})  # fmt: skip
    return rows


def test_the_pass_grid_counts_runs_per_cell_over_the_two_most_swept_coordinates() -> None:
    rows = _grid_rows()
    assert coordinates(rows) == {"param_decel": ["3", "1", "2"], "param_speed": ["20", "15"]}
    assert grid_axes(rows) == ("param_decel", "param_speed")
    xs, ys, cells = pass_grid(rows, "param_decel", "param_speed")
    assert (xs, ys) == (["1", "2", "3"], ["15", "20"])  # numbers in numeric order
    assert cells == [[(1, 1), (1, 1), (1, 1)], [(1, 1), (1, 1), (0, 1)]]
    assert grid_axes([r for r in rows if r["param_speed"] == "20"]) is None  # one swept


def test_the_report_links_its_pictures(tmp_path: Path) -> None:
    campaign = expand({"scenario": CASE, "params": {"decel": [1, 2, 3], "speed": [15, 20]}},
                      tmp_path / "c.toml")  # fmt: skip
    write_tables(_grid_rows(), tmp_path, campaign)
    assert (tmp_path / "distributions.png").stat().st_size > 1000
    assert (tmp_path / "grid.png").stat().st_size > 1000
    report = (tmp_path / "campaign.md").read_text()
    assert "![distributions](distributions.png)" in report and "![grid](grid.png)" in report


def test_a_criterion_measured_infinite_is_counted_not_plotted(tmp_path: Path) -> None:
    """A gap margin with no moving lead is inf: the histogram takes the finite values (it
    raised on inf, found by canloop compare on an empty corridor)."""
    rows = _grid_rows()
    for row in rows[:2]:
        row["measured:gap"] = math.inf
    rows[2]["measured:gap"] = math.nan
    written = write_plots(rows, tmp_path)
    assert tmp_path / "distributions.png" in written
    assert (tmp_path / "distributions.png").stat().st_size > 1000
    only_inf = [{**row, "measured:gap": math.inf} for row in rows]
    assert tmp_path / "distributions.png" in write_plots(only_inf, tmp_path)


def _campaign_file(tmp_path: Path) -> Path:
    path = tmp_path / "sweep.toml"
    path.write_text(f'scenario = "{CASE}"\nduration = 4.0\n[params]\nspeed = [18.0, 20.0]\n')
    return path


@pytest.mark.slow
def test_a_killed_campaign_resumes_with_only_its_unfinished_runs(tmp_path: Path) -> None:
    """Two runs on one worker; the campaign is killed (SIGKILL, its whole process group) once
    the first run's row exists. The rerun runs only the second, and the first's row is
    untouched; both runs are failing ones (4 s of RUN: the lead does not stop), so each keeps
    its trace."""
    path, out = _campaign_file(tmp_path), tmp_path / "out"
    campaign: Campaign = load(path)
    first, second = campaign.runs
    argv = [sys.executable, "-m", "bench.cli", "campaign", str(path), "--out", str(out),
            "--executor", "local", "--workers", "1"]  # fmt: skip
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, start_new_session=True)
    row = out / "runs" / first.key / "row.json"
    deadline = time.monotonic() + 240
    while not row.exists():
        assert proc.poll() is None, "the campaign ended before its first run finished"
        assert time.monotonic() < deadline, "no run finished in 240 s"
        time.sleep(0.1)  # polling a file the campaign writes; its existence decides
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(30)
    before = row.stat().st_mtime_ns
    assert not (out / "runs" / second.key / "row.json").exists()

    done = subprocess.run([*argv[:-2], "--workers", "2"], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)  # fmt: skip
    assert done.returncode == 1, done.stderr  # both fail their criteria: the exit code says so
    assert "1 of 2 runs finished before: not run again" in done.stdout
    assert f"[2/2] {second.key}" in done.stdout and first.key not in done.stdout
    assert row.stat().st_mtime_ns == before
    rows = read_rows(out, campaign.runs)
    assert [r["key"] for r in rows] == [first.key, second.key]
    assert all(not r["passed"] and not r["error"] for r in rows), rows
    assert all((out / r["folder"] / "trace.log").is_file() for r in rows)
    assert len(pq.read_table(out / "results.parquet")) == 2
    again = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert "2 of 2 runs finished before" in again.stdout
    assert "[1/" not in again.stdout and "[2/" not in again.stdout  # nothing left to run


@pytest.mark.slow
def test_ray_and_the_local_pool_give_the_same_rows_and_traces(tmp_path: Path) -> None:
    """The same campaign on Ray (a local instance) and on the thread pool: the same rows but
    for the wall time, with the same trace digests (virtual time), and the traces the same
    frames but for the name of each run's own bus."""
    campaign = load(_campaign_file(tmp_path))
    on_ray = run_campaign(campaign, tmp_path / "ray", workers=2, executor="ray")
    local = run_campaign(campaign, tmp_path / "local", workers=1, executor="local")

    def comparable(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]

    assert comparable(on_ray) == comparable(local) and len(local) == 2
    assert all(len(r["trace_sha256"]) == 64 for r in local)
    assert local[0]["trace_sha256"] != local[1]["trace_sha256"]  # two runs, two traces
    for row in local:
        traces = [
            [line.split(" ", 2)[::2] for line in
             (tmp_path / where / row["folder"] / "trace.log").read_text().splitlines()]
            for where in ("ray", "local")
        ]  # fmt: skip
        assert traces[0] == traces[1]


def test_run_spec_arguments_for_a_plain_scenario() -> None:
    run = RunSpec("k", "catchup", {"seed": "3"}, None, "real", 12.5)
    assert run.cli_arguments() == [
        "catchup", "--clock", "real", "--exec", "process", "--seed", "3", "--duration", "12.5"
    ]  # fmt: skip
    assert run.labels() == {"seed": "3", "faults": "none"}


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_progress_bar_counts_runs_failures_and_the_ones_done_before(
    capsys: pytest.CaptureFixture[str],
) -> None:
    bar = _Terminal()
    rows = [{"key": "a1", "passed": True, "error": None, "failed_criteria": "", "wall_s": 2.0},
            {"key": "b2", "passed": False, "error": None, "failed_criteria": "no collision",
             "wall_s": 3.5}]  # fmt: skip
    with CampaignProgress(5, 2, bar_file=bar) as show:
        for done, row in enumerate(rows, start=1):
            show(Progress(done, 3, row, 30.0 * (3 - done)))
    lines = capsys.readouterr().out.splitlines()
    assert lines == ["  [3/5] a1 pass (2.0 s, about 1.0 min left)",
                     "  [4/5] b2 FAIL no collision (3.5 s, about 0.5 min left)"]  # fmt: skip
    drawn = bar.getvalue().split("\r")[-1]
    assert "4/5" in drawn and "failed=1" in drawn, drawn


@pytest.mark.slow
def test_a_ray_worker_that_dies_loses_only_its_own_run(tmp_path: Path) -> None:
    """Two runs as Ray tasks; the worker of the first is killed (SIGKILL) while its run is
    going. Its run has no row, and its `canloop run` does not go on alone; the other run
    finishes; a rerun runs only the lost one."""
    campaign = load(_campaign_file(tmp_path))
    first, second = campaign.runs
    out = tmp_path / "out"
    done: dict[str, Any] = {}
    runner = threading.Thread(
        target=lambda: done.update(rows=run_campaign(campaign, out, workers=2, executor="ray"))
    )
    runner.start()
    marker = f"runs/{first.key}/run"
    # The whole path: another test's campaign may run the same key at the same time (on
    # the other xdist worker), and its process is not the one to kill.
    ours = str(out.resolve() / marker)
    victim: psutil.Process | None = None
    deadline = time.monotonic() + 120
    while victim is None and time.monotonic() < deadline and runner.is_alive():
        for proc in psutil.process_iter(["cmdline"]):
            if any(ours in part for part in proc.info["cmdline"] or ()):
                victim = proc
                break
        time.sleep(0.05)  # polling for a process to appear: its presence decides
    assert victim is not None, "the first run's process never showed up"
    worker = victim.parent()
    assert worker is not None
    worker.kill()  # the Ray worker: its task dies mid-run
    victim.wait(5)  # and the run with it (SIGTERM from the kernel as its parent died)
    runner.join(300)
    assert not runner.is_alive()
    assert [r["key"] for r in done["rows"]] == [second.key]
    assert not (out / "runs" / first.key / "row.json").exists()
    assert not (out / marker / "summary.json").exists()  # it did not finish alone meanwhile
    again = run_campaign(campaign, out, workers=2, executor="local")
    assert [r["key"] for r in again] == [first.key, second.key]
    assert all(not r["error"] for r in again), again
