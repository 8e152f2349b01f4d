"""The landing-phase machine follows scripted autopilot sequences for Plane, Copter and PX4."""

import pytest

from companion.phases import AutopilotState, Phase, PhaseMachine, landing_mode

PLANE, COPTER = 1, 2
AP, PX4 = 3, 12


def ardu(vehicle, mode, *, armed=True, landed=2, mission=None):
    return AutopilotState(AP, vehicle, mode, armed, landed, mission)


def px4(main, sub, *, armed=True, landed=2):
    return AutopilotState(PX4, COPTER, (sub << 24) | (main << 16), armed, landed)


def run(machine, steps):
    """Feed (state, kwargs) steps; return the phase after each."""
    return [(machine.update(state, **kw), machine.phase)[1] for state, kw in steps]


def test_arduplane_auto_mission_to_nav_land():
    steps = [(ardu(PLANE, 10, mission=16), {}),  # AUTO, flying a waypoint
             (ardu(PLANE, 10, mission=21), {}),  # the NAV_LAND item becomes current
             (ardu(PLANE, 10, mission=21, landed=4), {"converged": True}),
             (ardu(PLANE, 10, mission=21, landed=4), {}),  # landmarks lost near touchdown: coast
             (ardu(PLANE, 10, mission=21, landed=1), {}),
             (ardu(PLANE, 10, mission=21, landed=1, armed=False), {})]
    assert run(PhaseMachine(), steps) == [Phase.IDLE, Phase.APPROACH, Phase.FUSING, Phase.FUSING,
                                          Phase.LANDED, Phase.IDLE]


@pytest.mark.parametrize("mode, name", [(20, "QLAND"), (21, "QRTL"), (26, "AUTOLAND")])
def test_arduplane_landing_modes(mode, name):
    assert landing_mode(ardu(PLANE, mode)) == f"ArduPlane {name}"


def test_arducopter_land_and_rtl():
    assert landing_mode(ardu(COPTER, 9)) == "ArduCopter LAND"
    assert landing_mode(ardu(COPTER, 6)) == "ArduCopter RTL"
    assert landing_mode(ardu(COPTER, 3, mission=21)) == "ArduCopter AUTO at a NAV_LAND item"
    assert landing_mode(ardu(COPTER, 5)) is None  # LOITER
    machine = PhaseMachine()
    t = machine.update(ardu(COPTER, 9))
    assert (t.old, t.new, t.why) == (Phase.IDLE, Phase.APPROACH, "ArduCopter LAND")
    # the pilot takes over in LOITER and climbs away: a go-around
    t = machine.update(ardu(COPTER, 5, landed=2))
    assert t.new is Phase.IDLE and "abandoned" in t.why


def test_px4_auto_land_rtl_precland():
    assert landing_mode(px4(4, 6)) == "PX4 AUTO.LAND"
    assert landing_mode(px4(4, 5)) == "PX4 AUTO.RTL"
    assert landing_mode(px4(4, 9)) == "PX4 AUTO.PRECLAND"
    assert landing_mode(px4(4, 4)) is None  # AUTO.MISSION
    assert landing_mode(px4(4, 4, landed=4)) == "landed_state LANDING"
    steps = [(px4(4, 4), {}), (px4(4, 6), {}), (px4(4, 6), {"converged": True}),
             (px4(4, 6), {"touchdown": True})]
    assert run(PhaseMachine(), steps) == [Phase.IDLE, Phase.APPROACH, Phase.FUSING, Phase.LANDED]


def test_landmarks_alone_start_an_approach():
    machine = PhaseMachine()
    assert machine.update(None) is None
    t = machine.update(None, landmarks_acquired=True)
    assert t.new is Phase.APPROACH and t.why == "landmarks acquired within range"
