"""The MAVLink mission protocol, one store per vehicle: mission, fence and rally items uploaded, downloaded and
cleared as PX4 and ArduPilot do it, every transfer ending in a MISSION_ACK (never silence).

Upload: MISSION_COUNT -> MISSION_REQUEST_INT(0) -> MISSION_ITEM_INT(0) -> ... -> MISSION_ACK(ACCEPTED); a request
that goes unanswered is sent again (REQUEST_RETRY_S, wall time) and the upload is cancelled, with an ACK, after
MAX_RETRIES. Download: MISSION_REQUEST_LIST -> MISSION_COUNT -> MISSION_REQUEST(_INT) -> MISSION_ITEM(_INT).
Items are stored as uploaded; the emulator does not fly missions (AUTO / MISSION modes answer UNSUPPORTED), and a
fence is stored, not enforced: the episode's own geofence is the one that ends an episode."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from sim.emulator.mavlink import mavlink

if TYPE_CHECKING:
    from sim.emulator.transport import Link

MISSION, FENCE, RALLY, ALL = (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_FENCE,
                              mavlink.MAV_MISSION_TYPE_RALLY, mavlink.MAV_MISSION_TYPE_ALL)
MAX_ITEMS = {MISSION: 500, FENCE: 100, RALLY: 20}
FENCE_COMMANDS = {mavlink.MAV_CMD_NAV_FENCE_RETURN_POINT, mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                  mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION, mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION,
                  mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION}
RALLY_COMMANDS = {mavlink.MAV_CMD_NAV_RALLY_POINT}
GLOBAL_FRAMES = {mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_INT,
                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                 mavlink.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT}
REQUEST_RETRY_S = 0.5
MAX_RETRIES = 5
ACCEPTED = mavlink.MAV_MISSION_ACCEPTED


@dataclass(frozen=True)
class Item:
    """One stored item, in MISSION_ITEM_INT's fields (x, y in degE7 for global frames, metres x 1e4 otherwise)."""

    frame: int
    command: int
    current: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float


@dataclass
class Upload:
    """A transfer from a GCS in progress."""

    mission_type: int
    count: int
    partner: tuple[int, int]  # (system, component) of the uploader
    link: object
    items: list[Item] = field(default_factory=list)
    deadline: float = 0.0
    retries: int = 0


def _scale(frame: int) -> float:
    return 1e7 if frame in GLOBAL_FRAMES else 1e4


class MissionStore:
    """One vehicle's mission, fence and rally, and the upload it is receiving (at most one, as PX4)."""

    def __init__(self) -> None:
        self.items: dict[int, list[Item]] = {MISSION: [], FENCE: [], RALLY: []}
        self.upload: Upload | None = None
        self.current = 0

    # ---- replies ---------------------------------------------------------------------------------------------
    @staticmethod
    def _ack(link, partner: tuple[int, int], mission_type: int, result: int) -> None:
        link.send(link.mav.mission_ack_encode(partner[0], partner[1], result, mission_type))

    def _request(self, now_wall: float) -> None:
        up = self.upload
        seq = len(up.items)
        up.link.send(up.link.mav.mission_request_int_encode(up.partner[0], up.partner[1], seq, up.mission_type))
        up.deadline = now_wall + REQUEST_RETRY_S

    # ---- upload ----------------------------------------------------------------------------------------------
    def on_count(self, link: Link, msg: mavlink.MAVLink_mission_count_message, partner: tuple[int, int], now_wall: float) -> None:
        mtype, count = int(getattr(msg, "mission_type", MISSION)), int(msg.count)
        if mtype not in self.items:
            self._ack(link, partner, mtype, mavlink.MAV_MISSION_UNSUPPORTED)
            return
        if count > MAX_ITEMS[mtype]:
            self._ack(link, partner, mtype, mavlink.MAV_MISSION_NO_SPACE)
            return
        if count == 0:
            self.items[mtype] = []
            self.upload = None
            self._ack(link, partner, mtype, ACCEPTED)
            return
        self.upload = Upload(mtype, count, partner, link)  # a new COUNT restarts any upload in progress
        self._request(now_wall)

    def on_item(self, link: Link, msg: mavlink.MAVLink_mission_item_message | mavlink.MAVLink_mission_item_int_message,
                partner: tuple[int, int], now_wall: float, is_int: bool) -> None:
        mtype = int(getattr(msg, "mission_type", MISSION))
        up = self.upload
        if up is None or up.mission_type != mtype or up.partner != partner:
            # not part of an upload: ArduPilot's "guided" waypoint (current = 2) and strays alike get a clear no
            self._ack(link, partner, mtype, mavlink.MAV_MISSION_UNSUPPORTED if int(msg.current) == 2
                      else mavlink.MAV_MISSION_DENIED)
            return
        seq = int(msg.seq)
        if seq != len(up.items):  # a duplicate or one ahead: ask again for the one expected
            self._request(now_wall)
            return
        item = self._item(msg, is_int)
        error = self._check(mtype, item)
        if error is not None:
            self.upload = None
            self._ack(link, partner, mtype, error)
            return
        up.items.append(item)
        up.retries = 0
        if len(up.items) < up.count:
            self._request(now_wall)
            return
        self.items[mtype] = up.items
        if mtype == MISSION:
            self.current = 0
        self.upload = None
        self._ack(link, partner, mtype, ACCEPTED)

    @staticmethod
    def _item(msg, is_int: bool) -> Item:
        frame = int(msg.frame)
        if is_int:
            x, y = int(msg.x), int(msg.y)
        else:
            s = _scale(frame)
            x = int(round(msg.x * s)) if math.isfinite(msg.x) and abs(msg.x * s) < 2**31 else 2**31
            y = int(round(msg.y * s)) if math.isfinite(msg.y) and abs(msg.y * s) < 2**31 else 2**31
        return Item(frame, int(msg.command), int(msg.current), int(msg.autocontinue),
                    (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4)), x, y, float(msg.z))

    @staticmethod
    def _check(mtype: int, item: Item) -> int | None:
        """The MAV_MISSION_RESULT that refuses an item, or None."""
        if item.frame not in mavlink.enums["MAV_FRAME"]:
            return mavlink.MAV_MISSION_UNSUPPORTED_FRAME
        if mtype == FENCE and item.command not in FENCE_COMMANDS:
            return mavlink.MAV_MISSION_UNSUPPORTED
        if mtype == RALLY and item.command not in RALLY_COMMANDS:
            return mavlink.MAV_MISSION_UNSUPPORTED
        if item.frame in GLOBAL_FRAMES:
            if not -900_000_000 <= item.x <= 900_000_000:
                return mavlink.MAV_MISSION_INVALID_PARAM5_X
            if not -1_800_000_000 <= item.y <= 1_800_000_000:
                return mavlink.MAV_MISSION_INVALID_PARAM6_Y
        elif abs(item.x) >= 2**31 - 1 or abs(item.y) >= 2**31 - 1:
            return mavlink.MAV_MISSION_INVALID_PARAM5_X
        if not (math.isfinite(item.z) or math.isnan(item.z)):
            return mavlink.MAV_MISSION_INVALID_PARAM7
        return None

    def service(self, now_wall: float) -> None:
        """Re-request an unanswered item; give up, with an ACK, after MAX_RETRIES."""
        up = self.upload
        if up is None or now_wall < up.deadline:
            return
        up.retries += 1
        if up.retries > MAX_RETRIES:
            self.upload = None
            self._ack(up.link, up.partner, up.mission_type, mavlink.MAV_MISSION_OPERATION_CANCELLED)
            return
        self._request(now_wall)

    # ---- download and housekeeping ---------------------------------------------------------------------------
    def on_request_list(self, link: Link, msg: mavlink.MAVLink_mission_request_list_message, partner: tuple[int, int]) -> None:
        mtype = int(getattr(msg, "mission_type", MISSION))
        if mtype not in self.items:
            self._ack(link, partner, mtype, mavlink.MAV_MISSION_UNSUPPORTED)
            return
        link.send(link.mav.mission_count_encode(partner[0], partner[1], len(self.items[mtype]), mtype))

    def on_request(self, link: Link, msg: mavlink.MAVLink_mission_request_message | mavlink.MAVLink_mission_request_int_message,
                   partner: tuple[int, int], is_int: bool) -> None:
        mtype, seq = int(getattr(msg, "mission_type", MISSION)), int(msg.seq)
        if mtype not in self.items:
            self._ack(link, partner, mtype, mavlink.MAV_MISSION_UNSUPPORTED)
            return
        items = self.items[mtype]
        if not 0 <= seq < len(items):
            self._ack(link, partner, mtype, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        it = items[seq]
        current = int(mtype == MISSION and seq == self.current)
        if is_int:
            link.send(link.mav.mission_item_int_encode(partner[0], partner[1], seq, it.frame, it.command, current,
                                                       it.autocontinue, *it.params, it.x, it.y, it.z, mtype))
        else:
            s = _scale(it.frame)
            link.send(link.mav.mission_item_encode(partner[0], partner[1], seq, it.frame, it.command, current,
                                                   it.autocontinue, *it.params, it.x / s, it.y / s, it.z, mtype))

    def on_clear_all(self, link: Link, msg: mavlink.MAVLink_mission_clear_all_message, partner: tuple[int, int]) -> None:
        mtype = int(getattr(msg, "mission_type", MISSION))
        if mtype == ALL:
            for k in self.items:
                self.items[k] = []
        elif mtype in self.items:
            self.items[mtype] = []
        else:
            self._ack(link, partner, mtype, mavlink.MAV_MISSION_UNSUPPORTED)
            return
        if self.upload is not None and mtype in (ALL, self.upload.mission_type):
            self.upload = None
        self.current = 0
        self._ack(link, partner, mtype, ACCEPTED)

    def on_set_current(self, link: Link, msg: mavlink.MAVLink_mission_set_current_message, partner: tuple[int, int]) -> bool:
        """MISSION_SET_CURRENT: answered with MISSION_CURRENT (or an ACK when the item does not exist)."""
        seq = int(msg.seq)
        if not 0 <= seq < len(self.items[MISSION]):
            self._ack(link, partner, MISSION, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return False
        self.current = seq
        link.send(link.mav.mission_current_encode(seq))
        return True
