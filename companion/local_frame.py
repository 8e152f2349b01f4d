"""The autopilot's own local frame: NED metres about its EKF origin, as each autopilot computes them.

Our ``ekf_origin`` output is read by the autopilot as coordinates in *its* local frame, and the
autopilot places its mission's landing point in the same frame. Neither autopilot uses the exact
ellipsoidal tangent plane (:func:`companion.earth.ned_point`); each has its own arithmetic:

* PX4 (``map_projection_project`` / ``MapProjection::project``, PX4-ECL ``geo/geo.cpp``, PX4
  ``src/lib/geo/geo.cpp``): the azimuthal equidistant projection on a sphere of
  ``CONSTANTS_RADIUS_OF_EARTH`` = 6 371 000 m about the origin's latitude and longitude::

      cos c = sin(lat0) sin(lat) + cos(lat0) cos(lat) cos(dlon),   k = c / sin c  (1 at c = 0)
      north = k (cos(lat0) sin(lat) - sin(lat0) cos(lat) cos(dlon)) R
      east  = k cos(lat) sin(dlon) R

  (Snyder, *Map Projections: A Working Manual*, USGS PP 1395, ch. 25, the spherical form).
* ArduPilot (``Location::get_distance_NE``, ``get_vector_xy_from_origin_NE_cm``,
  ``libraries/AP_Common/Location.cpp``): latitude and longitude differences scaled by
  ``LATLON_TO_M`` (= ``LOCATION_SCALING_FACTOR``: 6 378 100 m x pi/180 per degree), the longitude
  difference also by ``longitude_scale`` = cos of the mean latitude of the two points (at least
  0.01)::

      north = dlat R,   east = wrap(dlon) R max(cos((lat + lat0) / 2), 0.01)

* ``tangent``: the WGS-84 tangent plane at the origin (:mod:`companion.earth`), what an
  autopilot that really used it would read (and what this product sent before).

Down, in both autopilots, is the height difference, ``-(h - h0)`` (PX4: ``-(alt - ref_alt)``;
ArduPilot: ``alt - loc2.alt``), not the tangent plane's (which drops away with range by
d^2 / 2R: 0.2 m at 1.6 km).

At 55 deg N the spheres' scales differ from the ellipsoid's radii of curvature by 0.116 % north
and 0.336 % east (PX4) and 0.004 % / 0.225 % (ArduPilot): a point 300 m north of the origin is
at north 299.65 m for PX4 and 299.98 m for ArduPilot, one 300 m east at east 298.98 / 299.32 m;
1.89 m / 0.11 m at 1.6 km north (tests/unit/test_local_frame.py).

Angles in rad, heights ellipsoidal m, single points as floats (the service converts one point
at every output instant: float math, no numpy). Pure: no state, no I/O.
"""

import math

from companion import earth

PX4_EARTH_RADIUS_M = 6371000.0  # CONSTANTS_RADIUS_OF_EARTH, PX4 geo.h
ARDUPILOT_EARTH_RADIUS_M = 6378100.0  # RADIUS_OF_EARTH behind LATLON_TO_M, AP_Math/location.h
ARDUPILOT_MIN_LONGITUDE_SCALE = 0.01  # Location::longitude_scale's floor

FRAMES = ("px4", "ardupilot", "tangent")  # the local frames we can write
CHOICES = ("auto",) + FRAMES  # output.local_frame
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12


def frame_for_autopilot(autopilot, choice="auto"):
    """The local frame to write for HEARTBEAT's ``autopilot`` field (MAV_AUTOPILOT) under the
    config's ``output.local_frame`` choice: "px4", "ardupilot" or "tangent".

    ``auto``: PX4 (12) -> px4, ArduPilot (3) -> ardupilot, any other stack (or none heard yet)
    -> tangent (the exact geometry: no arithmetic of its own is known)."""
    if choice not in CHOICES:
        raise ValueError(f"choice must be one of {CHOICES}, got {choice!r}")
    if choice != "auto":
        return choice
    if autopilot == MAV_AUTOPILOT_PX4:
        return "px4"
    if autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
        return "ardupilot"
    return "tangent"


def _wrap_pi(angle):
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def ned_px4_from_lla(lat, lon, h, lla_origin):
    """PX4's local NED (m, a tuple) of the point lat, lon rad, h m about lla_origin (three floats:
    lat, lon rad, h m): ``map_projection_project`` (in double, before PX4 rounds to float32)
    and the height difference."""
    lat0, lon0, h0 = lla_origin
    sin_lat0, cos_lat0 = math.sin(lat0), math.cos(lat0)
    sin_lat, cos_lat = math.sin(lat), math.cos(lat)
    dlon = lon - lon0
    cos_dlon = math.cos(dlon)
    c = math.acos(max(-1.0, min(1.0, sin_lat0 * sin_lat + cos_lat0 * cos_lat * cos_dlon)))
    k = c / math.sin(c) if c > 0.0 else 1.0
    north = k * (cos_lat0 * sin_lat - sin_lat0 * cos_lat * cos_dlon) * PX4_EARTH_RADIUS_M
    east = k * cos_lat * math.sin(dlon) * PX4_EARTH_RADIUS_M
    return north, east, -(h - h0)


def lla_from_ned_px4(north, east, down, lla_origin):
    """Inverse of :func:`ned_px4_from_lla` (``map_projection_reproject``): (lat, lon rad, h m)."""
    lat0, lon0, h0 = lla_origin
    sin_lat0, cos_lat0 = math.sin(lat0), math.cos(lat0)
    x, y = north / PX4_EARTH_RADIUS_M, east / PX4_EARTH_RADIUS_M
    c = math.hypot(x, y)
    if c > 0.0:
        sin_c, cos_c = math.sin(c), math.cos(c)
        lat = math.asin(cos_c * sin_lat0 + x * sin_c * cos_lat0 / c)
        lon = lon0 + math.atan2(y * sin_c, c * cos_lat0 * cos_c - x * sin_lat0 * sin_c)
    else:
        lat, lon = lat0, lon0
    return lat, _wrap_pi(lon), h0 - down


def ned_ardupilot_from_lla(lat, lon, h, lla_origin):
    """ArduPilot's local NED (m, a tuple) of the point lat, lon rad, h m about lla_origin (three
    floats): ``Location::get_distance_NE`` from the origin (continuous: without the 1e-7 deg
    integers of a Location, ~1 cm) and the height difference."""
    lat0, lon0, h0 = lla_origin
    scale = max(math.cos(0.5 * (lat + lat0)), ARDUPILOT_MIN_LONGITUDE_SCALE)
    return ((lat - lat0) * ARDUPILOT_EARTH_RADIUS_M,
            _wrap_pi(lon - lon0) * ARDUPILOT_EARTH_RADIUS_M * scale, -(h - h0))


def lla_from_ned_ardupilot(north, east, down, lla_origin):
    """Inverse of :func:`ned_ardupilot_from_lla`: (lat, lon rad, h m). The latitude first (the
    north offset alone gives it), then the longitude with the mean latitude's scale — exactly
    inverse, unlike ``Location::offset``, which scales by ``lat0 + dlat/2`` in integers."""
    lat0, lon0, h0 = lla_origin
    lat = lat0 + north / ARDUPILOT_EARTH_RADIUS_M
    scale = max(math.cos(0.5 * (lat + lat0)), ARDUPILOT_MIN_LONGITUDE_SCALE)
    return lat, _wrap_pi(lon0 + east / (ARDUPILOT_EARTH_RADIUS_M * scale)), h0 - down


def ned_from_lla(frame, lat, lon, h, lla_origin):
    """The point's NED (m, a tuple) in the local frame ``frame`` ("px4", "ardupilot", "tangent")
    about lla_origin (lat, lon rad, h m)."""
    if frame == "px4":
        return ned_px4_from_lla(lat, lon, h, lla_origin)
    if frame == "ardupilot":
        return ned_ardupilot_from_lla(lat, lon, h, lla_origin)
    if frame == "tangent":
        return earth.ned_point(lat, lon, h, lla_origin)
    raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")


def lla_from_ned(frame, north, east, down, lla_origin):
    """Inverse of :func:`ned_from_lla`: (lat, lon rad, h m) of NED metres in ``frame``."""
    if frame == "px4":
        return lla_from_ned_px4(north, east, down, lla_origin)
    if frame == "ardupilot":
        return lla_from_ned_ardupilot(north, east, down, lla_origin)
    if frame == "tangent":
        return tuple(earth.lla_from_ned([north, east, down], lla_origin).tolist())
    raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
