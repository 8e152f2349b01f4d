"""WGS-84 earth model: constants, radii of curvature, normal gravity, earth and transport rates,
and conversions geodetic <-> ECEF <-> local NED about a reference point.

Latitude ``lat`` and longitude ``lon`` are in rad; heights ``h`` are ellipsoidal (WGS-84), in m.
References: NIMA TR8350.2 (WGS-84, 3rd ed.) ch. 3-4; Groves 2nd ed. sec. 2.3-2.4
(eqs. 2.105-2.106 radii, 2.112-2.113 geodetic/ECEF, 2.134 Somigliana, 2.139-2.140 gravity
with height, 5.44 transport rate).

Scalar functions take floats (or arrays broadcasting elementwise); the conversions take a
single point (3,) or a stack (n, 3).
"""

import math

import numpy as np

A = 6378137.0  # semi-major axis, m
F_FLATTENING = 1.0 / 298.257223563
E2 = F_FLATTENING * (2.0 - F_FLATTENING)  # first eccentricity squared
B = A * (1.0 - F_FLATTENING)  # semi-minor axis, m
OMEGA_IE = 7.292115e-5  # earth rotation rate, rad/s
GM = 3.986004418e14  # earth gravitational constant, m^3/s^2
G_EQUATOR = 9.7803253359  # normal gravity on the ellipsoid at the equator, m/s^2
G_POLE = 9.8321849378  # normal gravity on the ellipsoid at the poles, m/s^2
_K_SOMIGLIANA = B * G_POLE / (A * G_EQUATOR) - 1.0
_M = OMEGA_IE**2 * A**2 * B / GM


def radii(lat):
    """Meridian R_N and prime-vertical R_E radii of curvature (m) at geodetic latitude lat (rad)."""
    s2 = np.sin(lat) ** 2
    d = 1.0 - E2 * s2
    return A * (1.0 - E2) / d**1.5, A / np.sqrt(d)


def radii_lat_derivatives(lat):
    """Derivatives dR_N/dlat and dR_E/dlat (m/rad) of :func:`radii`."""
    s, c = np.sin(lat), np.cos(lat)
    d = 1.0 - E2 * s * s
    return 3.0 * A * (1.0 - E2) * E2 * s * c / d**2.5, A * E2 * s * c / d**1.5


def gravity_n(lat, h):
    """Normal gravity (gravitation + centrifugal) resolved in NED, m/s^2: (3,), or (n, 3) for arrays.

    Somigliana on the ellipsoid with the WGS-84 second-order height correction for the down
    component and the first-order north component of the normal-gravity vector above the
    ellipsoid (Groves eqs. 2.134, 2.139, 2.140). Valid to a few km of height.
    """
    s2 = np.sin(lat) ** 2
    g0 = G_EQUATOR * (1.0 + _K_SOMIGLIANA * s2) / np.sqrt(1.0 - E2 * s2)
    g_d = g0 * (1.0 - 2.0 / A * (1.0 + F_FLATTENING + _M - 2.0 * F_FLATTENING * s2) * h
                + 3.0 / A**2 * h * h)
    g_north = -8.08e-9 * h * np.sin(2.0 * lat)
    return np.stack(np.broadcast_arrays(g_north, 0.0, g_d), -1)


def gravity_n_derivatives(lat, h):
    """Partial derivatives of :func:`gravity_n` at a point: (d g_n / d lat (m/s^2/rad),
    d g_n / d h (1/s^2)), each (3,). Used by the error model's gravity-gradient terms."""
    s, c = math.sin(lat), math.cos(lat)
    s2 = s * s
    root = math.sqrt(1.0 - E2 * s2)
    g0 = G_EQUATOR * (1.0 + _K_SOMIGLIANA * s2) / root
    dg0 = G_EQUATOR * s * c * (2.0 * _K_SOMIGLIANA / root + (1.0 + _K_SOMIGLIANA * s2) * E2 / root**3)
    height = 1.0 - 2.0 / A * (1.0 + F_FLATTENING + _M - 2.0 * F_FLATTENING * s2) * h + 3.0 / A**2 * h * h
    dheight_dlat = 8.0 / A * F_FLATTENING * s * c * h
    dheight_dh = -2.0 / A * (1.0 + F_FLATTENING + _M - 2.0 * F_FLATTENING * s2) + 6.0 / A**2 * h
    d_lat = np.array([-8.08e-9 * h * 2.0 * math.cos(2.0 * lat), 0.0, dg0 * height + g0 * dheight_dlat])
    d_h = np.array([-8.08e-9 * math.sin(2.0 * lat), 0.0, g0 * dheight_dh])
    return d_lat, d_h


def omega_ie_n(lat):
    """Earth rotation rate resolved in NED at latitude lat, rad/s: (3,), or (n, 3) for arrays."""
    return np.stack(np.broadcast_arrays(OMEGA_IE * np.cos(lat), 0.0, -OMEGA_IE * np.sin(lat)), -1)


def omega_en_n(lat, h, v_eb_n):
    """Transport rate (rotation of NED w.r.t. ECEF) resolved in NED, rad/s (Groves eq. 5.44).

    lat rad, h m, v_eb_n m/s: a point with (3,) velocity, or arrays with (n, 3) -> (n, 3).
    """
    R_N, R_E = radii(lat)
    v = np.asarray(v_eb_n)
    return np.stack([v[..., 1] / (R_E + h), -v[..., 0] / (R_N + h),
                     -v[..., 1] * np.tan(lat) / (R_E + h)], -1)


def C_en(lat, lon):
    """DCM taking NED-resolved vectors to ECEF at (lat, lon) rad: ``v_e = C_en @ v_n``.

    Scalars -> (3, 3); arrays (n,) -> (n, 3, 3).
    """
    if np.ndim(lat) == 0 and np.ndim(lon) == 0:
        return np.array(_C_en_rows(float(lat), float(lon)))
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    z = np.zeros_like(sl)
    return np.stack([np.stack([-sl * co, -so, -cl * co], -1),
                     np.stack([-sl * so, co, -cl * so], -1),
                     np.stack([cl, z, -sl], -1)], -2)


# single points in float math: numpy costs about 1 us an operation, and the service converts a
# point at every output (these paths are 5-10x faster; the tests hold them to the array paths)

def _C_en_rows(lat, lon):
    sl, cl = math.sin(lat), math.cos(lat)
    so, co = math.sin(lon), math.cos(lon)
    return ((-sl * co, -so, -cl * co), (-sl * so, co, -cl * so), (cl, 0.0, -sl))


def _ecef_point(lat, lon, h):
    sl, cl = math.sin(lat), math.cos(lat)
    R_E = A / math.sqrt(1.0 - E2 * sl * sl)
    return ((R_E + h) * cl * math.cos(lon), (R_E + h) * cl * math.sin(lon), ((1.0 - E2) * R_E + h) * sl)


def ecef_from_lla(lla):
    """ECEF position (m) from (lat rad, lon rad, ellipsoidal h m). (3,) or (n, 3) -> same shape."""
    lla = np.asarray(lla, dtype=float)
    if lla.shape == (3,):
        return np.array(_ecef_point(*lla.tolist()))
    lat, lon, h = lla[..., 0], lla[..., 1], lla[..., 2]
    _, R_E = radii(lat)
    return np.stack([(R_E + h) * np.cos(lat) * np.cos(lon),
                     (R_E + h) * np.cos(lat) * np.sin(lon),
                     ((1.0 - E2) * R_E + h) * np.sin(lat)], -1)


def lla_from_ecef(r_eb_e):
    """(lat rad, lon rad, ellipsoidal h m) from ECEF position (m). (3,) or (n, 3) -> same shape.

    Bowring's closed-form start followed by two Newton-style refinements: sub-micrometre
    for heights from -10 km to 100 km (round trip is tested).
    """
    r = np.asarray(r_eb_e, dtype=float)
    if r.shape == (3,):
        return np.array(_lla(*r.tolist(), _FLOAT_OPS))
    return np.stack(_lla(r[..., 0], r[..., 1], r[..., 2], _ARRAY_OPS), -1)


# the functions _lla is written in: float math for one point, numpy for a stack
_FLOAT_OPS = (math.atan2, math.hypot, math.sin, math.cos, math.sqrt)
_ARRAY_OPS = (np.arctan2, np.hypot, np.sin, np.cos, np.sqrt)


def _lla(x, y, z, ops):
    """The steps of :func:`lla_from_ecef` on floats or arrays; ops: _FLOAT_OPS or _ARRAY_OPS."""
    atan2, hypot, sin, cos, sqrt = ops
    lon = atan2(y, x)
    p = hypot(x, y)
    ep2 = E2 / (1.0 - E2)
    beta = atan2(z * A, p * B)
    lat = atan2(z + ep2 * B * sin(beta) ** 3, p - E2 * A * cos(beta) ** 3)
    for refine in (True, True, False):
        sl = sin(lat)
        R_E = A / sqrt(1.0 - E2 * sl * sl)
        h = p * cos(lat) + z * sl - A * A / R_E
        if refine:
            lat = atan2(z, p * (1.0 - E2 * R_E / (R_E + h)))
    return lat, lon, h


def ned_from_lla(lla, lla_ref):
    """Local NED position (m) of lla about the reference point lla_ref (the touchdown point).

    lla: (3,) or (n, 3) rad, rad, ellipsoidal m; lla_ref: (3,). Returns the same shape as lla.
    The NED axes are those of the reference point (a tangent plane, not curvilinear).
    """
    lla = np.asarray(lla, dtype=float)
    lat_r, lon_r, h_r = np.asarray(lla_ref, dtype=float).tolist()
    if lla.shape == (3,):
        return np.array(ned_point(*lla.tolist(), (lat_r, lon_r, h_r)))
    d_e = ecef_from_lla(lla) - ecef_from_lla([lat_r, lon_r, h_r])
    return d_e @ C_en(lat_r, lon_r)


def ned_point(lat, lon, h, lla_ref):
    """:func:`ned_from_lla` of one point in float code: (north, east, down) m, a tuple.
    lat, lon rad, h m; lla_ref: three floats (rad, rad, m)."""
    lat_r, lon_r, h_r = lla_ref
    x, y, z = _ecef_point(lat, lon, h)
    x_r, y_r, z_r = _ecef_point(lat_r, lon_r, h_r)
    dx, dy, dz = x - x_r, y - y_r, z - z_r
    sl, cl = math.sin(lat_r), math.cos(lat_r)
    so, co = math.sin(lon_r), math.cos(lon_r)
    # C_en(lat_r, lon_r).T @ d_e
    return (-sl * co * dx - sl * so * dy + cl * dz, -so * dx + co * dy,
            -cl * co * dx - cl * so * dy - sl * dz)


def lla_from_ned(r_n, lla_ref):
    """Inverse of :func:`ned_from_lla`: geodetic point (rad, rad, ellipsoidal m) from NED metres
    about lla_ref. r_n: (3,) or (n, 3); lla_ref: (3,)."""
    lla_ref = np.asarray(lla_ref, dtype=float)
    r_n = np.asarray(r_n, dtype=float)
    if r_n.shape == (3,):
        lat_r, lon_r, h_r = lla_ref.tolist()
        north, east, down = r_n.tolist()
        x, y, z = _ecef_point(lat_r, lon_r, h_r)
        (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = _C_en_rows(lat_r, lon_r)
        return np.array(_lla(x + c00 * north + c01 * east + c02 * down,
                             y + c10 * north + c11 * east + c12 * down,
                             z + c20 * north + c21 * east + c22 * down, _FLOAT_OPS))
    r_e = ecef_from_lla(lla_ref) + r_n @ C_en(lla_ref[0], lla_ref[1]).T
    return lla_from_ecef(r_e)


def curvilinear_ned_difference(lla, lla_ref):
    """First-order NED displacement (m) from lla_ref to lla along the curvilinear axes at lla_ref:
    ``[(R_N+h) dlat, (R_E+h) cos(lat) dlon, -dh]``. Both (3,). Used for small error vectors
    (SINS minus fix), where it equals :func:`ned_from_lla` to second order in the error."""
    lat, _, h = lla_ref
    R_N, R_E = radii(lat)
    dlon = (lla[1] - lla_ref[1] + math.pi) % (2.0 * math.pi) - math.pi
    return np.array([(R_N + h) * (lla[0] - lat), (R_E + h) * math.cos(lat) * dlon, -(lla[2] - h)])
