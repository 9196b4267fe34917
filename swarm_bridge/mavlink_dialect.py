"""pymavlink for the onboard agent, imported in one place with MAVLink 2 framing (docs/mavlink.md).

Every swarm_bridge module takes `mavutil` and `mavlink` (the dialect: its messages and its MAV_* enums) from here, so
no module can import pymavlink before MAVLINK20 is set (pymavlink picks the framing at import), and no MAVLink number
is written by hand where the dialect has its name."""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

mavlink = mavutil.mavlink


def result_name(result: int) -> str:
    """A MAV_RESULT as the dialect names it, without the prefix ("DENIED"); the number itself if it has no name."""
    entry = mavlink.enums["MAV_RESULT"].get(int(result))
    return entry.name.removeprefix("MAV_RESULT_") if entry is not None else str(result)
