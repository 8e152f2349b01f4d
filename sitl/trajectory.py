"""Analytic truth motion and the ideal IMU it implies, consistent with companion's earth model.

A :class:`Motion` gives geodetic position and ZYX Euler angles as closed-form functions of time
(constant + rate * t + sinusoids, each with exact first and second derivatives). From them:

* velocity ``v_eb_n = [(R_N+h) lat', (R_E+h) cos(lat) lon', -h']`` and its derivative by the
  chain rule (with dR/dlat), so there is no numerical differentiation anywhere;
* ``f_ib_n = dv/dt + (2 omega_ie_n + omega_en_n) x v - g_n`` (Groves eq. 5.54 solved for f);
* ``omega_ib_b = omega_nb_b(Euler rates) + C_bn (omega_ie_n + omega_en_n)`` (Groves eq. 2.56);
* increments as Gauss-Legendre quadrature (8 nodes, exact to degree 15) of the rates over each
  interval, which is how a perfect integrating IMU measures them.

The truth side imports only companion.frames and companion.earth.
"""

import dataclasses

import numpy as np

from companion import earth, frames


@dataclasses.dataclass(frozen=True)
class Term:
    """``offset + rate * t + sum(amp * sin(2 pi freq_hz * t + phase))`` with its derivatives.

    sines: tuple of (amp, freq_hz, phase rad). Units are those of the coordinate it drives.
    """

    offset: float = 0.0
    rate: float = 0.0
    sines: tuple = ()

    def evaluate(self, t):
        """(value, first derivative, second derivative), each shaped like t."""
        t = np.asarray(t, dtype=float)
        x = self.offset + self.rate * t
        dx = np.full_like(t, self.rate)
        ddx = np.zeros_like(t)
        for amp, freq_hz, phase in self.sines:
            w = 2.0 * np.pi * freq_hz
            x = x + amp * np.sin(w * t + phase)
            dx = dx + amp * w * np.cos(w * t + phase)
            ddx = ddx - amp * w * w * np.sin(w * t + phase)
        return x, dx, ddx


@dataclasses.dataclass(frozen=True)
class Motion:
    """Truth motion: lat, lon (rad), ellipsoidal h (m), roll, pitch, yaw (rad) as :class:`Term` s."""

    lat: Term
    lon: Term
    h: Term
    roll: Term = Term()
    pitch: Term = Term()
    yaw: Term = Term()

    @classmethod
    def stationary(cls, lat, lon, h, rpy):
        """At rest on the rotating earth. lat, lon, rpy rad; h m."""
        return cls(Term(lat), Term(lon), Term(h), Term(rpy[0]), Term(rpy[1]), Term(rpy[2]))

    def truth(self, t):
        """Truth at times t (n,) s: (lla (n, 3), v_eb_n (n, 3) m/s, rpy (n, 3) rad, C_nb (n, 3, 3))."""
        lat, dlat, _ = self.lat.evaluate(t)
        lon, dlon, _ = self.lon.evaluate(t)
        h, dh, _ = self.h.evaluate(t)
        R_N, R_E = earth.radii(lat)
        v = np.stack([(R_N + h) * dlat, (R_E + h) * np.cos(lat) * dlon, -dh], -1)
        rpy = np.stack([self.roll.evaluate(t)[0], self.pitch.evaluate(t)[0],
                        self.yaw.evaluate(t)[0]], -1)
        C_nb = frames.C_nb_from_euler(rpy[:, 0], rpy[:, 1], rpy[:, 2])
        return np.stack([lat, lon, h], -1), v, rpy, C_nb

    def imu_rates(self, t):
        """Ideal instantaneous (omega_ib_b (n, 3) rad/s, f_ib_b (n, 3) m/s^2) at times t (n,) s."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        lat, dlat, ddlat = self.lat.evaluate(t)
        _, dlon, ddlon = self.lon.evaluate(t)
        h, dh, ddh = self.h.evaluate(t)
        R_N, R_E = earth.radii(lat)
        dR_N, dR_E = earth.radii_lat_derivatives(lat)
        cl, sl = np.cos(lat), np.sin(lat)
        v = np.stack([(R_N + h) * dlat, (R_E + h) * cl * dlon, -dh], -1)
        v_dot = np.stack([(dR_N * dlat + dh) * dlat + (R_N + h) * ddlat,
                          (dR_E * dlat + dh) * cl * dlon - (R_E + h) * sl * dlat * dlon
                          + (R_E + h) * cl * ddlon,
                          -ddh], -1)
        roll, droll, _ = self.roll.evaluate(t)
        pitch, dpitch, _ = self.pitch.evaluate(t)
        yaw, dyaw, _ = self.yaw.evaluate(t)
        omega_nb_b = np.stack([droll - dyaw * np.sin(pitch),
                               dpitch * np.cos(roll) + dyaw * np.sin(roll) * np.cos(pitch),
                               -dpitch * np.sin(roll) + dyaw * np.cos(roll) * np.cos(pitch)], -1)
        C_bn = np.swapaxes(frames.C_nb_from_euler(roll, pitch, yaw), -1, -2)
        omega_ie = earth.omega_ie_n(lat)
        omega_en = earth.omega_en_n(lat, h, v)
        f_n = v_dot + np.cross(2.0 * omega_ie + omega_en, v) - earth.gravity_n(lat, h)
        f_ib_b = np.einsum("nij,nj->ni", C_bn, f_n)
        omega_ib_b = omega_nb_b + np.einsum("nij,nj->ni", C_bn, omega_ie + omega_en)
        return omega_ib_b, f_ib_b

    def imu_increments(self, t):
        """Ideal increments over consecutive times t (n+1,) s: (dtheta (n, 3) rad, dv (n, 3) m/s)."""
        t = np.asarray(t, dtype=float)
        nodes, weights = np.polynomial.legendre.leggauss(8)
        half = 0.5 * np.diff(t)
        mid = 0.5 * (t[1:] + t[:-1])
        tq = (mid[:, None] + half[:, None] * nodes[None, :]).ravel()
        omega, f = self.imu_rates(tq)
        w = (half[:, None] * weights[None, :])[..., None]
        n = t.size - 1
        return (omega.reshape(n, 8, 3) * w).sum(1), (f.reshape(n, 8, 3) * w).sum(1)


def glide_approach(touchdown_lla, *, range_m=1000.0, glide_deg=5.0, speed=10.0, heading_deg=0.0,
                   turbulence=True):
    """A straight glide-slope approach ending over the touchdown point at t = range_m / speed.

    touchdown_lla: (3,) lat, lon rad and ellipsoidal h m; range_m: horizontal distance at t = 0;
    glide_deg: glide angle; speed: ground speed m/s; heading_deg: runway heading. With
    turbulence, small attitude oscillations (roll 2 deg at 0.2 Hz, pitch 1 deg at 0.15 Hz,
    yaw 1 deg at 0.1 Hz) excite the attitude states as on a real aircraft. (The flare and the
    wind come with the simulator's full trajectory model.)
    """
    lat0, lon0, h0 = (float(c) for c in touchdown_lla)
    R_N, R_E = earth.radii(lat0)
    psi = np.radians(heading_deg)
    gamma = np.radians(glide_deg)
    duration = range_m / speed
    # along-track position s(t) = speed (t - duration), so s = 0 at touchdown
    north_rate, east_rate = speed * np.cos(psi), speed * np.sin(psi)
    lat = Term(lat0 - north_rate * duration / (R_N + h0), north_rate / (R_N + h0))
    lon = Term(lon0 - east_rate * duration / ((R_E + h0) * np.cos(lat0)),
               east_rate / ((R_E + h0) * np.cos(lat0)))
    h = Term(h0 + range_m * np.tan(gamma), -speed * np.tan(gamma))
    if turbulence:
        roll = Term(0.0, 0.0, ((np.radians(2.0), 0.2, 0.0),))
        pitch = Term(-gamma + np.radians(2.0), 0.0, ((np.radians(1.0), 0.15, 0.7),))
        yaw = Term(psi, 0.0, ((np.radians(1.0), 0.1, 1.3),))
    else:
        roll, pitch, yaw = Term(), Term(-gamma + np.radians(2.0)), Term(psi)
    return Motion(lat, lon, h, roll, pitch, yaw)
