"""Ideal IMU files for the known-answer runs of ``companion ins``, from first principles.

A body at rest on the rotating Earth at geodetic (lat, lon, h) with attitude C_nb turns with the
Earth and holds itself up against gravity, so its ideal IMU reads (Groves 2nd ed. eqs. 2.123,
5.54 with v = 0)::

    omega_ib_b = C_nb^T [OMEGA_IE cos(lat), 0, -OMEGA_IE sin(lat)]
    f_ib_b     = -C_nb^T g_n(lat, h)

both constant in time, so the increments over (t_{k-1}, t_k] are exactly these times
t_k - t_{k-1}. Cases (the known-answers table, items 1 and 2):

stationary
    lat 55 deg, lon 37 deg, h 150 m, rpy (-5, 10, 110) deg; INIT.yaml is the truth.
schuler
    lat 55 deg, lon 37 deg, h 0 m, level, heading 0; INIT.yaml carries a +0.1 m/s north-velocity
    error while the truth is at rest, which excites the Schuler oscillation.

Files: ``imu.csv`` (header ``t_s,gx,gy,gz,ax,ay,az``; rows at t_k = k / rate_hz, k = 0..N for
rates - the row at t_s = 0 seeds the interval - and k = 1..N for increments) and ``init.yaml``
(t_s = 0). Values are written with ``repr`` so they round-trip exactly.

Truth side: imports only companion.frames and companion.earth.
"""

import dataclasses
import math
import os

import numpy as np
import yaml

from companion import earth, frames

IMU_HEADER = "t_s,gx,gy,gz,ax,ay,az"


@dataclasses.dataclass(frozen=True, slots=True)
class Case:
    """A stationary known-answer case.

    lat_deg, lon_deg, h_m: truth position (h ellipsoidal); rpy_deg: (3,) truth ZYX attitude;
    v_error_ned_mps: (3,) initial velocity error written to INIT.yaml (truth is at rest);
    duration_s: default length of the run.
    """

    lat_deg: float
    lon_deg: float
    h_m: float
    rpy_deg: tuple
    v_error_ned_mps: tuple
    duration_s: float


CASES = {
    "stationary": Case(55.0, 37.0, 150.0, (-5.0, 10.0, 110.0), (0.0, 0.0, 0.0), 3600.0),
    "schuler": Case(55.0, 37.0, 0.0, (0.0, 0.0, 0.0), (0.1, 0.0, 0.0), 3.0 * 3600.0),
}
DEFAULT_RATE_HZ = 10.0


def stationary_imu(lat, h, rpy):
    """Ideal IMU of a body at rest on the rotating Earth.

    Parameters
    ----------
    lat : float
        Geodetic latitude, rad.
    h : float
        Ellipsoidal height, m.
    rpy : (3,) array_like
        ZYX roll, pitch, yaw, rad.

    Returns
    -------
    omega_ib_b : (3,) ndarray
        Angular rate, rad/s, body axes FRD.
    f_ib_b : (3,) ndarray
        Specific force, m/s^2, body axes FRD.
    """
    C_bn = frames.C_nb_from_euler(*rpy).T
    return C_bn @ earth.omega_ie_n(lat), -(C_bn @ earth.gravity_n(lat, h))


def imu_table(case, *, duration_s=None, rate_hz=DEFAULT_RATE_HZ, increments=False):
    """Times and IMU columns of a case.

    Parameters
    ----------
    case : Case
    duration_s : float or None
        Length of the run, s (default: the case's). Rounded down to whole samples.
    rate_hz : float
        Sample rate, Hz.
    increments : bool
        Increments (dtheta rad, dv m/s) instead of rates (rad/s, m/s^2).

    Returns
    -------
    t : (n,) ndarray
        Sample times, s: k / rate_hz for k = 0..N (rates) or 1..N (increments).
    imu : (n, 6) ndarray
        gx, gy, gz, ax, ay, az per row.
    """
    duration_s = case.duration_s if duration_s is None else float(duration_s)
    if not (rate_hz > 0.0 and math.isfinite(rate_hz)):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
    if not (duration_s > 0.0 and math.isfinite(duration_s)):
        raise ValueError(f"duration_s must be a positive number, got {duration_s!r}")
    # 1e-9: a duration that is a whole number of samples up to rounding keeps its last sample
    n = math.floor(duration_s * rate_hz + 1e-9)
    if n < 1:
        raise ValueError(f"duration_s {duration_s} is shorter than one sample at {rate_hz} Hz")
    # k / rate, not k * dt: no accumulated rounding in the times
    t_all = np.arange(n + 1) / rate_hz
    omega, f = stationary_imu(math.radians(case.lat_deg), case.h_m,
                              np.radians(np.asarray(case.rpy_deg, dtype=float)))
    rates = np.concatenate([omega, f])
    if not increments:
        return t_all, np.tile(rates, (n + 1, 1))
    # the intervals of the times exactly as written (repr round-trips), so that the reader's
    # t_k - t_{k-1} is the interval these increments integrate over
    T = np.diff(t_all)
    return t_all[1:], T[:, None] * rates[None, :]


def init_document(case):
    """The INIT.yaml mapping of a case (t_s = 0); plain floats and lists."""
    return {
        "lat_deg": float(case.lat_deg),
        "lon_deg": float(case.lon_deg),
        "h_m": float(case.h_m),
        "v_ned_mps": [float(v) for v in case.v_error_ned_mps],
        "rpy_deg": [float(a) for a in case.rpy_deg],
        "t_s": 0.0,
    }


def write_case(out_dir, name, *, duration_s=None, rate_hz=DEFAULT_RATE_HZ, increments=False):
    """Write ``imu.csv`` and ``init.yaml`` of case ``name`` into out_dir (created if missing).

    Returns (imu_path, init_path). Raises ValueError for an unknown case or bad numbers.
    """
    if name not in CASES:
        raise ValueError(f"unknown case {name!r}; choose one of {', '.join(CASES)}")
    case = CASES[name]
    t, imu = imu_table(case, duration_s=duration_s, rate_hz=rate_hz, increments=increments)
    os.makedirs(out_dir, exist_ok=True)
    imu_path = os.path.join(out_dir, "imu.csv")
    init_path = os.path.join(out_dir, "init.yaml")
    lines = [IMU_HEADER]
    rows = zip(t.tolist(), imu.tolist(), strict=True)
    lines.extend(",".join(map(repr, (ti, *row))) for ti, row in rows)
    with open(imu_path, "w", encoding="utf-8", newline="\n") as f:
        f.write("\n".join(lines) + "\n")
    units = "dtheta rad, dv m/s" if increments else "rad/s, m/s^2"
    truth = (f"truth: at rest at lat {case.lat_deg} deg, lon {case.lon_deg} deg, h {case.h_m} m, "
             f"rpy {list(case.rpy_deg)} deg")
    header = (f"# companion-sitl ideal-imu --case {name}: {len(t)} rows at {rate_hz} Hz ({units})\n"
              f"# {truth}; v_ned_mps is the initial velocity error\n")
    # safe_dump writes floats in round-trip form and YAML-1.1 readable (1.0e-05, not 1e-05)
    body = yaml.safe_dump(init_document(case), sort_keys=False, default_flow_style=None)
    with open(init_path, "w", encoding="utf-8", newline="\n") as f:
        f.write(header + body)
    return imu_path, init_path
