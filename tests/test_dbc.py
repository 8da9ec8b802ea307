"""The communication matrix: binding names, timing, E2E layout, enums, nominal bus load."""

from __future__ import annotations

from pathlib import Path

import pytest

from canloop import DEFAULT_DBC
from canloop.com.matrix import Matrix, MatrixError, frame_bits_worst_case, nominal_bus_load

# message -> (sender, receivers, cycle ms, signals) as the foundation issue binds them
BINDING = {
    "BENCH_Control": ("BENCH", {"MAB", "EPC", "PLANT", "ENV"}, 100, {"ScenarioState", "SimTime"}),
    "MAB_LongCmd": ("MAB", {"PLANT"}, 20, {"TractionForceReq", "BrakeForceReq", "Counter", "CRC"}),
    "MAB_SteerCmd": ("MAB", {"PLANT"}, 20, {"SteerAngleReq", "Counter", "CRC"}),
    "MAB_MpcStatus": (
        "MAB",
        {"BENCH"},
        100,
        {"SolveTime", "SolverStatus", "Iterations", "FallbackActive"},
    ),
    "PLANT_VehicleState": (
        "PLANT",
        {"MAB", "EPC", "ENV"},
        10,
        {"VehicleSpeed", "LongAccel", "WheelForce", "Counter", "CRC"},
    ),
    "PLANT_Pose": (
        "PLANT",
        {"ENV", "EPC"},
        10,
        {"Station", "LateralOffset", "Heading", "YawRate"},
    ),
    "EPC_CloudPlan": (
        "EPC",
        {"MAB"},
        100,
        {"PlanSpeed", "Behind", "PlanAge", "Valid", "State", "PlanId", "Counter", "CRC"},
    ),
    "PLANT_Energy": ("PLANT", {"BENCH"}, 100, {"TractionEnergy", "BrakeEnergy", "BatteryEnergy"}),
    "ENV_RadarObject": (
        "ENV",
        {"EPC"},
        50,
        {"ObjectIndex", "Range", "RangeRate", "Azimuth", "Valid"},
    ),
    "ENV_LaneDetection": (
        "ENV",
        {"MAB", "EPC"},
        50,
        {"LateralOffset", "HeadingError", "Curvature", "Quality"},
    ),
    "ENV_SPaT": (
        "ENV",
        {"EPC"},
        100,
        {
            "EventIndex",
            "IntersectionId",
            "DistanceToStopLine",
            "SignalState",
            "MinEndTime",
            "MaxEndTime",
            "LikelyTime",
        },
    ),
    "ENV_V2VForecast": ("ENV", {"EPC"}, 100, {"PointIndex"}),
    "ENV_DriverInput": ("ENV", {"EPC"}, 100, {"SetSpeed", "AccEnabled", "Counter", "CRC"}),
    "ENV_GroundTruth": (
        "ENV",
        {"BENCH"},
        100,
        {"TrueGap", "EgoStation", "RedLightViolation", "Collision"},
    ),
    "EPC_Lead": ("EPC", {"MAB"}, 50, {"Distance", "Speed", "Valid", "Source", "Counter", "CRC"}),
    "EPC_LeadForecast": ("EPC", {"MAB"}, 100, {"PointIndex"}),
    "EPC_TrafficLight": ("EPC", {"MAB"}, 100, {"Distance", "RedStart", "RedEnd", "Valid"}),
    "EPC_RoutePlan": ("EPC", {"MAB"}, 100, {"DesiredSpeed"}),
    **{
        f"{n}_Heartbeat": (n, {"BENCH"}, 100, {"NodeState", "Counter"})
        for n in ("MAB", "EPC", "PLANT", "ENV")
    },
}

UNITS = {
    ("PLANT_VehicleState", "VehicleSpeed"): "m/s",
    ("PLANT_VehicleState", "LongAccel"): "m/s^2",
    ("MAB_LongCmd", "TractionForceReq"): "N",
    ("PLANT_Energy", "BatteryEnergy"): "kJ",
    ("ENV_RadarObject", "Range"): "m",
    ("ENV_LaneDetection", "Curvature"): "1/m",
    ("MAB_MpcStatus", "SolveTime"): "ms",
    ("BENCH_Control", "SimTime"): "s",
}


def test_classic_can_500k_standard_ids(matrix: Matrix) -> None:
    assert matrix.bitrate == 500_000
    for spec in matrix.messages:
        assert not spec.is_extended_id and spec.frame_id < 0x800
        assert spec.length == 8 and not spec.message.is_fd


@pytest.mark.parametrize("name", sorted(BINDING))
def test_binding_message(matrix: Matrix, name: str) -> None:
    sender, receivers, cycle_ms, signals = BINDING[name]
    spec = matrix.get(name)
    assert spec.senders == (sender,)
    assert spec.receivers == receivers
    assert spec.cycle_time == pytest.approx(cycle_ms / 1000)
    assert spec.message.send_type == "Cyclic"
    assert signals <= {s.name for s in spec.message.signals}


def test_safety_messages_carry_counter_and_crc(matrix: Matrix) -> None:
    for name in (
        "MAB_LongCmd",
        "MAB_SteerCmd",
        "PLANT_VehicleState",
        "EPC_Lead",
        "EPC_CloudPlan",
        "ENV_DriverInput",
    ):
        spec = matrix.get(name)
        assert spec.e2e and spec.counter_modulo == 16, name
        assert spec.message.get_signal_by_name("CRC").length == 8


def test_force_sign_conventions(matrix: Matrix) -> None:
    assert matrix.get("MAB_LongCmd").ranges["TractionForceReq"][0] == 0
    assert matrix.get("MAB_LongCmd").ranges["BrakeForceReq"][1] == 0


def test_radar_has_at_least_four_objects_and_no_target_is_150m(matrix: Matrix) -> None:
    radar = matrix.get("ENV_RadarObject")
    assert radar.mux_signal == "ObjectIndex" and len(radar.mux_values) >= 4
    assert radar.start_values["Range"] == 150.0
    forecast = matrix.get("EPC_LeadForecast")
    assert forecast.mux_signal == "PointIndex" and len(forecast.mux_values) * 3 >= 20


@pytest.mark.parametrize(
    ("message", "signal", "choices"),
    [
        ("BENCH_Control", "ScenarioState", {"init", "run", "stop"}),
        ("ENV_SPaT", "SignalState", {"red", "yellow", "green", "dark"}),
        ("EPC_Lead", "Source", {"none", "radar", "v2v", "fused"}),
        ("EPC_CloudPlan", "State", {"off", "waiting", "tracking", "stale", "rejected", "done"}),
        ("MAB_Heartbeat", "NodeState", {"init", "running", "degraded", "stopping", "fault"}),
        ("MAB_MpcStatus", "SolverStatus", {"ok", "infeasible"}),
    ],
)
def test_enums_have_value_tables(
    matrix: Matrix, message: str, signal: str, choices: set[str]
) -> None:
    table = matrix.get(message).message.get_signal_by_name(signal).choices
    assert table is not None and choices <= {str(v) for v in table.values()}


@pytest.mark.parametrize(("message", "signal"), sorted(UNITS))
def test_si_units(matrix: Matrix, message: str, signal: str) -> None:
    assert matrix.get(message).message.get_signal_by_name(signal).unit == UNITS[(message, signal)]


def test_worst_case_frame_bits() -> None:
    # Davis et al. 2007: 8-byte standard frame 135 bits, extended 160 bits, empty std 55.
    assert frame_bits_worst_case(8) == 135
    assert frame_bits_worst_case(8, extended=True) == 160
    assert frame_bits_worst_case(0) == 55


def test_nominal_bus_load_below_40_percent(matrix: Matrix) -> None:
    rows, total = nominal_bus_load(matrix)
    assert {r.name for r in rows} == {s.name for s in matrix.messages}
    radar = next(r for r in rows if r.name == "ENV_RadarObject")
    assert radar.frames_per_s == pytest.approx(len(matrix.get("ENV_RadarObject").mux_values) / 0.05)
    print(f"nominal bus load {total:.2f} % at 500 kbit/s")
    assert 5.0 < total < 40.0


def test_malformed_dbc_is_a_clear_error(tmp_path) -> None:  # type: ignore[no-untyped-def]
    bad = tmp_path / "bad.dbc"
    bad.write_text('VERSION ""\nBO_ 1 M: 8 X\n SG_ S : 0|99@1+ (1,0) [0|1] "" Y\n')
    with pytest.raises(MatrixError, match=r"bad\.dbc"):
        Matrix.load(bad)
    with pytest.raises(MatrixError, match="no such DBC"):
        Matrix.load(tmp_path / "missing.dbc")


def test_crc_must_be_a_whole_byte(tmp_path) -> None:  # type: ignore[no-untyped-def]
    dbc = tmp_path / "crc.dbc"
    dbc.write_text(
        'VERSION ""\nBU_: A B\nBO_ 16 M: 8 A\n'
        ' SG_ Counter : 0|4@1+ (1,0) [0|15] "" B\n'
        ' SG_ CRC : 4|8@1+ (1,0) [0|255] "" B\n'
    )
    with pytest.raises(MatrixError, match="whole byte"):
        Matrix.load(dbc)


def test_diagnostic_messages_stay_out_of_com(tmp_path: Path) -> None:
    """A DiagRequest/DiagResponse message is listed apart and checked: no signals, 8 bytes,
    11-bit, one sender, an ID of its own."""
    matrix = Matrix.load()
    names = {d.name for d in matrix.diagnostic}
    assert len(names) == 7 and not names & {s.name for s in matrix.messages}
    text = DEFAULT_DBC.read_text()
    cases = {
        "has signals": text.replace(
            "BO_ 2016 BENCH_DiagReqMAB: 8 BENCH\n",
            'BO_ 2016 BENCH_DiagReqMAB: 8 BENCH\n SG_ Payload : 0|8@1+ (1,0) [0|255] "" MAB\n',
        ),
        "must be an 8-byte frame": text.replace(
            "BO_ 2016 BENCH_DiagReqMAB: 8 BENCH", "BO_ 2016 BENCH_DiagReqMAB: 4 BENCH"
        ),
        "marked both DiagRequest and DiagResponse": text.replace(
            'BA_ "DiagResponse" BO_ 2024 1;',
            'BA_ "DiagResponse" BO_ 2024 1;\nBA_ "DiagRequest" BO_ 2024 1;',
        ),
    }
    for expected, broken in cases.items():
        path = tmp_path / "broken.dbc"
        path.write_text(broken)
        with pytest.raises(MatrixError, match=expected) as info:
            Matrix.load(path)
        assert "\n" not in str(info.value)
