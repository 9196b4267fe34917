"""The one place the emulator picks its MAVLink dialect: MAVLink 2 framing, ardupilotmega (a superset of common).

Every emulator module imports `mavlink` from here, so MAVLINK20 is set before pymavlink loads."""

from __future__ import annotations

import os

# pymavlink chooses MAVLink 1 or 2 framing from this variable at import time (docs/mavlink.md).
os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

AUTOPILOT_COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1
RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
RESULT_TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
RESULT_DENIED = mavlink.MAV_RESULT_DENIED
RESULT_UNSUPPORTED = mavlink.MAV_RESULT_UNSUPPORTED
RESULT_FAILED = mavlink.MAV_RESULT_FAILED

__all__ = ["mavlink", "AUTOPILOT_COMPONENT", "RESULT_ACCEPTED", "RESULT_TEMPORARILY_REJECTED", "RESULT_DENIED",
           "RESULT_UNSUPPORTED", "RESULT_FAILED"]
