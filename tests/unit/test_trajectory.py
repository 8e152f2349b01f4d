"""The truth side: approach profiles, and a perfect IMU mechanised by our SINS reproduces them."""

import math

import numpy as np
import pytest

from companion import earth, eskf, frames
from companion.reasons import Reason
from companion.strapdown import NavState, Strapdown
from sitl.trajectory import PROFILES, FlareHeight, landing_approach

TOUCHDOWN = np.array([math.radians(55.0), math.radians(37.0), 150.0])


@pytest.mark.parametrize("profile", sorted(PROFILES))
@pytest.mark.parametrize("increments", [False, True])
def test_perfect_imu_reproduces_the_approach(profile, increments):
    motion, t_td = landing_approach(TOUCHDOWN, PROFILES[profile], wind_ned_mps=(2.0, -3.0))
    t = np.arange(int(round(t_td * 200)) + 1) / 200.0
    lla, v, _, C = motion.truth(t)
    sd = Strapdown(NavState(0.0, *lla[0], v[0], frames.q_from_C(C[0])), increments=increments)
    if increments:
        dtheta, dv = (a.tolist() for a in motion.imu_increments(t))
        for k in range(len(dtheta)):
            assert sd.push_increments(float(t[k + 1]), *dtheta[k], *dv[k]) is Reason.ACCEPTED
    else:
        omega, f = (a.tolist() for a in motion.imu_rates(t))
        for k in range(t.size):
            assert sd.push_rates(float(t[k]), *omega[k], *f[k]) is Reason.ACCEPTED
    err = eskf.nav_error(sd.state(), NavState(t[-1], *lla[-1], v[-1], frames.q_from_C(C[-1])))
    # centimetres over the approach (sampled rates: the flare's curvature and the turbulence
    # are linear-interpolated between 5 ms samples; increments are exact integrals)
    assert np.all(np.abs(err[0:3]) < 0.01)
    assert np.all(np.abs(err[3:6]) < 1e-3)
    assert np.all(np.abs(err[6:9]) < math.radians(1e-4))


def test_approach_geometry():
    motion, t_td = landing_approach(TOUCHDOWN, PROFILES["paper"], range_m=1000.0, heading_deg=30.0)
    assert t_td == pytest.approx(100.0)
    lla, v, rpy, _ = motion.truth(np.array([0.0, t_td]))
    ned = earth.ned_from_lla(lla, TOUCHDOWN)
    # starts 1000 m before the touchdown point along the runway heading, ends on it
    # 1000 m along the curvilinear axes; the tangent plane at the touchdown point differs by
    # about d h / R + d^3 / (3 R^2), a few cm
    np.testing.assert_allclose(np.hypot(ned[0, 0], ned[0, 1]), 1000.0, atol=0.1)
    # (meridian convergence over the 500 m east: 0.006 deg)
    assert math.degrees(math.atan2(-ned[0, 1], -ned[0, 0])) == pytest.approx(30.0, abs=0.01)
    np.testing.assert_allclose(ned[1], 0.0, atol=1e-3)
    # at the top of the glide: 5 deg below the horizon, 10 m/s ground speed
    assert math.degrees(math.atan2(v[0, 2], np.hypot(v[0, 0], v[0, 1]))) == pytest.approx(5.0, abs=0.01)
    # lat and lon advance at constant rates: the ground speed holds to 1e-4 (cos(lat) changes)
    assert np.hypot(v[0, 0], v[0, 1]) == pytest.approx(10.0, rel=1e-4)


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_flare_is_smooth_and_touches_down_at_the_chosen_sink_rate(profile):
    p = PROFILES[profile]
    sink = p.speed * math.tan(math.radians(p.glide_deg))
    flare = FlareHeight(150.0, sink, p.flare_height_m, p.sink_td_mps, 100.0)
    t_flare = flare.t_td - flare.flare_duration
    h, dh, ddh, _ = flare.evaluate(np.array([t_flare - 1e-9, t_flare + 1e-9, 100.0]))
    np.testing.assert_allclose(h[:2], 150.0 + p.flare_height_m, atol=1e-8)
    np.testing.assert_allclose(dh[:2], -sink, atol=1e-8)
    np.testing.assert_allclose(ddh, 0.0, atol=1e-7)
    assert h[2] == pytest.approx(150.0, abs=1e-9) and dh[2] == pytest.approx(-p.sink_td_mps, abs=1e-9)
    # the flare only ever descends, and never below the ground before touchdown
    t = np.linspace(t_flare, 100.0, 2001)
    h, dh, _, _ = flare.evaluate(t)
    assert np.all(dh < 0.0) and np.all(h >= 150.0 - 1e-9)
    with pytest.raises(ValueError, match="sink_td"):
        FlareHeight(150.0, 0.875, 5.0, 1.0, 100.0)


def test_wind_crabs_the_aircraft_into_it():
    # wind blowing to the east (from the west) on a north runway: the nose turns west
    motion, _ = landing_approach(TOUCHDOWN, PROFILES["paper"], wind_ned_mps=(0.0, 5.0), turbulence=False)
    _, v, rpy, _ = motion.truth(np.array([10.0]))
    assert math.degrees(rpy[0, 2]) == pytest.approx(-math.degrees(math.atan2(5.0, 10.0)), abs=1e-9)
    assert v[0, 1] == pytest.approx(0.0, abs=1e-9)  # the track stays on the runway heading
