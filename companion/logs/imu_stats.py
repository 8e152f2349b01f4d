"""The IMU of an autopilot log characterised: rates per axis, a stationary segment, its Allan
deviation (noise density, bias instability), vibration and clipping, and the biases the log
implies against the autopilot's own attitude and velocity.

Inputs are :class:`companion.logs.readers.ImuStream` (t (n,) s; gyro_b, accel_b (n, 3): rates
omega_ib_b rad/s and f_ib_b m/s^2, or increments rad and m/s) and the autopilot's Solution.

Allan deviation: the overlapping estimator (IEEE Std 952-1997, annex C; El-Sheimy, Hou & Niu,
"Analysis and modeling of inertial sensors using Allan variance", IEEE TIM 57(1), 2008, eq. 9):
for cluster time tau = m tau0 and the integral theta of the rate,
``avar(tau) = sum_k (theta[k+2m] - 2 theta[k+m] + theta[k])^2 / (2 tau^2 (N - 2m))``.
White noise of root PSD N gives ``adev = N / sqrt(tau)``: the noise density is read off the -1/2
slope at tau = 1 s; the bias instability is the flat bottom, ``B = min adev / 0.664`` (ibid.).
"""

import dataclasses
import math

import numpy as np

G0 = 9.80665  # m/s^2, the standard gravity MAVLink and the autopilots scale by
DEG_H = math.radians(1.0) / 3600.0  # 1 deg/h in rad/s
STILL_WINDOW_S = 1.0  # the stationary test is made over windows this long
STILL_GYRO_SD = 0.05  # rad/s: a window is still when the rate's spread is below this (2.9 deg/s)
STILL_GYRO_MEAN = 0.05  # rad/s (2.9 deg/s): and its mean rate below this
STILL_ACCEL_SD = 0.05  # m/s^2: and |f|'s spread below this
MIN_STILL_S = 10.0  # the shortest stationary segment an Allan deviation is drawn from
BIAS_WINDOW_S = 5.0  # the gyro and accel are compared with the autopilot over windows this long
MAX_BIAS_WINDOWS = 24
VIBRATION_WINDOW_S = 1.0
# ArduPilot's guidance (Measuring Vibration: VIBE): below 30 m/s^2 normally fine, above 60
# always a problem; our metric is its kind: the spread of the accelerometer about its 1-s mean
VIBRATION_ATTENTION = 30.0
VIBRATION_FAIL = 60.0
CLIP_MIN = 3.0 * G0  # a flat top below this is not a sensor range (m/s^2)


@dataclasses.dataclass(frozen=True, slots=True)
class Allan:
    """Overlapping Allan deviation of one sensor's three axes. tau (k,) s; adev (k, 3) (rad/s or
    m/s^2); noise_density (3,) rad/s/sqrt(Hz) or m/s^2/sqrt(Hz) (adev at tau = 1 s of the -1/2
    line); bias_instability (3,) (min adev / 0.664); the segment (t0, t1) s it was read from;
    bound: True when an axis's minimum is at the longest tau (the segment is too short to reach
    the flat bottom: bias_instability is then an upper bound)."""

    tau: np.ndarray
    adev: np.ndarray
    noise_density: np.ndarray
    bias_instability: np.ndarray
    segment: tuple
    bound: bool = False


def rates(imu):
    """(omega_ib_b (n, 3) rad/s, f_ib_b (n, 3) m/s^2) of an ImuStream: increments are divided by
    their interval (row 0 by the median interval)."""
    if not imu.increments:
        return imu.gyro_b, imu.accel_b
    dt = np.diff(imu.t, prepend=np.nan)
    dt[0] = np.median(np.diff(imu.t)) if len(imu.t) > 1 else np.nan
    with np.errstate(invalid="ignore", divide="ignore"):
        dt = np.where(dt > 0, dt, np.nan)[:, None]
        return imu.gyro_b / dt, imu.accel_b / dt


def _windows(t, window_s):
    """Index bounds [(i0, i1)] of consecutive windows of window_s over t (n,)."""
    edges = np.arange(t[0], t[-1] + window_s, window_s)
    idx = np.searchsorted(t, edges)
    return [(int(a), int(b)) for a, b in zip(idx[:-1], idx[1:], strict=True) if b - a >= 3]


def stationary_segments(imu, armed=()):
    """[(t0, t1)] s, longest first, where consecutive STILL_WINDOW_S windows are all still and
    none is inside an armed span of armed [(t0, t1)] (a SITL vehicle's motors add no vibration,
    and its first climb is smooth)."""
    if len(imu.t) < 10:
        return []
    w, f = rates(imu)
    fn = np.linalg.norm(f, axis=1)
    still = []
    for i0, i1 in _windows(imu.t, STILL_WINDOW_S):
        ww = w[i0:i1]
        ok = (np.nanmax(np.nanstd(ww, axis=0)) < STILL_GYRO_SD
              and np.linalg.norm(np.nanmean(ww, axis=0)) < STILL_GYRO_MEAN
              and np.nanstd(fn[i0:i1]) < STILL_ACCEL_SD)
        ok = ok and not any(a <= imu.t[i1 - 1] and imu.t[i0] <= b for a, b in armed)
        still.append((ok, imu.t[i0], imu.t[i1 - 1]))
    runs, start = [], None
    for k, (ok, a, b) in enumerate(still):
        if ok and start is None:
            start = a
        if start is not None and (not ok or k == len(still) - 1):
            runs.append((float(start), float(b if ok else still[k - 1][2])))
            start = None
    # a window at either end of a run may hold the start or the end of a motion: one is dropped
    # from each end that is not the log's own (the bench ULog: 26 -> 13 deg/h/rtHz)
    trimmed = []
    for a, b in runs:
        a2 = a if a <= imu.t[0] else a + STILL_WINDOW_S
        b2 = b if b >= imu.t[-1] else b - STILL_WINDOW_S
        if b2 > a2:
            trimmed.append((float(a2), float(b2)))
    return sorted(trimmed, key=lambda r: r[0] - r[1])


def overlapping_adev(x, tau0, m_values):
    """Overlapping Allan deviation of a rate x (n, k) sampled every tau0 s, for cluster sizes
    m_values (j,) -> (j, k); NaN where 2 m >= n."""
    x = np.asarray(x, dtype=float)
    theta = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)]) * tau0
    n = len(x)
    out = np.full((len(m_values), x.shape[1]), np.nan)
    for j, m in enumerate(m_values):
        if 2 * m >= n:
            continue
        d = theta[2 * m:] - 2.0 * theta[m:-m] + theta[:-2 * m]
        out[j] = np.sqrt(np.sum(d * d, axis=0) / (2.0 * (m * tau0) ** 2 * (n + 1 - 2 * m)))
    return out


def allan(x, tau0, segment=(math.nan, math.nan), per_decade=8):
    """:class:`Allan` of rate samples x (n, 3) every tau0 s (tau up to a tenth of the span)."""
    n = len(x)
    m_max = max(1, n // 10)
    m = np.unique(np.round(np.logspace(0, math.log10(m_max), max(2, int(per_decade *
                                                                         math.log10(max(m_max, 10))))))
                  ).astype(int)
    adev = overlapping_adev(x, tau0, m)
    tau = m * tau0
    # the -1/2 slope: the local slopes within 0.25 of it, else the shortest tau
    logt, loga = np.log10(tau), np.log10(np.maximum(adev, 1e-300))
    nd = np.full(3, np.nan)
    for k in range(adev.shape[1]):
        slope = np.gradient(loga[:, k], logt) if len(tau) > 1 else np.array([-0.5])
        sel = np.abs(slope + 0.5) < 0.25
        sel = sel if sel.any() else np.arange(len(tau)) == 0
        nd[k] = float(np.median(adev[sel, k] * np.sqrt(tau[sel])))
    bound = bool(len(tau) > 1 and np.any(np.nanargmin(adev, axis=0) == len(tau) - 1))
    return Allan(tau, adev, nd, np.nanmin(adev, axis=0) / 0.664, segment, bound)


def allan_of_segment(imu, segment):
    """(gyro Allan, accel Allan) over segment (t0, t1) s of an ImuStream, at its median rate."""
    i0, i1 = np.searchsorted(imu.t, segment)
    w, f = rates(imu)
    tau0 = float(np.median(np.diff(imu.t[i0:i1])))
    return (allan(w[i0:i1], tau0, segment), allan(f[i0:i1] - np.nanmean(f[i0:i1], axis=0), tau0, segment))


def at_rest(imu, segment, g=G0):
    """Means over a stationary segment: dict of gyro_mean (3,) rad/s, accel_mean (3,) m/s^2,
    accel_norm m/s^2 and its difference from g."""
    i0, i1 = np.searchsorted(imu.t, segment)
    w, f = rates(imu)
    fm = np.nanmean(f[i0:i1], axis=0)
    return {"gyro_mean": np.nanmean(w[i0:i1], axis=0), "accel_mean": fm,
            "accel_norm": float(np.linalg.norm(fm)), "accel_norm_minus_g": float(np.linalg.norm(fm) - g)}


def vibration(imu):
    """(t (w,) s, spread (w, 3) m/s^2): per axis, in each VIBRATION_WINDOW_S window, the
    standard deviation of the accelerometer's sample-to-sample change over sqrt 2 (of white
    vibration, its standard deviation; the aircraft's own manoeuvres, slow against the IMU's
    rate, do not count)."""
    _, f = rates(imu)
    df = np.diff(f, axis=0, prepend=f[:1]) / np.sqrt(2.0)
    rows = [(imu.t[i0], *np.nanstd(df[i0 + 1:i1], axis=0)) for i0, i1 in _windows(imu.t, VIBRATION_WINDOW_S)]
    a = np.array(rows, dtype=float).reshape(-1, 4)
    return a[:, 0], a[:, 1:]


def clipping(imu):
    """Per accelerometer axis, the samples at a flat top (a value beyond CLIP_MIN repeated at the
    axis's extreme, to 0.1 %): (3,) int. Rates only; None for increments (a mean over the
    interval hides a flat top)."""
    if imu.increments:
        return None
    out = np.zeros(3, dtype=int)
    for k in range(3):
        a = np.abs(imu.accel_b[:, k])
        top = float(np.nanmax(a)) if len(a) else 0.0
        if top >= CLIP_MIN:
            n = int(np.sum(a >= top * 0.999))
            out[k] = n if n >= 3 else 0
    return out


def _q_conj(q):
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _q_mul(p, q):
    pw, px, py, pz = p.T
    qw, qx, qy, qz = q.T
    return np.stack([pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw], -1)


def _rotvec(q):
    q = q * np.where(q[:, :1] < 0, -1.0, 1.0)
    s = np.linalg.norm(q[:, 1:], axis=1)
    k = np.where(s < 1e-9, 2.0, 2.0 * np.arctan2(s, q[:, 0]) / np.maximum(s, 1e-300))
    return q[:, 1:] * k[:, None]


def _interp_q(t, tq, q):
    """q (n, 4) on t, normalised linear interpolation at tq (m,) (short steps only)."""
    out = np.column_stack([np.interp(tq, t, q[:, j]) for j in range(4)])
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def implied_biases(imu, solution, g=G0, window_s=BIAS_WINDOW_S):
    """The IMU's error against the autopilot's attitude (and velocity, where logged), over
    consecutive window_s windows: the gyro integrated over each window against the attitude's own
    change gives the gyro bias the autopilot took out; the specific force rotated into NED
    against the velocity's change and gravity gives the accelerometer's (in NED). Each is the
    median over the windows: dict gyro_b (3,) rad/s, accel_n (3,) m/s^2 or None, windows (count);
    None without an attitude. The autopilot's own attitude error is in it: an upper bound."""
    att = solution.attitude
    if att is None or len(imu.t) < 10:
        return None
    w, f = rates(imu)
    t = imu.t
    dt = np.diff(t, prepend=t[0])
    lo, hi = max(t[0], att.t[0]), min(t[-1], att.t[-1])
    gyro_rows, accel_rows = [], []
    vel = solution.velocity
    edges = np.arange(lo, hi - window_s + 1e-9, window_s)
    if len(edges) > MAX_BIAS_WINDOWS:  # a long log: windows spread over it (the loop is per sample)
        edges = edges[np.linspace(0, len(edges) - 1, MAX_BIAS_WINDOWS).round().astype(int)]
    for a in edges:
        b = a + window_s
        i0, i1 = np.searchsorted(t, [a, b])
        if i1 - i0 < 10 or np.max(np.diff(att.t[(att.t >= a - 1) & (att.t <= b + 1)]), initial=0) > 1.0:
            continue
        q = _interp_q(att.t, t[i0 - 1:i1] if i0 > 0 else t[i0:i1], att.values)
        steps = (w[i0:i1] * dt[i0:i1, None])
        if i0 == 0:
            steps, q = steps[1:], q
        # the gyro's attitude change, step by step, in body axes
        chain = _chain(steps.tolist())
        span = float(np.sum(dt[i0:i1])) if i0 > 0 else float(np.sum(dt[i0 + 1:i1]))
        rel = _q_mul(_q_conj(q[:1]), q[-1:])  # the autopilot's attitude change
        gyro_rows.append(_rotvec(_q_mul(_q_conj(rel), chain))[0] / span)
        if vel is not None and vel.t[0] <= a and vel.t[-1] >= b:
            C = _C_from_q_stack(q[1:])
            fn = np.einsum("nij,nj->ni", C, f[i0:i1] if i0 > 0 else f[i0 + 1:i1])
            ds = dt[i0:i1] if i0 > 0 else dt[i0 + 1:i1]
            dv = np.array([np.interp(b, vel.t, vel.values[:, j]) - np.interp(a, vel.t, vel.values[:, j])
                           for j in range(3)])
            accel_rows.append((np.sum(fn * ds[:, None], axis=0) - dv) / span + np.array([0.0, 0.0, g]))
    if not gyro_rows:
        return None
    return {"gyro_b": np.median(np.array(gyro_rows), axis=0),
            "accel_n": np.median(np.array(accel_rows), axis=0) if accel_rows else None,
            "windows": len(gyro_rows)}


def _chain(steps):
    """The product of the rotations of the rotation vectors steps [[x, y, z]] (rad), in order:
    (1, 4) scalar first. Float code: a numpy call per sample costs ~20 us."""
    w, x, y, z = 1.0, 0.0, 0.0, 0.0
    for px, py, pz in steps:
        ang = math.sqrt(px * px + py * py + pz * pz)
        k = 0.5 if ang < 1e-8 else math.sin(0.5 * ang) / ang
        c, bx, by, bz = math.cos(0.5 * ang), k * px, k * py, k * pz
        w, x, y, z = (w * c - x * bx - y * by - z * bz, w * bx + x * c + y * bz - z * by,
                      w * by - x * bz + y * c + z * bx, w * bz + x * by - y * bx + z * c)
    return np.array([[w, x, y, z]])


def _C_from_q_stack(q):
    w, x, y, z = q.T
    return np.stack([np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1)],
                    -2)


def characterise(log):
    """The IMU's characterisation (dict): still (t0, t1) s or None, rest, gyro_allan, accel_allan
    (Allan) at rest; implied biases against the autopilot; vibration (t, (w, 3)) and
    its maximum with its source; clipping count and source; gyro_bias_dph and accel_bias_mps2 as
    (value, how measured)."""
    imu = log.imu
    st = {"still": None, "rest": None, "gyro_allan": None, "accel_allan": None}
    armed = [(m.t, log.modes[i + 1].t if i + 1 < len(log.modes) else float(imu.t[-1]))
             for i, m in enumerate(log.modes) if m.armed]
    segments = stationary_segments(imu, armed)
    if segments and segments[0][1] - segments[0][0] >= MIN_STILL_S:
        st["still"] = segments[0]
        st["gyro_allan"], st["accel_allan"] = allan_of_segment(imu, segments[0])
        st["rest"] = at_rest(imu, segments[0])
    st["implied"] = implied_biases(imu, log.solution)
    st["reference_is_truth"] = log.format == "ansfl"
    vt, vib = vibration(imu)
    st["vibration"] = (vt, vib)
    x = log.extra
    logged = next(((k, ax) for k, ax in (("VIBE", ("VibeX", "VibeY", "VibeZ")),
                                         ("VIBRATION", ("vibration_x", "vibration_y", "vibration_z")))
                   if k in x and all(a in x[k] for a in ax)), None)
    if logged is not None:
        st["vibration_max"] = float(max(np.nanmax(x[logged[0]][a]) for a in logged[1]))
        st["vibration_source"] = f"the autopilot's {logged[0]}, max"
    elif len(vib):
        st["vibration_max"] = float(np.nanmax(vib))
        st["vibration_source"] = "spread of the sample-to-sample change in 1 s, max"
    clip_fields = next(((k, ax) for k, ax in (("VIBE", ("Clip0", "Clip1", "Clip2")),
                                              ("VIBRATION", ("clipping_0", "clipping_1", "clipping_2")),
                                              ("vehicle_imu_status", tuple(f"accel_clipping[{k}]"
                                                                           for k in range(3))))
                        if k in x and all(a in x[k] for a in ax)), None)
    if clip_fields is not None:
        k, ax = clip_fields
        st["clipping"] = int(sum(np.nanmax(x[k][a]) - np.nanmin(x[k][a]) for a in ax))
        st["clipping_source"] = f"the autopilot's {k} counters"
    else:
        flat = clipping(imu)
        if flat is not None:
            st["clipping"], st["clipping_source"] = int(flat.sum()), "flat tops at the extremes"
    if st["rest"] is not None:
        a, b = st["still"]
        st["gyro_bias_dph"] = (float(np.max(np.abs(st["rest"]["gyro_mean"]))) / DEG_H,
                               f"largest axis, mean at rest over {a:.0f}-{b:.0f} s")
        st["accel_bias_mps2"] = (abs(st["rest"]["accel_norm_minus_g"]), "norm of f minus 9.80665, at rest")
    elif st["implied"] is not None:
        imp = st["implied"]
        whose = "the RTK reference's" if log.format == "ansfl" else "the autopilot's"
        st["bias_windows"] = imp["windows"]
        st["gyro_bias_dph"] = (float(np.max(np.abs(imp["gyro_b"]))) / DEG_H,
                               f"largest axis, against {whose} attitude over {imp['windows']} "
                               f"windows of {BIAS_WINDOW_S:g} s")
        if imp["accel_n"] is not None:
            st["accel_bias_mps2"] = (float(np.max(np.abs(imp["accel_n"]))),
                                     f"largest NED axis, against {whose} velocity and attitude")
    return st
