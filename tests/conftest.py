"""Shared fixtures: an isolated embedded-bus runtime folder, unique bus names, and a check
that no test leaks an open bus (as python-can's suite does)."""

from __future__ import annotations

import os
import shutil
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from canloop.com.matrix import Matrix
from tests import kernel_can_rig

# pytester runs the canloop pytest plugin's own tests in an inner session.
pytest_plugins = ("pytester",)
# Other projects' files: python-can's back2back_test.py runs from tests/test_python_can_suite.py
# on our bus, not on its own (its base class would test python-can's virtual interface).
collect_ignore_glob = ["files/*"]

# Socket paths must stay under 108 bytes, so not pytest's long tmp_path.
_RUNTIME = tempfile.mkdtemp(prefix="cl-test-", dir="/tmp")
os.environ["CANLOOP_RUNTIME_DIR"] = _RUNTIME
# The SecOC key of the whole session (nodes, testers, subprocesses): created in a private
# temporary folder on first use, never the user's ~/.config/canloop/secoc.key.
_KEYS = tempfile.mkdtemp(prefix="cl-keys-", dir="/tmp")
os.environ["CANLOOP_KEY_FILE"] = str(Path(_KEYS) / "secoc.key")


@pytest.hookimpl(trylast=True)  # after -k / -m have deselected
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Route the ``socketcan`` tests (tests/kernel_can_rig.py), then group tests for
    pytest-xdist's ``--dist loadgroup`` (make test).

    - Every ``realtime`` test joins one group: they run one after another on one worker, so
      two machine-hungry real-time runs never compete for the cores, and they go first, as
      the longest group, so the other worker fills the rest of the time beside them.
    - Every other test is grouped by its module, so a module-scoped fixture (a whole
      scenario run) runs once, not once per worker.
    - The tests that run in a guest kernel join the real-time group too: the guest runs
      real-time scenarios, and it boots once for all of them.
    """
    kernel_can_rig.route(config, items)
    realtime = [item for item in items if _runs_in_real_time(item)]
    others = [item for item in items if not _runs_in_real_time(item)]
    for item in realtime:
        item.add_marker(pytest.mark.xdist_group("realtime"))
    for item in others:
        module = item.getparent(pytest.Module)
        item.add_marker(pytest.mark.xdist_group(module.name if module else "-"))
    items[:] = realtime + others


def _runs_in_real_time(item: pytest.Item) -> bool:
    return isinstance(item, kernel_can_rig.GuestTest) or bool(item.get_closest_marker("realtime"))


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    kernel_can_rig.record_report(report)  # only inside the guest


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    shutil.rmtree(_RUNTIME, ignore_errors=True)
    shutil.rmtree(_KEYS, ignore_errors=True)


@pytest.fixture
def bus_name() -> str:
    return f"t{uuid.uuid4().hex[:12]}"


@pytest.fixture(scope="session")
def matrix() -> Matrix:
    return Matrix.load()


@pytest.fixture(autouse=True)
def _realtime_only_where_judged(
    request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SCHED_FIFO (canloop.realtime) for the processes of ``realtime`` tests only.

    Those run one at a time; every other test's nodes and hubs run at normal priority
    (``CANLOOP_REALTIME=0``, inherited by their processes), so that a node under test on
    the other worker never competes at real-time priority with the run being judged."""
    if request.node.get_closest_marker("realtime") is None:
        monkeypatch.setenv("CANLOOP_REALTIME", "0")


@pytest.fixture(autouse=True)
def _no_leaked_buses() -> Iterator[None]:
    from canloop.embedded.interface import OPEN_BUSES

    before = set(OPEN_BUSES)
    yield
    leaked = [b for b in OPEN_BUSES if b not in before]
    for bus in leaked:
        bus.shutdown()
    assert not leaked, f"test left {len(leaked)} embedded bus(es) open: {leaked}"
