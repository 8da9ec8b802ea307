"""The cloud side of a bench run: the planner service and the link in front of it, as two
processes of their own (the cloud is another machine; the link, the network between).

:func:`cloud_services` starts both for a run, waits until each listens (its ready file
names its URL), hands the EPC the link's URL and the plan key, and stops both at the end.
The key is made for the run (32 random bytes, ``cloud/plan.key``, mode 0600): it is the
secret the planner signs with and the EPC checks with, and it protects nothing after the
run. The link (``cloud/link.json``, its spec and any fault plan's link faults) logs every
exchange to ``cloud/exchanges.jsonl``; the services' own output is ``cloud/planner.log``
and ``cloud/link.log``.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from bench.cloud_link.model import LinkConfig
from canloop.lifeline import child_environment, end_process

READY_TIMEOUT = 30.0  # s for a service to listen (imports of numpy and aiohttp: ~1 s)
STOP_GRACE_S = 5.0  # s from SIGTERM to SIGKILL
EXCHANGES = "exchanges.jsonl"


class CloudServiceError(RuntimeError):
    """A cloud service that did not come up; the message has its output."""


@dataclass(frozen=True)
class CloudEndpoints:
    url: str  # where the EPC sends its requests (the link)
    key_file: Path
    folder: Path


def _start(argv: list[str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as out:
        return subprocess.Popen(
            argv, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env=child_environment(),
        )  # fmt: skip


def _wait_ready(process: subprocess.Popen[bytes], ready: Path, log: Path, name: str) -> str:
    deadline = time.monotonic() + READY_TIMEOUT
    while time.monotonic() < deadline:
        if ready.exists():
            return ready.read_text().strip()
        if process.poll() is not None:
            raise CloudServiceError(
                f"{name} exited with code {process.returncode} before listening:\n"
                + log.read_text(errors="replace")[-2000:]
            )
        time.sleep(0.02)
    raise CloudServiceError(f"{name} did not listen within {READY_TIMEOUT:.0f} s (see {log})")


@contextlib.contextmanager
def cloud_services(run_dir: Path, *, link: LinkConfig, virtual: bool) -> Iterator[CloudEndpoints]:
    folder = run_dir / "cloud"
    folder.mkdir(parents=True, exist_ok=True)
    key_file = folder / "plan.key"
    fd = os.open(key_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as out:
        out.write(secrets.token_hex(32) + "\n")
    processes: list[subprocess.Popen[bytes]] = []
    try:
        planner_log, planner_ready = folder / "planner.log", folder / "planner.url"
        processes.append(
            _start(
                [sys.executable, "-m", "bench.cli", "planner", "serve", "--port", "0",
                 "--key-file", str(key_file), "--ready-file", str(planner_ready)],
                planner_log,
            )
        )  # fmt: skip
        planner = _wait_ready(processes[-1], planner_ready, planner_log, "the cloud planner")
        link_log, link_ready = folder / "link.log", folder / "link.url"
        config = folder / "link.json"
        config.write_text(link.to_json())
        argv = [sys.executable, "-m", "bench.cloud_link", "--upstream", planner,
                "--config", str(config), "--clock", "virtual" if virtual else "real",
                "--ready-file", str(link_ready), "--log", str(folder / EXCHANGES)]  # fmt: skip
        processes.append(_start(argv, link_log))
        url = _wait_ready(processes[-1], link_ready, link_log, "the cloud link")
        yield CloudEndpoints(url, key_file, folder)
    finally:
        for process in reversed(processes):
            end_process(process, STOP_GRACE_S)
