"""Landing phases: idle -> approach -> fusing -> landed -> idle, from what the autopilot says.

Pure: the daemon passes in the decoded autopilot state; every transition comes back with its
reason, which the daemon logs and sends as STATUSTEXT.

The autopilot is landing (approach starts) when (mode numbers from ArduPilot's mode.h and PX4's
px4_custom_mode.h):

* ArduPlane: QLAND (20), QRTL (21) or AUTOLAND (26), or AUTO (10) with a NAV_LAND (21) or
  NAV_VTOL_LAND (85) mission item current;
* ArduCopter: LAND (9) or RTL (6), or AUTO (3) with a NAV_LAND item current;
* PX4: main mode AUTO (4) with sub-mode RTL (5), LAND (6) or PRECLAND (9);
* any stack: EXTENDED_SYS_STATE.landed_state LANDING (4);
* or the landmarks are acquired within range (the camera sees the field before the autopilot
  says anything).

Fusing starts once the filter has converged on accepted fixes; landed on landed_state
ON_GROUND (1) or a detected touchdown; back to idle once the vehicle is disarmed on the ground,
or when the landing is abandoned (a go-around: landed_state IN_AIR with no landing mode and no
landmarks). Losing the landmarks alone near touchdown does not end fusing: the filter coasts.
"""

import dataclasses
import enum

AUTOPILOT_ARDUPILOT = 3  # MAV_AUTOPILOT_ARDUPILOTMEGA
AUTOPILOT_PX4 = 12  # MAV_AUTOPILOT_PX4
_PLANE_TYPES = {1, 19, 20, 21, 22, 23, 24, 25}  # fixed wing and the VTOL types ArduPlane reports
NAV_LAND, NAV_VTOL_LAND = 21, 85
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_LANDING = 1, 2, 4


class Phase(enum.StrEnum):
    IDLE = "idle"
    APPROACH = "approach"
    FUSING = "fusing"
    LANDED = "landed"


@dataclasses.dataclass(frozen=True, slots=True)
class AutopilotState:
    """What the daemon knows of the autopilot: HEARTBEAT autopilot, type, custom_mode, armed;
    EXTENDED_SYS_STATE landed_state (None if never received); the MAV_CMD of the current
    mission item (None if unknown)."""

    autopilot: int
    vehicle_type: int
    custom_mode: int
    armed: bool
    landed_state: int | None = None
    mission_command: int | None = None


def landing_mode(state):
    """Why the autopilot's own state says it is landing, or None."""
    if state.landed_state == LANDED_LANDING:
        return "landed_state LANDING"
    mode, mission = state.custom_mode, state.mission_command
    if state.autopilot == AUTOPILOT_ARDUPILOT:
        if state.vehicle_type in _PLANE_TYPES:
            names = {20: "QLAND", 21: "QRTL", 26: "AUTOLAND"}
            if mode in names:
                return f"ArduPlane {names[mode]}"
            if mode == 10 and mission in (NAV_LAND, NAV_VTOL_LAND):
                return "ArduPlane AUTO at a NAV_LAND item"
        else:
            names = {9: "LAND", 6: "RTL"}
            if mode in names:
                return f"ArduCopter {names[mode]}"
            if mode == 3 and mission == NAV_LAND:
                return "ArduCopter AUTO at a NAV_LAND item"
    elif state.autopilot == AUTOPILOT_PX4:
        main, sub = (mode >> 16) & 0xFF, (mode >> 24) & 0xFF
        names = {5: "RTL", 6: "LAND", 9: "PRECLAND"}
        if main == 4 and sub in names:
            return f"PX4 AUTO.{names[sub]}"
    return None


@dataclasses.dataclass(frozen=True, slots=True)
class Transition:
    old: Phase
    new: Phase
    why: str


class PhaseMachine:
    """The phase state machine; ``phase`` is the current phase, changed only by :meth:`update`."""

    def __init__(self):
        self.phase = Phase.IDLE

    def update(self, state, *, landmarks_acquired=False, converged=False, touchdown=False):
        """Advance on new inputs; returns the Transition made, or None."""
        old = self.phase
        landing = landing_mode(state) if state is not None else None
        on_ground = state is not None and state.landed_state == LANDED_ON_GROUND
        new, why = old, ""
        if old is Phase.IDLE:
            if landing:
                new, why = Phase.APPROACH, landing
            elif landmarks_acquired:
                new, why = Phase.APPROACH, "landmarks acquired within range"
        elif old in (Phase.APPROACH, Phase.FUSING):
            if on_ground or touchdown:
                new, why = Phase.LANDED, "landed_state ON_GROUND" if on_ground else "touchdown detected"
            elif old is Phase.APPROACH and converged:
                new, why = Phase.FUSING, "filter converged on accepted fixes"
            elif not landing and not landmarks_acquired and state is not None \
                    and state.landed_state == LANDED_IN_AIR:
                new, why = Phase.IDLE, "landing abandoned (in the air, no landing mode, no landmarks)"
        elif old is Phase.LANDED and state is not None and not state.armed:
            new, why = Phase.IDLE, "disarmed on the ground"
        if new is old:
            return None
        self.phase = new
        return Transition(old, new, why)
