"""Navigation-core benchmark: companion's mechanisation and filter against pyins, same run.

One trajectory for everything: 100 s at 200 Hz of gentle sine motion about lat 55 deg,
lon 37 deg, h 150 m (descending), with roll, pitch and yaw all oscillating, built by
:class:`sitl.trajectory.Motion` (exact increments by Gauss-Legendre quadrature, exact rates,
closed-form truth, all with companion's WGS-84 earth model).

Work timed, ours then pyins (PyPI ``python-ins``), all on one core of this machine:

(a) mechanisation alone: ``Strapdown.push_increments`` (and ``push_rates``) one sample per call;
    pyins ``Integrator.integrate`` with one increment row per call, and with all rows at once;
(b) mechanisation plus covariance propagation every 0.1 s: ``Estimator.on_imu``;
    pyins ``run_feedback_filter`` with no measurements;
(c) the full filter with position + attitude fixes at 10 Hz (the paper's Table 1 sigma at
    ``FIX_RANGE_M``), IMU with a seeded bias and white noise: ``Estimator.on_imu`` +
    ``on_pose_fix``; pyins ``run_feedback_filter`` with ``Position`` and an Euler-angle
    measurement (pyins ships none; :class:`PyinsEulerAttitude` below).

Timing: ``time.perf_counter_ns`` with the garbage collector off inside timed regions, one
BLAS thread unless the environment says otherwise (see the note at the imports).
"per call" = median over the samples of one run of the per-call times; "per run" = median
over ``REPEATS`` whole runs of (run time / samples). Samples are handed over as Python floats
(as the daemon gets them from MAVLink), fixes are built before the clock starts.
pyins's coning/sculling preprocessing (``compute_increments_from_imu``) is a separate row;
ours is inside ``push_increments``. numba is warmed up before anything is timed.

Accuracy: both mechanisations on the ideal data, max over 100 s of the position error norm
(m, curvilinear NED), velocity error norm (m/s) and attitude error angle (deg). The truth uses
companion's gravity model; pyins has its own (no north component, first-order height term),
so part of its error is model mismatch, not algorithm.

(d) the estimator's pieces (``--estimator`` runs only this part, without pyins): per-call
    medians of ``on_imu`` without a covariance step (against the mechanisation alone), of the
    covariance step (F, Van Loan, propagation; Van Loan against scipy.linalg.expm of the 30 x 30
    block, the former way and pyins's), of a fix offered on time and of the same fixes offered
    ``LATE_SAMPLES`` samples late (the delayed-fusion horizon: back to the record at the fix,
    the update, the samples after it again).

Nothing here asserts on speed; it prints figures. Run from the repo root::

    python benchmarks/bench_navigation.py [--profile] [--estimator]
"""

import os

# One BLAS/OpenMP thread, set before numpy loads: on this 2-core machine, with the other core
# busy, threaded OpenBLAS made scipy's expm of a 30 x 30 Van Loan block (pyins's covariance
# step) ~200x slower (8 ms against 40 us). Set the variable in the environment to measure
# another setting, e.g. OPENBLAS_NUM_THREADS=2.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import gc  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import pstats  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

try:  # the [bench] extra: the comparison with pyins; --estimator needs none of it
    import numba
    import pandas as pd
    import pyins
    import pyins.earth
    import pyins.filters
    import pyins.inertial_sensor
    import pyins.measurements
    import pyins.strapdown
    import pyins.util
except ImportError:
    pyins = None

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # tests' helpers

from companion import earth, eskf, frames  # noqa: E402
from companion.eskf import ImuNoise  # noqa: E402
from companion.estimator import Estimator, FilterConfig  # noqa: E402
from companion.reasons import Reason  # noqa: E402
from companion.strapdown import NavState, Strapdown  # noqa: E402
from companion.vision import PoseFix  # noqa: E402
from companion.photogrammetry.pose import table1_sd as ps_sd  # noqa: E402
from sitl.trajectory import Motion, Term  # noqa: E402
from tests.unit.test_eskf import van_loan_expm  # noqa: E402  (the reference: scipy's expm of the block)

RATE_HZ = 200
DURATION = 100.0  # s
FIX_EVERY = 20  # IMU samples between fixes: 10 Hz
FIX_RANGE_M = 100.0  # range at which the paper's Table 1 sigma are taken
SEED = 20261213
REPEATS = 5  # whole runs for the "per run" figures
PYINS_FILTER_REPEATS = 1  # one pyins filter run takes 6-30 s; keeps the script under 3 min
LATE_SAMPLES = 10  # (d): the late fixes come 50 ms after their sample, as the camera's do
TARGET_B_US = 15.0  # issue targets, per IMU sample, on the 2-core companion machine
TARGET_C_US = 25.0

LAT0, LON0, H0 = math.radians(55.0), math.radians(37.0), 150.0

# the IMU of run (c) and the filter's belief about it (the same numbers: a matched filter)
IMU_NOISE = ImuNoise(gyro_noise_psd=math.radians(0.2) / 60.0,  # 0.2 deg/sqrt(h) ARW
                     accel_noise_psd=0.002,  # m/s^2/sqrt(Hz), i.e. 0.12 m/s/sqrt(h) VRW
                     gyro_bias_sd=math.radians(20.0) / 3600.0,  # 20 deg/h
                     accel_bias_sd=0.02)  # m/s^2
POS_SD, VEL_SD, LEVEL_SD_DEG, HEADING_SD_DEG = 10.0, 1.0, 1.0, 5.0  # initial one-sigma


# -- the shared data ---------------------------------------------------------------------------

def make_motion():
    """The benchmark trajectory: ~9 m/s over ground, descending 0.5 m/s, all axes oscillating."""
    R_N, R_E = earth.radii(LAT0)
    north = 1.0 / (R_N + H0)  # rad of latitude per metre
    east = 1.0 / ((R_E + H0) * math.cos(LAT0))
    deg = math.radians
    return Motion(
        lat=Term(LAT0, 8.0 * north, ((60.0 * north, 0.013, 0.3),)),
        lon=Term(LON0, 4.0 * east, ((40.0 * east, 0.021, 1.1),)),
        h=Term(H0, -0.5, ((5.0, 0.05, 0.0),)),
        roll=Term(0.0, 0.0, ((deg(8.0), 0.23, 0.0), (deg(2.0), 0.9, 0.5))),
        pitch=Term(deg(2.0), 0.0, ((deg(5.0), 0.17, 1.0),)),
        yaw=Term(deg(30.0), deg(0.5), ((deg(15.0), 0.07, 2.0),)),
    )


def make_data():
    """Times, ideal IMU (increments and rates), truth and the noisy run-(c) inputs, seeded."""
    motion = make_motion()
    n = int(round(DURATION * RATE_HZ))
    t = np.arange(n + 1) / RATE_HZ
    dtheta, dv = motion.imu_increments(t)
    omega, f = motion.imu_rates(t)
    lla, v_eb_n, rpy, C_nb = motion.truth(t)

    rng = np.random.default_rng(SEED)
    T = np.diff(t)[:, None]
    gyro_bias_b = IMU_NOISE.gyro_bias_sd * rng.standard_normal(3)
    accel_bias_b = IMU_NOISE.accel_bias_sd * rng.standard_normal(3)
    dtheta_noisy = (dtheta + gyro_bias_b * T
                    + IMU_NOISE.gyro_noise_psd * np.sqrt(T) * rng.standard_normal((n, 3)))
    dv_noisy = (dv + accel_bias_b * T
                + IMU_NOISE.accel_noise_psd * np.sqrt(T) * rng.standard_normal((n, 3)))

    # fixes at samples FIX_EVERY, 2 FIX_EVERY, ...: truth plus Table 1 noise
    h_sd, v_sd, roll_sd, pitch_sd, yaw_sd = (float(s) for s in ps_sd(FIX_RANGE_M))
    k_fix = np.arange(FIX_EVERY, n + 1, FIX_EVERY)
    R_N, R_E = earth.radii(lla[k_fix, 0])
    d_n = h_sd * rng.standard_normal((k_fix.size, 2))
    lla_fix = lla[k_fix].copy()
    lla_fix[:, 0] += d_n[:, 0] / (R_N + lla_fix[:, 2])
    lla_fix[:, 1] += d_n[:, 1] / ((R_E + lla_fix[:, 2]) * np.cos(lla_fix[:, 0]))
    lla_fix[:, 2] += v_sd * rng.standard_normal(k_fix.size)
    rpy_sd = np.array([roll_sd, pitch_sd, yaw_sd])
    rpy_fix = rpy[k_fix] + rpy_sd * rng.standard_normal((k_fix.size, 3))
    return dict(motion=motion, n=n, t=t, dtheta=dtheta, dv=dv, omega=omega, f=f, lla=lla,
                v_eb_n=v_eb_n, rpy=rpy, C_nb=C_nb, dtheta_noisy=dtheta_noisy, dv_noisy=dv_noisy,
                gyro_bias_b=gyro_bias_b, accel_bias_b=accel_bias_b, k_fix=k_fix, lla_fix=lla_fix,
                rpy_fix=rpy_fix, pos_cov_n=np.diag([h_sd**2, h_sd**2, v_sd**2]),
                rpy_cov=np.diag([roll_sd**2, pitch_sd**2, yaw_sd**2]),
                cov=np.diag([h_sd, h_sd, v_sd, roll_sd, pitch_sd, yaw_sd]) ** 2)


def initial_nav(d):
    return NavState(float(d["t"][0]), *(float(x) for x in d["lla"][0]), d["v_eb_n"][0].copy(),
                    frames.q_from_C(d["C_nb"][0]))


def filter_config():
    return FilterConfig(imu_noise=IMU_NOISE, pos_sd=POS_SD, vel_sd=VEL_SD,
                        level_sd=math.radians(LEVEL_SD_DEG),
                        heading_sd=math.radians(HEADING_SD_DEG))


def sample_lists(d):
    """Per-sample argument tuples as Python floats: increments (ideal, noisy) and rates."""
    t = d["t"]
    inc = np.column_stack([t[1:], d["dtheta"], d["dv"]]).tolist()
    inc_noisy = np.column_stack([t[1:], d["dtheta_noisy"], d["dv_noisy"]]).tolist()
    rates = np.column_stack([t, d["omega"], d["f"]]).tolist()
    return inc, inc_noisy, rates


def pose_fixes(d):
    """fix_at[k] is the PoseFix offered after increment k (ending at t[k + 1]), else None."""
    fix_at = [None] * d["n"]
    for j, k in enumerate(d["k_fix"]):
        C = frames.C_nb_from_euler(*d["rpy_fix"][j])
        fix_at[k - 1] = PoseFix(float(d["t"][k]), *(float(x) for x in d["lla_fix"][j]),
                                frames.q_from_C(C), d["cov"])
    return fix_at


# -- errors against the truth --------------------------------------------------------------------

def max_errors(lla, v_eb_n, C_nb, d):
    """Max over the run of |dr_n| m, |dv_n| m/s and the attitude error angle (deg).

    lla (n+1, 3) rad, rad, m; v_eb_n (n+1, 3) m/s; C_nb (n+1, 3, 3); all at d["t"].
    """
    return tuple(float(np.max(e)) for e in error_norms(lla, v_eb_n, C_nb, d, slice(None)))


def error_norms(lla, v_eb_n, C_nb, d, rows):
    """Per-epoch error norms (position m, velocity m/s, attitude deg) at truth rows ``rows``."""
    lla_true, v_true, C_true = d["lla"][rows], d["v_eb_n"][rows], d["C_nb"][rows]
    R_N, R_E = earth.radii(lla_true[:, 0])
    dr_n = np.column_stack([(R_N + lla_true[:, 2]) * (lla[:, 0] - lla_true[:, 0]),
                            (R_E + lla_true[:, 2]) * np.cos(lla_true[:, 0])
                            * (lla[:, 1] - lla_true[:, 1]),
                            -(lla[:, 2] - lla_true[:, 2])])
    C_err = np.einsum("nij,nkj->nik", C_nb, C_true)
    s = 0.5 * np.column_stack([C_err[:, 2, 1] - C_err[:, 1, 2], C_err[:, 0, 2] - C_err[:, 2, 0],
                               C_err[:, 1, 0] - C_err[:, 0, 1]])
    c = 0.5 * (np.trace(C_err, axis1=1, axis2=2) - 1.0)
    angle = np.degrees(np.arctan2(np.linalg.norm(s, axis=1), c))
    return (np.linalg.norm(dr_n, axis=1), np.linalg.norm(v_eb_n - v_true, axis=1), angle)


def strapdown_record(sd):
    return (sd.lat, sd.lon, sd.h, sd.vn, sd.ve, sd.vd, sd.q0, sd.q1, sd.q2, sd.q3)


def records_to_arrays(rec):
    """Strapdown records (m, 10) -> (lla (m, 3), v_eb_n (m, 3), C_nb (m, 3, 3))."""
    rec = np.asarray(rec)
    q0, q1, q2, q3 = rec[:, 6], rec[:, 7], rec[:, 8], rec[:, 9]
    C = np.stack([np.stack([q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3, 2 * (q1 * q2 - q0 * q3),
                            2 * (q1 * q3 + q0 * q2)], -1),
                  np.stack([2 * (q1 * q2 + q0 * q3), q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3,
                            2 * (q2 * q3 - q0 * q1)], -1),
                  np.stack([2 * (q1 * q3 - q0 * q2), 2 * (q2 * q3 + q0 * q1),
                            q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3], -1)], -2)
    return rec[:, 0:3], rec[:, 3:6], C


def pyins_to_arrays(trajectory):
    """A pyins Trajectory (degrees) -> (lla rad, rad, m; v_eb_n; C_nb), as numpy arrays."""
    lla = trajectory[pyins.util.LLA_COLS].to_numpy().copy()
    lla[:, :2] = np.radians(lla[:, :2])
    rph = np.radians(trajectory[pyins.util.RPH_COLS].to_numpy())
    C = frames.C_nb_from_euler(rph[:, 0], rph[:, 1], rph[:, 2])
    return lla, trajectory[pyins.util.VEL_COLS].to_numpy(), C


# -- timing helpers ------------------------------------------------------------------------------

def per_run_us(setup, run, n, repeats):
    """Median over ``repeats`` whole runs of (wall time of run(setup()) / n), in us.

    setup() is not timed (object construction); returns (median us, the last run's result).
    The spread of the last call's runs, (min, max) us, is left in ``per_run_us.spread``.
    """
    per = []
    result = None
    for _ in range(repeats):
        obj = setup()
        gc.collect()
        gc.disable()
        try:
            t0 = time.perf_counter_ns()
            result = run(obj)
            per.append((time.perf_counter_ns() - t0) / n / 1e3)
        finally:
            gc.enable()
    per_run_us.spread = (min(per), max(per))
    return statistics.median(per), result


# -- ours ------------------------------------------------------------------------------------------

def feed(push, samples):
    for s in samples:
        push(*s)


def push_of(sd):
    return sd.push_increments if sd.increments else sd.push_rates


def per_call_ns(fn, arg_tuples):
    """Per-call ns of fn(*args) for each args in arg_tuples, one run, in order."""
    ns = np.empty(len(arg_tuples))
    clock = time.perf_counter_ns
    gc.collect()
    gc.disable()
    try:
        for i, args in enumerate(arg_tuples):
            t0 = clock()
            fn(*args)
            ns[i] = clock() - t0
    finally:
        gc.enable()
    return ns


def ours_accuracy(nav, samples, *, increments):
    sd = Strapdown(nav, increments=increments)
    push = push_of(sd)
    rec = [strapdown_record(sd)]
    for s in samples:
        push(*s)
        rec.append(strapdown_record(sd))
    if not increments:
        rec = rec[1:]  # the first rate sample, at the initial time, only seeds the interval
    return records_to_arrays(rec)


def new_estimator(nav):
    return Estimator(nav, filter_config(), increments=True)


def ours_filter(est, samples, fix_at):
    """Feed one sample per on_imu call and each fix right after its sample; est changes in place."""
    on_imu, on_pose_fix = est.on_imu, est.on_pose_fix
    for s, fix in zip(samples, fix_at, strict=True):
        on_imu(*s)
        if fix is not None:
            on_pose_fix(fix)
    return est


def ours_filter_breakdown(est, samples, fix_at):
    """Per-call ns, one run: on_imu without / with a covariance propagation (P replaced), and
    on_pose_fix after a propagating on_imu (update only) / otherwise (it propagates first).
    Also the Strapdown record at each fix."""
    clock = time.perf_counter_ns
    plain, propagating, fix_only, fix_propagating, rec = [], [], [], [], []
    gc.collect()
    gc.disable()
    try:
        for s, fix in zip(samples, fix_at, strict=True):
            P = est.P
            t0 = clock()
            est.on_imu(*s)
            dt = clock() - t0
            propagated = est.P is not P
            (propagating if propagated else plain).append(dt)
            if fix is not None:
                t0 = clock()
                est.on_pose_fix(fix)
                (fix_only if propagated else fix_propagating).append(clock() - t0)
                rec.append(strapdown_record(est.sins))
    finally:
        gc.enable()
    return dict(plain=np.array(plain), propagating=np.array(propagating),
                fix_only=np.array(fix_only), fix_propagating=np.array(fix_propagating), rec=rec)


# -- pyins -----------------------------------------------------------------------------------------

class PyinsEulerAttitude(pyins.measurements.Measurement if pyins else object):
    """Roll, pitch, heading fix for pyins (deg), which ships no attitude measurement.

    z = INS minus fix Euler angles (wrapped to +-180 deg); H maps pyins's internal attitude
    error states to Euler-angle errors (the rows of its own ``transform_to_output``).
    data: DataFrame indexed by time with columns roll, pitch, heading (deg); sd_deg (3,).
    """

    def __init__(self, data, sd_deg):
        super().__init__(data[pyins.util.RPH_COLS])
        self.R = np.diag(np.asarray(sd_deg, dtype=float) ** 2)

    def compute_matrices(self, time, pva, error_model):
        if time not in self.data.index:
            return None
        z = pyins.util.to_180_range(pva[pyins.util.RPH_COLS].to_numpy(dtype=float)
                                    - self.data.loc[time].to_numpy(dtype=float))
        H = error_model.transform_to_output(pva)[error_model.DRPH]
        return z, H, self.R


def pyins_initial_pva(d):
    lla = d["lla"][0]
    values = np.hstack([np.degrees(lla[:2]), lla[2], d["v_eb_n"][0], np.degrees(d["rpy"][0])])
    return pd.Series(values, index=pyins.util.TRAJECTORY_COLS, name=float(d["t"][0]))


def pyins_imu(t, gyro, accel):
    """pyins Imu DataFrame indexed by t (n+1,) s; gyro, accel (n+1, 3)."""
    return pd.DataFrame(np.hstack([gyro, accel]), index=pd.Index(t, name="time"),
                        columns=pyins.util.GYRO_COLS + pyins.util.ACCEL_COLS)


def pyins_increments(d, dtheta, dv):
    """pyins Increments from our increments (n, 3): a zero 'before' row, so that the first
    increment has no coning/sculling predecessor, as in ours."""
    imu = pyins_imu(d["t"], np.vstack([np.zeros(3), dtheta]), np.vstack([np.zeros(3), dv]))
    return pyins.strapdown.compute_increments_from_imu(imu, "increment")


def pyins_filter(d, increments, measurements):
    gyro_model = pyins.inertial_sensor.EstimationModel(bias_sd=IMU_NOISE.gyro_bias_sd,
                                                       noise=IMU_NOISE.gyro_noise_psd)
    accel_model = pyins.inertial_sensor.EstimationModel(bias_sd=IMU_NOISE.accel_bias_sd,
                                                        noise=IMU_NOISE.accel_noise_psd)
    return pyins.filters.run_feedback_filter(
        pyins_initial_pva(d), POS_SD, VEL_SD, LEVEL_SD_DEG, HEADING_SD_DEG, increments,
        gyro_model=gyro_model, accel_model=accel_model, measurements=measurements,
        time_step=0.1)


def pyins_measurements(d):
    t_fix = d["t"][d["k_fix"]]
    lla = d["lla_fix"].copy()
    lla[:, :2] = np.degrees(lla[:, :2])
    position = pyins.measurements.Position(
        pd.DataFrame(lla, index=t_fix, columns=pyins.util.LLA_COLS), 1.0)
    position.R = d["pos_cov_n"].copy()  # Position takes one sd; ours differs per axis
    attitude = PyinsEulerAttitude(
        pd.DataFrame(np.degrees(d["rpy_fix"]), index=t_fix, columns=pyins.util.RPH_COLS),
        np.degrees(np.sqrt(np.diag(d["rpy_cov"]))))
    return [position, attitude]


# -- (d) the estimator's pieces -------------------------------------------------------------------

def per_call_us(fn, repeats=2000):
    """Median us of fn() over ``repeats`` calls (gc off)."""
    ns = per_call_ns(fn, [()] * repeats)
    return float(np.median(ns)) / 1e3


def estimator_section(nav, samples, fix_at):
    """Per-call medians (us) of the estimator's pieces; prints a table, returns the figures."""
    # the mechanisation alone and on_imu's samples without a covariance step, one run each
    mech = np.median(per_call_ns(Strapdown(nav, increments=True).push_increments, samples)) / 1e3
    on_time = ours_filter_breakdown(new_estimator(nav), samples, fix_at)
    # the same fixes LATE_SAMPLES samples late
    est = new_estimator(nav)
    late_ns, late_results = [], []
    clock = time.perf_counter_ns
    gc.collect()
    gc.disable()
    try:
        for k, s in enumerate(samples):
            est.on_imu(*s)
            fix = fix_at[k - LATE_SAMPLES] if k >= LATE_SAMPLES else None
            if fix is not None:
                t0 = clock()
                late_results.append(est.on_pose_fix(fix))
                late_ns.append(clock() - t0)
    finally:
        gc.enable()
    late = np.median(late_ns) / 1e3
    fixes_on_time = np.concatenate([on_time["fix_only"], on_time["fix_propagating"]])
    # the covariance step's parts at a state of the run
    s = est.sins
    noise = est.config.imu_noise
    f_n, C = np.array([0.3, -0.2, -9.8]), s.state().C_nb
    F = eskf.F_matrix(s.lat, s.h, (s.vn, s.ve, s.vd), f_n, C)
    q, Q = noise.Q_diagonal(), noise.Q()
    Phi, Qd = eskf.van_loan(F, q, 0.1)
    t_F = per_call_us(lambda: eskf.F_matrix(s.lat, s.h, (s.vn, s.ve, s.vd), f_n, C))
    t_vl = per_call_us(lambda: eskf.van_loan(F, q, 0.1))
    t_expm = per_call_us(lambda: van_loan_expm(F, Q, 0.1), 500)
    t_prop = per_call_us(lambda: eskf.propagate(est.P, Phi, Qd))
    step = np.median(on_time["propagating"]) / 1e3
    plain = np.median(on_time["plain"]) / 1e3
    rows = [
        ("mechanisation, push_increments", mech, None, ""),
        ("on_imu, no covariance step", plain, mech, "/ the mechanisation alone (the record "
         "for the delayed fusion, the step's bookkeeping)"),
        ("on_imu with a covariance step", step, plain, "/ on_imu without"),
        ("  F_matrix", t_F, None, ""),
        ("  van_loan (truncated series)", t_vl, t_expm, "/ scipy expm of the 30 x 30 block "
         f"({t_expm:.0f} us)"),
        ("  propagate", t_prop, None, ""),
        ("on_pose_fix on time", float(np.median(fixes_on_time)) / 1e3, None,
         f"{fixes_on_time.size} fixes, right after their sample"),
        (f"on_pose_fix {LATE_SAMPLES} samples late", late, float(np.median(fixes_on_time)) / 1e3,
         f"/ on time; {sum(r.accepted for r in late_results)} of {len(late_results)} accepted"),
    ]
    print()
    print("(d) ESTIMATOR PIECES, us per call (median; gc off, one core); the ratio is to what "
          "the last column names")
    print(f"{'piece':<40}{'us':>10}{'ratio':>10}  against")
    for label, us, base, note in rows:
        ratio = f"{us / base:10.2f}" if base else f"{'-':>10}"
        print(f"{label:<40}{us:10.2f}{ratio}  {note}")
    return dict(rows=rows)


# -- main ------------------------------------------------------------------------------------------

def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", action="store_true",
                        help="also print a cProfile of our full filter (c)")
    parser.add_argument("--estimator", action="store_true",
                        help="only (d), the estimator's pieces (needs no pyins)")
    args = parser.parse_args(argv)
    wall0 = time.perf_counter()
    if args.estimator or pyins is None:
        if not args.estimator:
            print("pyins (the [bench] extra) is not installed: (d) only")
        d = make_data()
        nav = initial_nav(d)
        _, inc_noisy, _ = sample_lists(d)
        fix_at = pose_fixes(d)
        ours_filter(new_estimator(nav), inc_noisy[:400], fix_at[:400])  # warm-up
        print(f"bench_navigation (d): python {platform.python_version()}, numpy {np.__version__}, "
              f"{os.cpu_count()} cpus, load avg " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
        estimator_section(nav, inc_noisy, fix_at)
        print(f"total wall time {time.perf_counter() - wall0:.0f} s")
        return 0

    print(f"bench_navigation: companion vs pyins {pyins.__version__} (python-ins)")
    print(f"  python {platform.python_version()}, numpy {np.__version__}, pandas {pd.__version__}, "
          f"numba {numba.__version__}, {platform.machine()}, {os.cpu_count()} cpus, "
          f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS')}, load avg "
          + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    d = make_data()
    n = d["n"]
    nav = initial_nav(d)
    inc, inc_noisy, rates = sample_lists(d)
    fix_at = pose_fixes(d)
    no_fix = [None] * n
    h_sd, v_sd = math.sqrt(d["pos_cov_n"][0, 0]), math.sqrt(d["pos_cov_n"][2, 2])
    print(f"  trajectory {DURATION:.0f} s at {RATE_HZ} Hz = {n} samples; {len(d['k_fix'])} fixes "
          f"at {RATE_HZ / FIX_EVERY:.0f} Hz, Table 1 sigma at {FIX_RANGE_M:.0f} m: horizontal "
          f"{h_sd:.2f} m, height {v_sd:.2f} m, rpy "
          + "/".join(f"{s:.3f}" for s in np.degrees(np.sqrt(np.diag(d["rpy_cov"])))) + " deg")
    print("  run (c) IMU: gyro bias "
          + np.array2string(np.degrees(d["gyro_bias_b"]) * 3600, precision=2)
          + " deg/h, accel bias " + np.array2string(d["accel_bias_b"], precision=4)
          + " m/s^2, white noise as ImuNoise")

    # warm-up: numba compiles pyins's integrator on its first call; ours gets short runs too
    t_warm = time.perf_counter()
    pyins_inc = pyins_increments(d, d["dtheta"], d["dv"])
    pyins.strapdown.Integrator(pyins_initial_pva(d)).integrate(pyins_inc.iloc[:200])
    feed(Strapdown(nav, increments=True).push_increments, inc[:200])
    feed(Strapdown(nav).push_rates, rates[:200])
    ours_filter(new_estimator(nav), inc_noisy[:400], fix_at[:400])
    print(f"  warm-up (numba compile etc.) {time.perf_counter() - t_warm:.1f} s", flush=True)

    rows = []  # (label, ours us, pyins us, method)

    # (a) mechanisation alone --------------------------------------------------------------------
    print("(a) mechanisation ...", flush=True)
    a_inc_call = np.median(per_call_ns(Strapdown(nav, increments=True).push_increments, inc)) / 1e3
    a_rate_call = np.median(per_call_ns(Strapdown(nav).push_rates, rates)) / 1e3
    a_inc_run, _ = per_run_us(lambda: Strapdown(nav, increments=True),
                              lambda sd: feed(sd.push_increments, inc), n, REPEATS)
    a_rate_run, _ = per_run_us(lambda: Strapdown(nav), lambda sd: feed(sd.push_rates, rates),
                               n, REPEATS)

    integrator = pyins.strapdown.Integrator(pyins_initial_pva(d))
    one_rows = [(pyins_inc.iloc[k:k + 1],) for k in range(n)]
    py_call_ns = per_call_ns(integrator.integrate, one_rows)
    del one_rows, integrator
    py_one_call = np.median(py_call_ns) / 1e3
    py_one_total = py_call_ns.sum() / n / 1e3
    py_batch, _ = per_run_us(lambda: pyins.strapdown.Integrator(pyins_initial_pva(d)),
                             lambda it: it.integrate(pyins_inc), n, REPEATS)
    imu_df = pyins_imu(d["t"], np.vstack([np.zeros(3), d["dtheta"]]),
                       np.vstack([np.zeros(3), d["dv"]]))
    py_prep, _ = per_run_us(lambda: imu_df, lambda imu: pyins.strapdown.compute_increments_from_imu(
        imu, "increment"), n, REPEATS)
    rows += [
        ("(a) mech, increments, 1 sample/call", a_inc_call, py_one_call,
         "per call (median over the 20000 calls); pyins Integrator.integrate(1 row)"),
        ("(a) mech, increments, 1 sample/call", a_inc_run, py_one_total,
         f"per run: ours median of {REPEATS} runs; pyins the calls' sum / n"),
        ("(a) mech, rates, 1 sample/call", a_rate_call, None, "per call (median); push_rates"),
        ("(a) mech, rates, 1 sample/call", a_rate_run, None, f"per run, median of {REPEATS}"),
        ("(a) mech, increments, batch", None, py_batch,
         f"per run, median of {REPEATS}; pyins Integrator.integrate(all 20000 rows)"),
        ("    pyins coning/sculling, batch", None, py_prep,
         "per run; compute_increments_from_imu (ours: inside push_increments)"),
    ]

    # (b) mechanisation + covariance propagation, no fixes ---------------------------------------
    print("(b) mechanisation + covariance ...", flush=True)
    b_run, _ = per_run_us(lambda: new_estimator(nav), lambda est: ours_filter(est, inc, no_fix),
                          n, REPEATS)
    b_spread = "{:.1f}-{:.1f}".format(*per_run_us.spread)
    b_calls = ours_filter_breakdown(new_estimator(nav), inc, no_fix)
    # pyins 1.0.1 fails on measurements=None under numpy 2 (np.hstack of an empty list);
    # an empty Position measurement gives the same filter with no updates
    no_meas = [pyins.measurements.Position(
        pd.DataFrame(columns=pyins.util.LLA_COLS, index=pd.Index([], dtype=float), dtype=float),
        1.0)]
    py_b, _ = per_run_us(lambda: None, lambda _: pyins_filter(d, pyins_inc, no_meas), n,
                         PYINS_FILTER_REPEATS)
    rows.append(("(b) mech + P every 0.1 s", b_run, py_b,
                 f"per run: ours median of {REPEATS} ({b_spread}), pyins {PYINS_FILTER_REPEATS} "
                 "run; pyins run_feedback_filter, no measurements"))

    # (c) full filter with 10 Hz fixes on the noisy IMU ------------------------------------------
    print("(c) full filter ...", flush=True)
    c_run, _ = per_run_us(lambda: new_estimator(nav),
                          lambda est: ours_filter(est, inc_noisy, fix_at), n, REPEATS)
    c_spread = "{:.1f}-{:.1f}".format(*per_run_us.spread)
    est_c = new_estimator(nav)
    c_calls = ours_filter_breakdown(est_c, inc_noisy, fix_at)
    pyins_inc_noisy = pyins_increments(d, d["dtheta_noisy"], d["dv_noisy"])
    meas = pyins_measurements(d)
    py_c, py_res = per_run_us(lambda: None, lambda _: pyins_filter(d, pyins_inc_noisy, meas), n,
                              PYINS_FILTER_REPEATS)
    rows.append(("(c) full filter, fixes at 10 Hz", c_run, py_c,
                 f"per run: ours median of {REPEATS} ({c_spread}), pyins {PYINS_FILTER_REPEATS} "
                 "run; pyins run_feedback_filter, Position + Euler"))

    # the mechanisation with the state types it has after the filter's corrections
    sd_after = Strapdown(nav, increments=True)
    state_names = ("lat", "lon", "h", "vn", "ve", "vd", "q0", "q1", "q2", "q3")
    for name in state_names:
        setattr(sd_after, name, type(getattr(est_c.sins, name))(getattr(sd_after, name)))
    a_after_call = np.median(per_call_ns(sd_after.push_increments, inc)) / 1e3
    state_types = sorted({type(getattr(est_c.sins, name)).__name__ for name in state_names})

    # accuracy on the ideal data -----------------------------------------------------------------
    print("accuracy ...", flush=True)
    acc = [("ours, increments", max_errors(*ours_accuracy(nav, inc, increments=True), d)),
           ("ours, rates", max_errors(*ours_accuracy(nav, rates, increments=False), d))]
    traj = pyins.strapdown.Integrator(pyins_initial_pva(d)).integrate(pyins_inc)
    acc.append(("pyins, increments", max_errors(*pyins_to_arrays(traj), d)))
    pyins_rate_inc = pyins.strapdown.compute_increments_from_imu(
        pyins_imu(d["t"], d["omega"], d["f"]), "rate")
    traj = pyins.strapdown.Integrator(pyins_initial_pva(d)).integrate(pyins_rate_inc)
    acc.append(("pyins, rates", max_errors(*pyins_to_arrays(traj), d)))
    # pyins's normal gravity against ours (the truth's) along the trajectory
    dg_n = (pyins.earth.gravity_n(np.degrees(d["lla"][:, 0]), d["lla"][:, 2])
            - earth.gravity_n(d["lla"][:, 0], d["lla"][:, 2]))

    # filter sanity: errors at the fix epochs over the second half (both filters converged?)
    half = d["k_fix"] >= n // 2
    ours_err = error_norms(*records_to_arrays(c_calls["rec"]), d, d["k_fix"])
    py_err = error_norms(*pyins_to_arrays(py_res.trajectory.loc[d["t"][d["k_fix"]]]), d,
                         d["k_fix"])
    gyro_err = {"ours": np.asarray(est_c.sins.gyro_bias_b, dtype=float) - d["gyro_bias_b"],
                "pyins": py_res.gyro.iloc[-1].to_numpy() - d["gyro_bias_b"]}
    accel_err = {"ours": np.asarray(est_c.sins.accel_bias_b, dtype=float) - d["accel_bias_b"],
                 "pyins": py_res.accel.iloc[-1].to_numpy() - d["accel_bias_b"]}

    # -- the table ----------------------------------------------------------------------------
    def fmt(x, w=10, p=2):
        return f"{'-':>{w}}" if x is None else f"{x:>{w}.{p}f}"

    def med_us(ns):
        return np.median(ns) / 1e3 if ns.size else math.nan

    width = 124
    print()
    print("=" * width)
    print("TIMING, us per IMU sample (lower is better); ratio < 1: ours faster")
    print(f"{'work':<38}{'ours':>10}{'pyins':>10}{'ours/pyins':>12}  method")
    print("-" * width)
    for label, ours, theirs, method in rows:
        ratio = None if ours is None or theirs is None else ours / theirs
        print(f"{label:<38}{fmt(ours)}{fmt(theirs)}{fmt(ratio, 12, 4)}  {method}")
    print("-" * width)
    print(f"pyins Integrator.integrate(1 row): median of the first 1000 calls "
          f"{np.median(py_call_ns[:1000]) / 1e3:.0f} us, of the last 1000 "
          f"{np.median(py_call_ns[-1000:]) / 1e3:.0f} us "
          "(it pd.concat-s its whole trajectory each call)")
    for name, calls in (("(b)", b_calls), ("(c)", c_calls)):
        line = (f"ours {name} per call, median: on_imu {med_us(calls['plain']):.2f} us "
                f"({calls['plain'].size}x), on_imu propagating P "
                f"{med_us(calls['propagating']):.0f} us ({calls['propagating'].size}x)")
        if calls["fix_only"].size + calls["fix_propagating"].size:
            line += (f"; on_pose_fix {med_us(calls['fix_only']):.0f} us update only "
                     f"({calls['fix_only'].size}x), {med_us(calls['fix_propagating']):.0f} us "
                     f"propagating first ({calls['fix_propagating'].size}x)")
        print(line)
    print(f"ours (c): {est_c.fix_counts[Reason.ACCEPTED]} of {len(d['k_fix'])} fixes accepted; "
          f"after them the Strapdown state is {'/'.join(state_types)}; push_increments with that "
          f"state: {a_after_call:.2f} us per call (with float: {a_inc_call:.2f} us)")
    print()
    print("TARGETS (issue), ours, per IMU sample on this machine (per-run figures):")
    for label, value, target in (("(b) mech + covariance", b_run, TARGET_B_US),
                                 ("(c) full filter", c_run, TARGET_C_US)):
        verdict = "met" if value <= target else "NOT met"
        print(f"  {label:<24}{value:8.2f} us   target <= {target:.0f} us   {verdict}")
    print()
    print("ACCURACY on the ideal IMU, max over 100 s (truth: companion's earth model)")
    print(f"{'':<22}{'position m':>14}{'velocity m/s':>14}{'attitude deg':>14}")
    for label, (p, v, a) in acc:
        print(f"{label:<22}{p:>14.3e}{v:>14.3e}{a:>14.3e}")
    print(f"pyins gravity minus ours along the path: north {dg_n[:, 0].mean():.2e}, down "
          f"{dg_n[:, 2].mean():.2e} m/s^2 (1/2 |dg| (100 s)^2 = "
          f"{0.5 * np.linalg.norm(dg_n.mean(0)) * DURATION**2:.1e} m)")
    print()
    print("FILTER (c) sanity: RMS of the error norms at the fix epochs, 50..100 s; "
          "final bias errors")
    print(f"{'':<8}{'position m':>12}{'velocity m/s':>14}{'attitude deg':>14}"
          f"{'gyro bias err deg/h':>30}{'accel bias err m/s^2':>36}")
    for label, err in (("ours", ours_err), ("pyins", py_err)):
        rms = [float(np.sqrt(np.mean(e[half] ** 2))) for e in err]
        print(f"{label:<8}{rms[0]:>12.3f}{rms[1]:>14.4f}{rms[2]:>14.4f}"
              + np.array2string(np.degrees(gyro_err[label]) * 3600, precision=2).rjust(30)
              + np.array2string(accel_err[label], precision=4).rjust(36))
    print("=" * width)
    print(f"total wall time {time.perf_counter() - wall0:.0f} s; load avg now "
          + " ".join(f"{x:.2f}" for x in os.getloadavg()))

    estimator_section(nav, inc_noisy, fix_at)
    if args.profile:
        print("\ncProfile of ours, (c) full filter, one run, sorted by internal time:")
        prof = cProfile.Profile()
        prof.runcall(ours_filter, new_estimator(nav), inc_noisy, fix_at)
        pstats.Stats(prof, stream=sys.stdout).sort_stats("tottime").print_stats(20)
    return 0


if __name__ == "__main__":
    sys.exit(main())
