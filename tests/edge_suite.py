"""The edge-only test suite: the tests that exercise `edge_agent` (and what it shares) with
nothing but `pip install '.[edge,dev]'`, no torch and no ground/sim extras.

CI runs them in a Python 3.13 venv (Raspberry Pi OS trixie's Python; bookworm's 3.11 is the
main venv): `python -m tests.edge_suite` prints the pytest arguments, one per line. Kept in
one place so that `.ci/run` and `tests/architecture` read the same list; the architecture
test fails when a file under tests/onboard is in neither list.
"""

from __future__ import annotations

EDGE_TESTS: tuple[str, ...] = (
    "tests/architecture/test_boundaries.py",
    "tests/contracts",
    "tests/onboard/test_agent_config.py",
    "tests/onboard/test_agent_mavsdk.py",
    "tests/onboard/test_bench_edge.py",
    "tests/onboard/test_camera_config.py",
    "tests/onboard/test_picamera2_source.py",
    "tests/onboard/test_env_sensors.py",
    "tests/onboard/test_failsafe.py",
    "tests/onboard/test_radio_fallback.py",
    "tests/onboard/test_single_vehicle.py",
    "tests/onboard/test_vehicle_conformance.py",
    "tests/onboard/test_agent_stop.py",
    "tests/onboard/test_flight_guard.py",
    "tests/onboard/test_memory_deny_write_execute.py",
    "tests/onboard/test_preflight.py",
    "tests/onboard/test_sd_notify.py",
    "tests/onboard/test_sensors_config.py",
    "tests/onboard/test_systemd_unit.py",
    "tests/onboard/test_world_sensor.py",
    "tests/security/test_radio_signing.py",
    "tests/security/test_zenoh_acl.py",
    "tests/security/test_zenoh_cli_config.py",
    "tests/integration/test_cli_errors.py::test_agent_flag_and_endpoint_errors",
    "tests/integration/test_cli_errors.py::test_agent_config_errors_are_one_line_naming_the_key",
)
"""pytest arguments (paths or node ids) of the edge-only suite."""

NEEDS_GROUND: dict[str, str] = {
    "tests/onboard/test_fire_detector.py": "trains and exports the detector with torch",
    "tests/onboard/test_runtime.py": "exports its policies from torch actors (ground_station.phase2.export)",
}
"""Onboard test files left out of the edge suite, and why."""


if __name__ == "__main__":
    print("\n".join(EDGE_TESTS))
