"""swarm_bridge takes its MAVLink numbers from pymavlink's dialect (swarm_bridge.mavlink_dialect), imported once with
MAVLink 2 framing whichever module loads first; the values the agent relies on are the ones docs/mavlink.md gives."""

from __future__ import annotations

import subprocess
import sys

import pytest

from swarm_bridge.link import AUTOPILOT_COMPONENT, ONBOARD_COMPONENT
from swarm_bridge.mavlink_dialect import mavlink, result_name
from swarm_bridge.modes import family_for
from swarm_bridge.telemetry import ARMABLE_SENSORS


def test_the_numbers_are_the_dialects_and_the_documented_ones():
    assert (AUTOPILOT_COMPONENT, ONBOARD_COMPONENT) == (1, 191)
    assert ARMABLE_SENSORS == 0x10000000 | 0x20
    assert family_for(12).name == "px4" and family_for(3).name == "ardupilot"
    with pytest.raises(ValueError, match="neither PX4 \\(12\\) nor ArduPilot \\(3\\)"):
        family_for(mavlink.MAV_AUTOPILOT_GENERIC)
    assert family_for(12).do_set_mode_params("OFFBOARD")[0] == 1.0  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert [result_name(r) for r in (0, 1, 2, 3, 4, 5)] == [
        "ACCEPTED", "TEMPORARILY_REJECTED", "DENIED", "UNSUPPORTED", "FAILED", "IN_PROGRESS"]
    assert result_name(250) == "250"  # a result the dialect does not name: its number


@pytest.mark.parametrize("first", ["swarm_bridge.modes", "swarm_bridge.telemetry", "swarm_bridge.boot",
                                   "swarm_bridge.transport", "swarm_bridge.link"])
def test_mavlink2_framing_whichever_module_loads_pymavlink_first(first):
    code = f"import {first}; from pymavlink import mavutil; print(mavutil.mavlink.WIRE_PROTOCOL_VERSION)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env={"PATH": ""})
    assert out.returncode == 0 and out.stdout.strip() == "2.0", out.stderr
