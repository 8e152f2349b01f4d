"""The autopilots' local frames (companion.local_frame) against values computed another way:

* PX4's azimuthal equidistant projection as great-circle geometry with vectors: the angle
  between the unit vectors of origin and point on the sphere (atan2 of cross and dot), times
  6 371 km, along the azimuth of the point's direction in the origin's north/east plane;
* ArduPilot's Location arithmetic as ArduPilot runs it: int32 latitude/longitude in 1e-7 deg,
  LOCATION_SCALING_FACTOR, longitude_scale of the integer mean latitude (points on the 1e-7
  deg grid, so the integers are exact).

Origin-point distances 10 m to 5 km in eight directions, latitudes 0-70 deg (and south), each
to <= 1 cm (the tolerance of the issue; the agreement is far better).
"""

import math

import numpy as np
import pytest

from companion import earth, local_frame

LATITUDES_DEG = (0.0, 30.0, 55.0, 70.0, -45.0)
DISTANCES_M = (10.0, 300.0, 1600.0, 5000.0)
BEARINGS_DEG = (0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0)
CM = 0.01


def _points(lat0_deg, lon0_deg=37.0, h0=150.0):
    """(origin, [(point lla, distance)]) on WGS-84: points at DISTANCES_M along BEARINGS_DEG on
    the origin's tangent plane, 20 m up, their lat/lon snapped to the 1e-7 deg grid."""
    origin = (math.radians(lat0_deg), math.radians(lon0_deg), h0)
    out = []
    for d in DISTANCES_M:
        for b in BEARINGS_DEG:
            lla = earth.lla_from_ned([d * math.cos(math.radians(b)), d * math.sin(math.radians(b)), -20.0],
                                     origin)
            lat, lon = (math.radians(round(math.degrees(a) * 1e7) * 1e-7) for a in lla[:2])
            out.append(((lat, lon, float(lla[2])), d))
    return origin, out


def _unit(lat, lon):
    return np.array([math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon), math.sin(lat)])


def px4_by_vectors(lla, origin):
    """Azimuthal equidistant N, E (m) on the 6 371 km sphere, from 3-D vectors."""
    u0, u = _unit(*origin[:2]), _unit(*lla[:2])
    angle = math.atan2(np.linalg.norm(np.cross(u0, u)), u0 @ u)
    north_axis = np.array([-math.sin(origin[0]) * math.cos(origin[1]),
                           -math.sin(origin[0]) * math.sin(origin[1]), math.cos(origin[0])])
    east_axis = np.array([-math.sin(origin[1]), math.cos(origin[1]), 0.0])
    direction = u - (u0 @ u) * u0  # the great circle's direction at the origin, unnormalised
    azimuth = math.atan2(direction @ east_axis, direction @ north_axis)
    s = 6371000.0 * angle
    return s * math.cos(azimuth), s * math.sin(azimuth)


def ardupilot_by_integers(lla, origin):
    """Location::get_distance_NE(origin -> point) in ArduPilot's integers (1e-7 deg)."""
    lat, lng = (round(math.degrees(a) * 1e7) for a in lla[:2])
    lat0, lng0 = (round(math.degrees(a) * 1e7) for a in origin[:2])
    scaling = 0.011131884502145034  # LOCATION_SCALING_FACTOR, m per 1e-7 deg
    dlng = (lng - lng0 + 1_800_000_000) % 3_600_000_000 - 1_800_000_000  # diff_longitude
    mean_lat = int((lat + lat0) / 2)  # int32 division: truncation toward zero
    scale = max(math.cos(mean_lat * 1.0e-7 * math.pi / 180.0), 0.01)
    return (lat - lat0) * scaling, dlng * scaling * scale


@pytest.mark.parametrize("lat0_deg", LATITUDES_DEG)
def test_px4_frame_is_the_azimuthal_equidistant_projection(lat0_deg):
    origin, points = _points(lat0_deg)
    for lla, d in points:
        n, e, down = local_frame.ned_px4_from_lla(*lla, origin)
        n_ref, e_ref = px4_by_vectors(lla, origin)
        assert abs(n - n_ref) <= CM and abs(e - e_ref) <= CM, (lat0_deg, d, n - n_ref, e - e_ref)
        assert abs(n - n_ref) < 1e-6 and abs(e - e_ref) < 1e-6  # the same number, another way
        assert down == pytest.approx(-(lla[2] - origin[2]), abs=1e-9)


@pytest.mark.parametrize("lat0_deg", LATITUDES_DEG)
def test_ardupilot_frame_is_its_location_arithmetic(lat0_deg):
    grid = (math.radians(round(d * 1e7) * 1e-7) for d in (lat0_deg, 37.0))  # a GPS_GLOBAL_ORIGIN
    origin = (*grid, 150.0)
    _, points = _points(lat0_deg)
    for lla, d in points:
        n, e, down = local_frame.ned_ardupilot_from_lla(*lla, origin)
        n_ref, e_ref = ardupilot_by_integers(lla, origin)
        # the integer mean latitude truncates by up to 0.5e-7 deg: sin(lat) x that x east, ~0.1 mm at 5 km
        assert abs(n - n_ref) <= CM and abs(e - e_ref) <= CM, (lat0_deg, d, n - n_ref, e - e_ref)
        assert abs(n - n_ref) < 1e-6 and abs(e - e_ref) < 1e-3
        assert down == pytest.approx(-(lla[2] - origin[2]), abs=1e-9)


@pytest.mark.parametrize("frame", local_frame.FRAMES)
@pytest.mark.parametrize("lat0_deg", LATITUDES_DEG)
def test_inverse_round_trips(frame, lat0_deg):
    origin, points = _points(lat0_deg)
    for lla, _ in points:
        ned = local_frame.ned_from_lla(frame, *lla, origin)
        back = local_frame.lla_from_ned(frame, *ned, origin)
        r = earth.ned_from_lla(np.array(back), np.array(lla))
        assert np.linalg.norm(r) < 1e-6, (frame, lat0_deg, r)


def test_longitude_wraps_across_the_antimeridian():
    origin = (math.radians(10.0), math.radians(179.9995), 0.0)
    lla = earth.lla_from_ned([0.0, 200.0, 0.0], origin)  # east across 180 deg
    assert lla[1] < 0.0
    for frame in local_frame.FRAMES:
        n, e, _ = local_frame.ned_from_lla(frame, *lla, origin)
        assert abs(n) < 0.01 and 199.0 < e < 201.0, frame
        assert local_frame.lla_from_ned(frame, n, e, 0.0, origin)[1] == pytest.approx(lla[1], abs=1e-12)


def test_the_frames_differ_from_the_tangent_plane_as_their_radii_say():
    """At 55 deg N: the size of the difference the issue measured (0.35 m at 300 m north for PX4)."""
    origin = (math.radians(55.0), math.radians(37.0), 150.0)
    north_300 = earth.lla_from_ned([300.0, 0.0, 0.0], origin)
    east_300 = earth.lla_from_ned([0.0, 300.0, 0.0], origin)
    assert local_frame.ned_px4_from_lla(*north_300, origin)[0] == pytest.approx(299.646, abs=0.001)
    assert local_frame.ned_ardupilot_from_lla(*north_300, origin)[0] == pytest.approx(299.980, abs=0.001)
    assert local_frame.ned_px4_from_lla(*east_300, origin)[1] == pytest.approx(298.984, abs=0.001)
    assert local_frame.ned_ardupilot_from_lla(*east_300, origin)[1] == pytest.approx(299.317, abs=0.001)
    # down is the height difference: the tangent plane's curvature drop (d^2 / 2R) is not in it
    far = earth.lla_from_ned([1600.0, 0.0, 0.0], origin)
    assert local_frame.ned_px4_from_lla(*far, origin)[2] == pytest.approx(-0.2007, abs=1e-3)
    assert earth.ned_point(*far, origin)[2] == pytest.approx(0.0, abs=1e-6)


def test_the_frame_follows_the_heartbeat_unless_configured():
    assert local_frame.frame_for_autopilot(12) == "px4"
    assert local_frame.frame_for_autopilot(3) == "ardupilot"
    assert local_frame.frame_for_autopilot(0) == "tangent"  # generic, or none heard yet
    assert local_frame.frame_for_autopilot(12, "ardupilot") == "ardupilot"
    assert local_frame.frame_for_autopilot(3, "tangent") == "tangent"
    with pytest.raises(ValueError, match="choice"):
        local_frame.frame_for_autopilot(3, "enu")
    with pytest.raises(ValueError, match="frame"):
        local_frame.ned_from_lla("enu", 0.0, 0.0, 0.0, (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="frame"):
        local_frame.lla_from_ned("enu", 0.0, 0.0, 0.0, (0.0, 0.0, 0.0))


# -- the Session's output in the autopilot's frame ---------------------------------------------------

def _session_vpes(monkeypatch, autopilot, **kw):
    """The scripted approach's VPEs (6 s of it, ~1 km from the origin = the touchdown point) from a
    Session whose autopilot says it is ``autopilot`` (MAV_AUTOPILOT) in its HEARTBEAT."""
    from companion.session import Session
    from tests.integration import test_session as ts

    original = ts.approach_events

    def as_autopilot(*args, **kwargs):
        for t, kind, payload in original(*args, **kwargs):
            if kind == "mavlink" and payload.get_type() == "HEARTBEAT":
                payload.autopilot = autopilot
            yield t, kind, payload

    monkeypatch.setattr(ts, "approach_events", as_autopilot)
    session = Session(ts.settings(**kw))
    sent, _ = ts.fly(session, np.random.default_rng(7), duration_s=6.0, gnss_lost_s=100.0)
    assert len(sent) > 10  # 30 Hz fused, 10 Hz in camera mode
    return session, sent


def test_the_session_sends_the_same_point_in_each_autopilots_frame(monkeypatch):
    """The same flight (the same seed, so the same solution) to a PX4, an ArduPilot and a generic
    autopilot: three sets of numbers, one point - each read back through its frame's inverse
    agrees with the others to < 1 mm; and output.local_frame overrides the HEARTBEAT."""
    runs = {}
    for name, autopilot, kw in (("px4", 12, {}), ("ardupilot", 3, {}), ("tangent", 0, {}),
                                ("px4 as configured", 3, {"local_frame": "px4"})):
        session, sent = _session_vpes(monkeypatch, autopilot, **kw)
        origin = session._output_origin()
        frame = name.split()[0]
        points = [local_frame.lla_from_ned(frame, m.x, m.y, m.z, origin) for m in sent]
        runs[name] = (np.array([[m.x, m.y, m.z] for m in sent]), earth.ecef_from_lla(np.array(points)))
    numbers_px4, ecef_px4 = runs["px4"]
    for name, (numbers, ecef) in runs.items():
        assert numbers.shape == numbers_px4.shape, name
        assert np.abs(ecef - ecef_px4).max() < 1e-3, name  # float32 on the wire: ~0.1 mm at 1 km
    # ... while the numbers differ by what the frames differ (a km out: a metre and more)
    assert np.abs(runs["px4"][0] - runs["tangent"][0]).max() > 1.0
    assert np.abs(runs["ardupilot"][0] - runs["tangent"][0])[:, 2].max() > 0.05  # the curvature drop
    assert np.array_equal(runs["px4 as configured"][0], numbers_px4)


def test_the_touchdown_frame_is_unchanged(monkeypatch):
    """output.frame: touchdown stays the tangent plane at the touchdown point, whatever the autopilot."""
    _, sent_px4 = _session_vpes(monkeypatch, 12, output_frame="touchdown")
    _, sent_ap = _session_vpes(monkeypatch, 3, output_frame="touchdown")
    a = np.array([[m.x, m.y, m.z] for m in sent_px4])
    assert np.array_equal(a, np.array([[m.x, m.y, m.z] for m in sent_ap]))


def test_the_config_key(tmp_path):
    from companion import config
    from companion.errors import ConfigError

    shipped = config.DEFAULT_SERVICE.read_text()
    assert "local_frame: auto" in shipped
    assert config.load_service(config.DEFAULT_SERVICE).settings.local_frame == "auto"
    path = tmp_path / "c.yaml"
    path.write_text(shipped.replace("local_frame: auto", "local_frame: enu"))
    with pytest.raises(ConfigError) as exc:
        config.load_service(path)
    assert exc.value.key == "output.local_frame"


def test_camera_mode_fixes_go_out_in_the_autopilots_frame(monkeypatch):
    """output.mode camera: each accepted fix alone (Session._send_camera_fix), the same rule."""
    points = {}
    for frame, autopilot in (("px4", 12), ("ardupilot", 3), ("tangent", 0)):
        session, sent = _session_vpes(monkeypatch, autopilot, output_mode="camera")
        origin = session._output_origin()
        points[frame] = (np.array([[m.x, m.y, m.z] for m in sent]), earth.ecef_from_lla(np.array(
            [local_frame.lla_from_ned(frame, m.x, m.y, m.z, origin) for m in sent])))
    for frame in ("ardupilot", "tangent"):
        assert np.abs(points[frame][1] - points["px4"][1]).max() < 1e-3, frame
    assert np.abs(points["px4"][0] - points["tangent"][0]).max() > 1.0
