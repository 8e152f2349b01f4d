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
    """Truth motion: lat, lon (rad), ellipsoidal h (m), roll, pitch, yaw (rad).

    Each is a profile with ``evaluate(t) -> (value, first derivative, second derivative, ...)``
    (:class:`Term`, :class:`FlareHeight`, :class:`FlightPathPitch`); the attitude profiles need
    only the value and the first derivative.
    """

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
        lat, dlat = self.lat.evaluate(t)[:2]
        lon, dlon = self.lon.evaluate(t)[:2]
        h, dh = self.h.evaluate(t)[:2]
        R_N, R_E = earth.radii(lat)
        v = np.stack([(R_N + h) * dlat, (R_E + h) * np.cos(lat) * dlon, -dh], -1)
        rpy = np.stack([self.roll.evaluate(t)[0], self.pitch.evaluate(t)[0],
                        self.yaw.evaluate(t)[0]], -1)
        C_nb = frames.C_nb_from_euler(rpy[:, 0], rpy[:, 1], rpy[:, 2])
        return np.stack([lat, lon, h], -1), v, rpy, C_nb

    def imu_rates(self, t):
        """Ideal instantaneous (omega_ib_b (n, 3) rad/s, f_ib_b (n, 3) m/s^2) at times t (n,) s."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        lat, dlat, ddlat = self.lat.evaluate(t)[:3]
        _, dlon, ddlon = self.lon.evaluate(t)[:3]
        h, dh, ddh = self.h.evaluate(t)[:3]
        R_N, R_E = earth.radii(lat)
        dR_N, dR_E = earth.radii_lat_derivatives(lat)
        cl, sl = np.cos(lat), np.sin(lat)
        v = np.stack([(R_N + h) * dlat, (R_E + h) * cl * dlon, -dh], -1)
        v_dot = np.stack([(dR_N * dlat + dh) * dlat + (R_N + h) * ddlat,
                          (dR_E * dlat + dh) * cl * dlon - (R_E + h) * sl * dlat * dlon
                          + (R_E + h) * cl * ddlon,
                          -ddh], -1)
        roll, droll = self.roll.evaluate(t)[:2]
        pitch, dpitch = self.pitch.evaluate(t)[:2]
        yaw, dyaw = self.yaw.evaluate(t)[:2]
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


@dataclasses.dataclass(frozen=True)
class FlareHeight:
    """Ellipsoidal height of a glide, then a flare, touching down at t_td.

    Glide: ``h = h_td + h_flare + sink_glide (t_flare - t)``. Flare: the quintic in
    tau = t - t_flare that leaves the glide with the same height, sink rate and zero vertical
    acceleration and touches down at h_td with sink rate sink_td and zero vertical acceleration,
    over ``2 h_flare / (sink_glide + sink_td)`` seconds (the mean of the two sink rates). Height,
    sink and vertical acceleration are continuous, so the specific force and the pitch rate are
    too (a perfect IMU sees no step). h_td m; sink_glide, sink_td m/s (positive down);
    h_flare m; t_td s.
    """

    h_td: float
    sink_glide: float
    h_flare: float
    sink_td: float
    t_td: float

    def __post_init__(self):
        if not 0.0 < self.sink_td < self.sink_glide:
            raise ValueError(f"need 0 < sink_td ({self.sink_td}) < sink_glide ({self.sink_glide}) m/s")
        if not self.h_flare > 0.0:
            raise ValueError(f"h_flare must be > 0 m, got {self.h_flare}")

    @property
    def flare_duration(self):
        return 2.0 * self.h_flare / (self.sink_glide + self.sink_td)

    def _coefficients(self):
        """a3, a4, a5 of h(tau) = h_td + h_flare - sink_glide tau + a3 tau^3 + a4 tau^4 + a5 tau^5."""
        D = self.flare_duration
        A = np.array([[D**3, D**4, D**5], [3 * D**2, 4 * D**3, 5 * D**4], [6 * D, 12 * D**2, 20 * D**3]])
        rhs = np.array([-self.h_flare + self.sink_glide * D, -self.sink_td + self.sink_glide, 0.0])
        return np.linalg.solve(A, rhs)

    def evaluate(self, t):
        """h and its first three time derivatives at times t (array): m, m/s, m/s^2, m/s^3."""
        t = np.asarray(t, dtype=float)
        a3, a4, a5 = self._coefficients()
        tau = np.maximum(t - (self.t_td - self.flare_duration), 0.0)  # 0 on the glide
        glide = self.h_td + self.h_flare - self.sink_glide * (t - (self.t_td - self.flare_duration))
        h = glide + a3 * tau**3 + a4 * tau**4 + a5 * tau**5
        dh = -self.sink_glide + 3 * a3 * tau**2 + 4 * a4 * tau**3 + 5 * a5 * tau**4
        ddh = 6 * a3 * tau + 12 * a4 * tau**2 + 20 * a5 * tau**3
        dddh = 6 * a3 + 24 * a4 * tau + 60 * a5 * tau**2
        return h, dh, ddh, np.where(tau > 0.0, dddh, 0.0)


@dataclasses.dataclass(frozen=True)
class FlightPathPitch:
    """Pitch = flight-path angle of the height profile at ground speed + angle of attack + turbulence.

    height: a :class:`FlareHeight`; speed m/s; aoa rad; turbulence: a :class:`Term` (rad).
    """

    height: FlareHeight
    speed: float
    aoa: float
    turbulence: Term = Term()

    def evaluate(self, t):
        """(pitch rad, pitch rate rad/s) at times t."""
        _, dh, ddh, _ = self.height.evaluate(t)
        u = dh / self.speed
        x, dx, _ = self.turbulence.evaluate(t)
        return np.arctan(u) + self.aoa + x, (ddh / self.speed) / (1.0 + u * u) + dx


@dataclasses.dataclass(frozen=True)
class ApproachProfile:
    """An approach: ground speed m/s, glide angle deg, flare height m, touchdown sink rate m/s,
    angle of attack deg. The shipped ones are :data:`PROFILES`."""

    speed: float
    glide_deg: float = 5.0
    flare_height_m: float = 5.0
    sink_td_mps: float = 0.3
    aoa_deg: float = 2.0


PROFILES = {
    # the paper: 1000 m in ~100 s
    "paper": ApproachProfile(speed=10.0),
    # a medium fixed-wing UAV, the paper's class: 22 m/s, flare from 8 m to 0.4 m/s at touchdown
    "fixed-wing": ApproachProfile(speed=22.0, flare_height_m=8.0, sink_td_mps=0.4),
}
_TURBULENCE = {"roll": ((np.radians(2.0), 0.2, 0.0),), "pitch": ((np.radians(1.0), 0.15, 0.7),),
               "yaw": ((np.radians(1.0), 0.1, 1.3),)}


def landing_approach(touchdown_lla, profile, *, range_m=1000.0, heading_deg=0.0,
                     wind_ned_mps=(0.0, 0.0), turbulence=True, oscillation=None):
    """Glide slope from range_m (horizontal, to the touchdown point), then flare and touchdown.

    touchdown_lla: (3,) lat, lon rad, ellipsoidal h m: where the wheels touch, the landmark
    frame's origin; profile: :class:`ApproachProfile`; heading_deg: runway (ground-track)
    heading; wind_ned_mps: (north, east) wind, m/s, which crabs the aircraft (yaw = track +
    crab) at constant ground speed (to 1e-4: lat and lon advance at constant rates). Turbulence
    adds small attitude oscillations (roll 2 deg at 0.2 Hz, pitch 1 deg at 0.15 Hz, yaw 1 deg at
    0.1 Hz) so that the attitude states are excited as on a real aircraft. oscillation: None, or
    {"roll"|"pitch"|"yaw": ((amp rad, freq_hz, phase rad), ...)}, sines added to those (the
    randomised world's fast attitude oscillation, :mod:`sitl.world`).
    Returns (Motion, t_td), touchdown at t_td = range_m / speed.
    """
    lat0, lon0, h0 = (float(c) for c in touchdown_lla)
    R_N, R_E = earth.radii(lat0)
    V = profile.speed
    track = np.radians(heading_deg)
    t_td = range_m / V
    north_rate, east_rate = V * np.cos(track), V * np.sin(track)
    lat = Term(lat0 - north_rate * t_td / (R_N + h0), north_rate / (R_N + h0))
    lon_rate = east_rate / ((R_E + h0) * np.cos(lat0))
    lon = Term(lon0 - lon_rate * t_td, lon_rate)
    height = FlareHeight(h0, V * np.tan(np.radians(profile.glide_deg)), profile.flare_height_m,
                         profile.sink_td_mps, t_td)
    crab = float(np.arctan2(east_rate - wind_ned_mps[1], north_rate - wind_ned_mps[0])) - track
    sines = _TURBULENCE if turbulence else {"roll": (), "pitch": (), "yaw": ()}
    if oscillation:
        unknown = set(oscillation) - {"roll", "pitch", "yaw"}
        if unknown:
            raise ValueError(f"oscillation: unknown axes {sorted(unknown)}; use roll, pitch, yaw")
        sines = {k: tuple(v) + tuple(tuple(float(x) for x in s) for s in oscillation.get(k, ()))
                 for k, v in sines.items()}
    motion = Motion(lat, lon, height, roll=Term(0.0, 0.0, sines["roll"]),
                    pitch=FlightPathPitch(height, V, np.radians(profile.aoa_deg), Term(sines=sines["pitch"])),
                    yaw=Term(track + crab, 0.0, sines["yaw"]))
    return motion, t_td
