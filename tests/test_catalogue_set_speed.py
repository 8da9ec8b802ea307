"""The driver's set-speed script (bench/catalogue/case.py ``[[driver]]``) and how the ego's
answer to each change is measured (bench/catalogue/set_speed.py)."""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

from bench.catalogue.case import CaseError, case_path, load_case
from bench.catalogue.set_speed import set_speed_steps, worst_overshoot, worst_reach_time
from bench.scenarios.catalogue import epc_args

CASE = """
[case]
name = "scripted"
description = "d"
source = "s"
duration = 30.0
[road]
[[road.segments]]
length = 1000.0
[ego]
speed = 20.0
set_speed = 20.0
[[driver]]
type = "SetSpeed"
trigger = { type = "SimulationTime", value = 10.0, delay = 1.0 }
set_speed = 15.0
[[driver]]
type = "SetSpeed"
trigger = { type = "SimulationTime", value = 5.0 }
set_speed = 25.0
acc = true
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "scripted.toml"
    path.write_text(textwrap.dedent(text))
    return path


def test_the_script_holds_from_each_actions_time_in_time_order(tmp_path: Path) -> None:
    case = load_case(_write(tmp_path, CASE))
    assert [a.set_speed for a in case.driver] == [25.0, 15.0]
    assert case.driver_at(None) == (20.0, True)  # before RUN: the ego's set speed
    assert case.driver_at(5.0) == (20.0, True)
    assert case.driver_at(5.05) == (25.0, True)
    assert case.driver_at(11.0) == (25.0, True)  # the delay counts
    assert case.driver_at(11.05) == (15.0, True)
    off = load_case(_write(tmp_path, CASE.replace("acc = true", "acc = false")))
    assert off.driver_at(6.0) == (25.0, False)


def test_a_scripted_case_gives_the_epc_the_speed_limit_to_cap(tmp_path: Path) -> None:
    assert epc_args(load_case(_write(tmp_path, CASE))) == ("--speed-limit", "36.1")
    plain = load_case(case_path("acc_steady_follow"))
    assert epc_args(plain) == ("--desired-speed", "30", "--speed-limit", "36.1")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (('type = "SetSpeed"', 'type = "Brake"'), r"driver\[0\]\.type: 'Brake': choose from"),
        (('type = "SimulationTime", value = 10.0', 'type = "TimeHeadway", value = 1.0'),
         r"driver\[0\]\.trigger: the driver acts on SimulationTime greaterThan only"),
        (("set_speed = 15.0", "set_speed = 80.0"), r"driver\[0\]\.set_speed: 80 is outside"),
        (("acc = true", 'acc = "yes"'), r"driver\[1\]\.acc: 'yes' is not true or false"),
        (("set_speed = 15.0", "set_speed = 15.0\nhorn = 1"), r"driver\[0\]\.horn: unknown key"),
    ],
)  # fmt: skip
def test_a_bad_script_names_the_key(tmp_path: Path, change: tuple[str, str], message: str) -> None:
    text = textwrap.dedent(CASE)
    assert change[0] in text
    with pytest.raises(CaseError, match=message):
        load_case(_write(tmp_path, text.replace(change[0], change[1], 1)))


def _response() -> tuple[np.ndarray, ...]:
    """Set speed 20 -> 30 at 5 s -> 20 at 30 s (10 Hz); the ego at 1 m/s² up to 30.8 m/s,
    then down at 0.5 m/s² to 20 m/s."""
    t_set = np.arange(0.0, 60.0, 0.1)
    target = np.where((t_set > 5.0) & (t_set <= 30.0), 30.0, 20.0)
    t = np.arange(0.0, 60.0, 0.01)
    v = np.clip(20.0 + np.clip(t - 5.0, 0.0, None), None, 30.8)
    v = np.where(t > 30.0, np.clip(30.8 - 0.5 * (t - 30.0), 20.0, None), v)
    return t_set, target, np.ones_like(t_set), t, v


def test_reach_time_and_overshoot_of_each_change() -> None:
    t_set, target, enabled, t, v = _response()
    up, down = set_speed_steps(t_set, target, enabled, t, v)
    assert (up.before, up.target, down.target) == (20.0, 30.0, 20.0)
    assert up.time == pytest.approx(5.1) and down.time == pytest.approx(30.1)
    assert up.reach_time == pytest.approx(9.4, abs=0.02)  # 29.5 m/s at 14.5 s
    assert up.overshoot == pytest.approx(0.8)
    assert down.reach_time == pytest.approx(20.5, abs=0.02)  # 20.5 m/s at 50.6 s
    assert down.overshoot == 0.0
    assert worst_reach_time([up, down]) == down.reach_time
    assert worst_overshoot([up, down]) == pytest.approx(0.8)


def test_a_set_speed_never_reached_or_never_changed() -> None:
    t_set, target, enabled, t, v = _response()
    (stuck_up, stuck_down) = set_speed_steps(t_set, target, enabled, t, np.full_like(t, 25.0))
    assert math.isinf(stuck_up.reach_time) and math.isinf(stuck_down.reach_time)
    assert stuck_down.overshoot == 0.0 and stuck_up.overshoot == 0.0
    assert set_speed_steps(t_set, np.full_like(t_set, 20.0), enabled, t, v) == []
    assert math.isnan(worst_reach_time([])) and math.isnan(worst_overshoot([]))
    # A change while the ACC is off is not the driver's set speed for the ego.
    assert set_speed_steps(t_set, target, np.zeros_like(t_set), t, v) == []
