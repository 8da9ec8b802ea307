"""Run a campaign's runs, each ``canloop run`` as its own process, into a campaign folder.

    <out>/runs/<key>/          one run's folder (trace, summary.json, logs, report.png)
    <out>/runs/<key>/row.json  its results row: written last, atomically, so it marks the run
                               finished; a rerun skips every key that has one
    <out>/results.csv, results.parquet, campaign.md   rebuilt from the rows after each pass

Each run is a ``canloop run`` subprocess with its own embedded bus, so a run that crashes or
hangs (killed after ``timeout``) loses only itself, and the runs are the same processes the
user runs by hand. Workers are threads that wait on those subprocesses. A passing run keeps
its summary and report; its trace and logs go unless ``keep="all"`` (a failing run keeps
everything). Ctrl-C stops the runs in flight (they get the signal too, in the same process
group), writes the tables from the rows that exist, and leaves no half-written row.

The runs go to Ray by default (each run a task; ``ray.init()`` starts a local instance of
``workers`` CPUs, ``address`` joins an existing cluster, which is how a campaign grows past
one machine), or to a pool of threads here (``executor="local"``), the baseline Ray is
measured against. Either way a run is the same ``canloop run`` process, so both give the
same rows and the same traces.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import struct
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Generator, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.campaign.spec import Campaign, RunSpec
from bench.campaign.tables import write_tables
from bench.trace.reading import read_trace
from canloop.busspec import BusSpec
from canloop.lifeline import child_environment

KEEP = ("failing", "all")
EXECUTORS = ("ray", "local")
RUN_TIMEOUT_S = 1800.0
BULKY = ("trace.log", "trace.asc", "trace.blf", "trace.mcap", "logs")


@dataclass(frozen=True)
class Progress:
    done: int
    total: int
    row: dict[str, Any]
    eta_s: float | None


def finished_keys(out: Path) -> set[str]:
    """Keys whose run has its row (a run without one did not finish and runs again)."""
    return {p.parent.name for p in (out / "runs").glob("*/row.json")}


def finished_count(out: Path, campaign: Campaign) -> int:
    """How many of ``campaign``'s runs finished in ``out`` before (a rerun skips them)."""
    return len(finished_keys(out) & {r.key for r in campaign.runs}) if out.is_dir() else 0


def check_bus(bus: BusSpec | None, *, executor: str, workers: int) -> None:
    """Parallel runs, and Ray's, need the embedded bus (each run gets a fresh one): any
    other (vcan, a real interface) is this machine's one bus, for one run at a time here."""
    if bus is None or bus.is_embedded:
        return
    if executor != "local":
        raise ValueError(f"--executor {executor}: runs on {bus} go here, one at a time")
    if workers != 1:
        raise ValueError(f"{workers} runs at a time: parallel runs need the embedded bus, "
                         f"not {bus}")  # fmt: skip


def run_campaign(
    campaign: Campaign,
    out: Path,
    *,
    workers: int = 2,
    keep: str = "failing",
    timeout: float = RUN_TIMEOUT_S,
    executor: str = "ray",
    address: str | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    bus: BusSpec | None = None,
) -> list[dict[str, Any]]:
    """Run every run of ``campaign`` not yet finished in ``out``; every row, in matrix order.

    ``executor``: "ray", each run a Ray task (a local Ray instance of ``workers`` CPUs, or
    the cluster at ``address``), or "local", a pool of ``workers`` threads here.
    ``bus``: an embedded bus gives each run its own bus named after it (the default); any
    other (vcan, a real interface) is this machine's one bus, for one run at a time here."""
    if keep not in KEEP:
        raise ValueError(f"keep must be one of {KEEP}, not {keep!r}")
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS}, not {executor!r}")
    check_bus(bus, executor=executor, workers=workers)
    out = out.resolve()  # a Ray worker's working folder is not necessarily ours
    (out / "runs").mkdir(parents=True, exist_ok=True)
    (out / "campaign.json").write_text(json.dumps(_manifest(campaign), indent=1))
    done = finished_keys(out)
    todo = [r for r in campaign.runs if r.key not in done]
    started = time.monotonic()
    if executor == "local":
        results = _in_threads(todo, out, keep, timeout, workers=workers, bus=bus)
    else:
        results = _on_ray(todo, out, keep, timeout, workers=workers, address=address, bus=bus)
    try:
        for finished, row in enumerate(results, start=1):
            if on_progress is not None:
                eta = (time.monotonic() - started) / finished * (len(todo) - finished)
                on_progress(Progress(finished, len(todo), row, eta))
    finally:
        results.close()  # stops what is still queued (Ctrl-C, an error)
        rows = read_rows(out, campaign.runs)
        write_tables(rows, out, campaign)
    return rows


def _in_threads(
    todo: list[RunSpec], out: Path, keep: str, timeout: float, *, workers: int, bus: BusSpec | None
) -> Generator[dict[str, Any]]:
    """Rows as the runs finish, from a pool of threads each waiting on its run's process."""
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        pending: set[Future[dict[str, Any]]] = {
            pool.submit(run_one, run, out, keep=keep, timeout=timeout, bus=bus) for run in todo
        }
        try:
            while pending:
                complete, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in complete:
                    yield future.result()
        finally:
            for future in pending:
                future.cancel()


def _on_ray(
    todo: list[RunSpec],
    out: Path,
    keep: str,
    timeout: float,
    *,
    workers: int,
    address: str | None,
    bus: BusSpec | None,
) -> Generator[dict[str, Any]]:
    """Rows as the runs finish, each run a Ray task (one CPU each). A task whose worker dies
    loses only its run: it leaves no row, is reported, and runs again on a rerun."""
    import ray  # noqa: PLC0415  # 0.5 s to import, 4 s to start: only when asked for
    from ray.exceptions import RayError  # noqa: PLC0415

    pending: list[Any] = []
    if not todo:
        return  # nothing to run: no Ray instance to start
    if address is None:
        ray.init(num_cpus=max(1, workers), include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)
    try:
        decorate: Any = ray.remote(num_cpus=1, max_retries=0)  # its stubs want no arguments
        task = decorate(run_one)
        runs = {task.remote(run, out, keep=keep, timeout=timeout, bus=bus): run for run in todo}
        pending = list(runs)
        while pending:
            complete, pending = ray.wait(pending, num_returns=1)
            for ref in complete:
                try:
                    yield ray.get(ref)
                except RayError as exc:
                    run = runs[ref]
                    reason = str(exc).splitlines()[0]
                    yield {"key": run.key, "passed": False, "error": f"lost: {reason}",
                           "failed_criteria": "", "wall_s": 0.0}  # fmt: skip
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        ray.shutdown()


def run_one(
    run: RunSpec, out: Path, *, keep: str, timeout: float, bus: BusSpec | None = None
) -> dict[str, Any]:
    """One run into ``out/runs/<key>``; its row (also written there, last)."""
    folder = out / "runs" / run.key
    if folder.exists():
        shutil.rmtree(folder)  # an unfinished earlier try: it starts again from nothing
    run_dir = folder / "run"
    folder.mkdir(parents=True)
    argv = [sys.executable, "-m", "bench.cli", "run", *run.cli_arguments(), "--out",
            str(run_dir), "--bus", run_bus(bus)]  # fmt: skip
    started = time.monotonic()
    with (folder / "output.txt").open("wb") as output:
        try:
            # child_environment: the run dies with this worker (a Ray worker that dies must
            # not leave its run going on alone, holding a core and writing its folder).
            proc = subprocess.run(
                argv,
                check=False,
                stdout=output,
                stderr=subprocess.STDOUT,
                timeout=timeout,
                env=child_environment(),
            )
            returncode: int | None = proc.returncode
            error = None if returncode in (0, 1) else f"canloop run exited with {returncode}"
        except subprocess.TimeoutExpired:
            returncode, error = None, f"killed after {timeout:.0f} s"
    row = make_row(run, run_dir / "summary.json", time.monotonic() - started, returncode, error)
    trace = run_dir / "trace.log"
    row["trace_sha256"] = trace_digest(trace) if trace.is_file() else ""
    if row["passed"] and keep == "failing":
        prune(run_dir)
    _write_atomically(folder / "row.json", json.dumps(row, indent=1))
    return row


def run_bus(bus: BusSpec | None) -> str:
    """The bus of one run: a fresh embedded bus (its name prefixed with the given one's), so
    that runs side by side never share one; any other bus as it is."""
    if bus is not None and not bus.is_embedded:
        return str(bus)
    if bus is None:
        bus = BusSpec("canloop", "cmp")
    return str(BusSpec("canloop", f"{bus.channel}{uuid.uuid4().hex[:10]}", bus.options))


def trace_digest(path: Path) -> str:
    """sha256 of a trace's frames (time, identifier, flags, data), not of its file: the file
    names the run's own bus, a fresh one for every run."""
    digest = hashlib.sha256()
    for msg in read_trace(path):
        flags = (msg.is_extended_id, msg.is_fd, msg.is_remote_frame, msg.is_error_frame)
        digest.update(struct.pack("<dI4?B", msg.timestamp, msg.arbitration_id, *flags, msg.dlc))
        digest.update(bytes(msg.data))
    return digest.hexdigest()


def prune(run_dir: Path) -> None:
    """What a passing run need not keep: its trace and its nodes' logs (the summary, with
    every metric and criterion, and the report stay)."""
    for name in BULKY:
        target = run_dir / name
        if target.is_dir():
            shutil.rmtree(target)
        elif target.exists():
            target.unlink()


def make_row(
    run: RunSpec, summary_path: Path, wall_s: float, returncode: int | None, error: str | None
) -> dict[str, Any]:
    """The results row of one run: key, coordinates, pass/fail, each criterion, metrics."""
    row: dict[str, Any] = {"key": run.key, "scenario": run.scenario, **run.labels()}
    summary: dict[str, Any] = {}
    if summary_path.is_file():
        summary = json.loads(summary_path.read_text())
    criteria = summary.get("criteria", {})
    if not criteria and error is None:
        error = summary.get("aborted") or "the run was not judged (see output.txt)"
    row["passed"] = bool(criteria) and error is None and all(c["passed"] for c in criteria.values())
    row["failed_criteria"] = ";".join(n for n, c in criteria.items() if not c["passed"])
    for name, verdict in criteria.items():
        row[f"criterion:{name}"] = bool(verdict["passed"])
        row[f"measured:{name}"] = _number(verdict.get("measured"))
    for name, value in summary.get("metrics", {}).items():
        if isinstance(value, int | float) and not isinstance(value, bool):
            row[f"metric:{name}"] = float(value)
    row["wall_s"] = round(wall_s, 3)
    row["returncode"] = returncode
    row["error"] = error or ""
    row["folder"] = f"runs/{run.key}/run"
    return row


def read_rows(out: Path, runs: Iterable[RunSpec]) -> list[dict[str, Any]]:
    """The rows of the finished runs, in the campaign's order."""
    rows = []
    for run in runs:
        path = out / "runs" / run.key / "row.json"
        if path.is_file():
            rows.append(json.loads(path.read_text()))
    return rows


def _manifest(campaign: Campaign) -> dict[str, Any]:
    return {
        "file": str(campaign.path),
        "scenario": campaign.scenario,
        "clock": campaign.clock,
        "runs": [{"key": r.key, **r.labels()} for r in campaign.runs],
    }


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def _write_atomically(path: Path, text: str) -> None:
    partial = path.with_suffix(".partial")
    partial.write_text(text)
    partial.replace(path)
