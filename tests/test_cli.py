"""The ``canloop`` command line, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bench.cli.commands import COMMANDS
from bench.cli.main import command_of, main
from tests.nodes import run_cli


def test_dbc_table_and_json() -> None:
    out = run_cli("dbc")
    assert out.returncode == 0, out.stderr
    assert "MAB_LongCmd" in out.stdout and "counter+crc" in out.stdout
    assert "nominal bus load" in out.stdout
    data = json.loads(run_cli("dbc", "--json").stdout)
    assert data["bitrate"] == 500_000 and data["load_percent"] < 40


def test_missing_dbc_is_one_clear_line(tmp_path: Path) -> None:
    out = run_cli("dbc", "--dbc", str(tmp_path / "nope.dbc"))
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "no such DBC file" in out.stderr


def test_restbus_runs_nodes_and_reports_rates_in_a_new_folder(
    tmp_path: Path, bus_name: str
) -> None:
    runs = []
    for _ in range(2):
        out = run_cli(
            "restbus", "--duration", "2", "--out", str(tmp_path), "--bus", f"canloop:{bus_name}"
        )
        assert out.returncode == 0, out.stdout + out.stderr
        assert "PLANT_VehicleState" in out.stdout and "exit code 0" in out.stdout
        runs.append(
            next(line.split()[-1] for line in out.stdout.splitlines() if line.startswith("trace:"))
        )
    assert runs[0] != runs[1]  # a new run never writes into an old run's folder
    for trace in runs:
        assert Path(trace).stat().st_size > 10_000
        summary = json.loads((Path(trace).parent / "summary.json").read_text())
        assert summary["frames_recorded"] > 1000


def test_bad_bus_spec_is_reported_not_raised(tmp_path: Path) -> None:
    out = run_cli("restbus", "--duration", "1", "--out", str(tmp_path), "--bus", "nosuch:0")
    assert out.returncode == 2
    assert "unknown interface 'nosuch'" in out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_of_the_table_is_its_module_s_and_has_its_options(
    name: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as ended:
        main([name, "--help"])
    assert ended.value.code == 0
    usage = capsys.readouterr().out
    assert usage.startswith(f"usage: canloop {name}") and "options:" in usage
    assert len(usage.splitlines()) > 3, usage  # the module's own options, not the listing's stub


def test_demo_is_run_with_the_catchup_as_make_demo_calls_it(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``make demo`` is ``canloop demo``, a second command of run.py's."""
    with pytest.raises(SystemExit) as ended:
        main(["demo", "--help"])
    assert ended.value.code == 0 and capsys.readouterr().out.startswith("usage: canloop demo")
    from bench.cli.run import DEMO_SCENARIO

    assert COMMANDS["demo"][1].endswith(f"canloop run {DEMO_SCENARIO}")


def test_the_command_is_found_past_the_top_level_options() -> None:
    assert command_of(["--log-level", "INFO", "stats", "x.log"]) == "stats"
    assert command_of(["--log-level=INFO", "run", "catchup"]) == "run"
    assert command_of(["--help"]) is None and command_of([]) is None
    assert command_of(["nosuch", "run"]) is None  # argparse names the bad one


def test_a_command_imports_its_own_module_only() -> None:
    """``canloop stats`` does not pay for the planner's aiohttp or the campaigns' Ray."""
    probe = (
        "import sys; from bench.cli.main import main\n"
        "try:\n    main(['stats', '--help'])\nexcept SystemExit:\n    pass\n"
        "print(sorted(m for m in sys.modules if m.startswith('bench.cli.')))\n"
        "print('aiohttp' in sys.modules, 'ray' in sys.modules)"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                            check=True, timeout=60)  # fmt: skip
    modules, heavy = result.stdout.strip().splitlines()[-2:]
    assert modules == "['bench.cli.commands', 'bench.cli.main', 'bench.cli.stats']"
    assert heavy == "False False"
