"""The closed-loop SINS + PS estimator: the synchronous core the daemon and the tools feed.

``on_imu`` pushes one IMU sample through the mechanisation and, every ``covariance_interval``
seconds of integrated time, propagates the error covariance with one F built from the
interval's mean specific force and attitude (Van Loan over the interval). ``on_pose_fix``
brings P to the current time, forms the SINS - PS residual, gates it by its NIS, applies a
Joseph update, feeds the estimated errors back into the SINS (position, velocity, attitude,
and the bias estimates that compensate later samples) and resets the error state to zero.

Camera latency: a fix stamped at its capture time, older than the current IMU time by more than
``max_fix_age`` but within ``fusion_horizon``, is fused where it belongs. The estimator keeps a
record of the whole filter after every IMU sample of the horizon (the sample, the SINS snapshot,
P, the interval's sums); it goes back to the record of the last sample at the fix, applies it
there and replays the samples after it, so a late fix gives the same state, to the bit, as the
same fix on time. (Records after every sample, not checkpoints at the covariance steps with the
samples replayed up to the fix, made a late fix ~2.5x cheaper: a 0.05 s-late fix at 10 Hz
replayed ~28 samples and a covariance step, now ~8 samples.) Fixes must arrive in capture order:
one older than the last fused fix is ``stale``, as is one older than the horizon; one captured
inside an IMU gap (no sample within ``max_fix_age`` of its time) is refused as ``imu_gap``: the
state there is a coast, not a solution. After an IMU gap the covariance is grown over the gap,
since the motion there is unknown: the SINS coasts over it on its last velocity and attitude, so
besides the IMU noise the error model gets what that coast misses, an unknown rotation and
acceleration of the vehicle's own dynamics (``gap_rate_sd``, ``gap_accel_sd``): attitude sigma
grows by gap_rate_sd * T, velocity by gap_accel_sd * T and position by gap_accel_sd * T^2 / 2,
correlated as a constant unknown acceleration. Without it, a 0.2 s gap on a turbulent approach
(0.5 deg of unseen rotation against a 0.1 deg attitude sigma) made the filter gate every later
fix.

While an external height aids the SINS's vertical channel (``sins.h_aid``: the barometer's loop,
which corrects h and v_d outside the error model), the error model's free vertical channel is
not what happens: after every covariance step the height and vertical-velocity errors are set to
the loop's (``aided_h_sd``, ``aided_vd_sd``) and uncorrelated with the other states. Without it,
3 s of barometer-held coast left P attributing the fixes' height innovations to the
accelerometer bias when they came back, and every fix was gated 5 s later.
"""

import collections
import dataclasses
import logging
import math

import numpy as np

from companion import earth, eskf, frames, reference, vision
from companion.consistency import FixMonitor, MonitorConfig
from companion.reasons import Reason
from companion.strapdown import ImuLimits, Strapdown, VerticalMode

log = logging.getLogger(__name__)
_ACCEPTED, _IMU_GAP = Reason.ACCEPTED, Reason.IMU_GAP
_all = np.logical_and.reduce  # ndarray.all goes through a Python-level wrapper


@dataclasses.dataclass(frozen=True, slots=True)
class FilterConfig:
    """Filter parameters.

    imu_noise: the filter's IMU model. pos_sd (m, per NED axis), vel_sd (m/s), level_sd and
    heading_sd (rad): initial one-sigma errors. covariance_interval (s): how often P is
    propagated. fix_form: measurement rows. gate_probability: chi-square probability of the
    NIS gate. max_fix_age (s): how far a fix's time may be from the IMU time to be applied there.
    fusion_horizon (s): how late a fix may arrive and still be fused at its own time (0: never).
    gap_rate_sd (rad/s), gap_accel_sd (m/s^2): the vehicle's unknown rotation rate and
    acceleration over an IMU gap (one sigma; see the module docstring). aided_h_sd (m),
    aided_vd_sd (m/s): the vertical errors while an external height holds the SINS's vertical
    channel (the strapdown's aided loop; see the module docstring). monitor: the fixes'
    consistency monitor and the bounds of its scale on R (:mod:`companion.consistency`).
    """

    imu_noise: eskf.ImuNoise
    pos_sd: float = 10.0
    vel_sd: float = 1.0
    level_sd: float = math.radians(1.0)
    heading_sd: float = math.radians(5.0)
    covariance_interval: float = 0.1
    fix_form: vision.FixForm = vision.FixForm.XYZ_ATT
    gate_probability: float = 0.999
    max_fix_age: float = 0.01
    fusion_horizon: float = 0.5
    gap_rate_sd: float = math.radians(10.0)
    gap_accel_sd: float = 3.0
    aided_h_sd: float = 2.0
    aided_vd_sd: float = 0.5
    monitor: MonitorConfig = MonitorConfig()

    def __post_init__(self):
        for name in ("pos_sd", "vel_sd", "level_sd", "heading_sd", "covariance_interval"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"FilterConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.gate_probability < 1.0:
            raise ValueError(f"FilterConfig.gate_probability must be in (0, 1), got {self.gate_probability}")
        if not self.max_fix_age >= 0.0:
            raise ValueError(f"FilterConfig.max_fix_age must be >= 0 s, got {self.max_fix_age}")
        if not self.fusion_horizon >= 0.0:
            raise ValueError(f"FilterConfig.fusion_horizon must be >= 0 s, got {self.fusion_horizon}")

    def P0(self):
        """Initial error covariance (15, 15)."""
        sd = np.concatenate([np.full(3, self.pos_sd), np.full(3, self.vel_sd),
                             [self.level_sd, self.level_sd, self.heading_sd],
                             np.full(3, self.imu_noise.gyro_bias_sd),
                             np.full(3, self.imu_noise.accel_bias_sd)])
        return np.diag(sd**2)


class Estimator:
    """SINS plus error-state Kalman filter, fed one record at a time; state changes in place.

    Parameters: nav (initial NavState), config (FilterConfig), and the Strapdown options
    increments, vertical, limits. Attributes: ``sins`` (the Strapdown), ``P`` (15, 15),
    ``fix_counts`` (Reason -> count), ``fault`` (a numerical fault reset P and has not yet
    been followed by a healthy update) and ``fault_resets``.
    """

    def __init__(self, nav, config, *, increments=False, vertical=VerticalMode.FREE,
                 limits=ImuLimits()):
        self.config = config
        self.sins = Strapdown(nav, increments=increments, vertical=vertical, limits=limits)
        self.P = config.P0()
        self.fix_counts = {reason: 0 for reason in Reason}
        self.fault = False
        self.fault_resets = 0
        self._push = self.sins.push_increments if increments else self.sins.push_rates
        self._t_cov = self.sins.t
        # the 1e-9 s slack: t = k / 200 sums to 0.1 s only to rounding
        self._interval_slack = config.covariance_interval - 1e-9
        self._Q = config.imu_noise.Q_diagonal()
        self._last_means = None
        self._H = vision.H_matrix(config.fix_form)
        self._gate = eskf.chi2_gate(config.gate_probability, self._H.shape[0])
        self._reference_gate = eskf.chi2_gate(config.gate_probability, reference.H.shape[0])
        self.monitor = FixMonitor(config.monitor, self._H.shape[0])
        # the aided loop's height sigma: the configured one, or more where the height the barometer
        # is referred to is itself uncertain (the caller says so: Session._rereference_baro)
        self.aided_h_sd = config.aided_h_sd
        self._last_R = None  # the latest fix's R (unscaled), for a reset to the fixes
        # the delayed-fusion horizon: a record of the state after every sample (see _record)
        self._horizon = config.fusion_horizon
        self._history = collections.deque()
        self._filter_saved = None
        self._last_fix_t = -math.inf
        if self._horizon > 0.0:
            self._record(None, None)

    def nav(self):
        """The current NavState."""
        return self.sins.state()

    def on_imu(self, t, a, b, c, d, e, f):
        """One IMU sample (rates or increments, as configured). Returns its Reason."""
        if t > self.sins.t and self._horizon > 0.0:  # others are refused, replayed or not
            sample = (t, a, b, c, d, e, f, self.sins.h_aid)  # with the aiding it had
            reason = self._step(t, a, b, c, d, e, f)
            self._record(sample, reason)
            return reason
        return self._step(t, a, b, c, d, e, f)

    def _step(self, t, a, b, c, d, e, f):
        reason = self._push(t, a, b, c, d, e, f)
        if reason is _ACCEPTED:
            if self.sins.t - self._t_cov >= self._interval_slack:
                self._propagate()
        elif reason is _IMU_GAP:
            self._propagate_over_gap()
        return reason

    def on_pose_fix(self, fix):
        """Offer a PoseFix. Returns a CorrectionResult; only an accepted fix changes the state."""
        return self._count(self._offer(fix))

    def on_reference_fix(self, fix):
        """Offer the autopilot's solution, a :class:`companion.reference.ReferenceFix` (transfer
        alignment): fused as a camera fix is (at its own time through the delayed-fusion horizon,
        gated by its NIS), but neither counted in ``fix_counts`` nor seen by the monitor.
        Returns a CorrectionResult."""
        return self._offer(fix)

    def _offer(self, fix):
        if not fix.is_finite():
            return eskf.CorrectionResult(fix.t, False, math.nan, 0, Reason.NON_FINITE)
        lateness = self.sins.t - fix.t
        if fix.t <= self._last_fix_t or lateness > self.config.fusion_horizon or (
                lateness < -self.config.max_fix_age):
            return eskf.CorrectionResult(fix.t, False, math.nan, 0, Reason.STALE)
        history = self._history
        # fused at the sample nearest its time: now only within half the last interval (a fix
        # fused up to max_fix_age after its capture, two samples at 200 Hz, lagged 9 ms on
        # average: 0.2 m along track at 22 m/s)
        near = self.config.max_fix_age
        if len(history) >= 2:
            near = min(near, 0.5 * (history[-1][0] - history[-2][0]))
        if lateness > near:
            return self._fuse_late(fix)
        result = self._fuse_now(fix)
        if self._history:
            _, sample, reason, _, _ = self._history.pop()  # the sample's record, now with the fix in it
            self._record(sample, reason)
        return result

    def _fuse_now(self, fix):
        self._propagate()
        nav = self.sins.state()
        if isinstance(fix, reference.ReferenceFix):
            z = reference.residual(nav, fix)
            R = reference.R_matrix(fix, frames.rpy_from_q(nav.q_nb))
            dx, P, result = eskf.correct(self.P, z, reference.H, R, self._reference_gate, fix.t)
            return self._apply(fix, dx, P, result)
        form = self.config.fix_form
        z = vision.residual(nav, fix, form)
        R = vision.R_matrix(fix, form, frames.rpy_from_q(nav.q_nb))
        self._last_R = R
        dx, P, result = eskf.correct(self.P, z, self._H, self.monitor.scaled(R), self._gate, fix.t)
        if result.accepted and not self.monitor.sequence_passes(result.nis):
            result = eskf.CorrectionResult(fix.t, False, result.nis, result.dof, Reason.GATED)
        if result.reason is not Reason.NUMERICAL_FAULT:
            z_post = z - self._H @ dx if result.accepted else z
            growth = self.monitor.on_fix(fix.t, z, z_post, R, result.nis, result.accepted)
            if growth > 1.0:  # the fixes are noisier than P was built with: P is too small by as much
                P = P * growth if result.accepted else self.P * growth
                if not result.accepted:
                    self._set_P(P)
        return self._apply(fix, dx, P, result)

    def _apply(self, fix, dx, P, result):
        """An update's outcome into the state: an accepted one's P and feedback (or a numerical
        fault). Returns the result."""
        if result.accepted:
            if not (_all(np.isfinite(P), axis=None) and _all(P.diagonal() > 0.0)):
                self._numerical_fault(fix.t)
                result = eskf.CorrectionResult(fix.t, False, result.nis, result.dof,
                                               Reason.NUMERICAL_FAULT)
            else:
                self._set_P(P)
                self.fault = False
                d = dx.tolist()  # floats: the SINS state stays in them
                self.sins.correct_inplace(d[eskf.POS], d[eskf.VEL], d[eskf.ATT],
                                          d[eskf.GYRO_BIAS], d[eskf.ACCEL_BIAS])
                self._last_fix_t = fix.t
        elif result.reason is Reason.NUMERICAL_FAULT:
            self._numerical_fault(fix.t)
        return result

    def reset_to_fixes(self, t_fix):
        """Re-initialise position, velocity and attitude from the monitor's run of consistent
        refused fixes (as PX4's EKF2 resets to external vision), in place: the SINS moves by the
        run's line at the current time (its value: position and attitude; its slope: the
        velocity error of the SINS, which coasted through the run); P's navigation blocks become
        the latest fix's (scaled) covariance and the line's velocity uncertainty, its bias blocks
        their prior, uncorrelated; the delayed-fusion history restarts here (an older fix is
        stale). t_fix: the latest fix's capture time s. Returns the correction (9,) applied
        (position m, velocity m/s, attitude rad; SINS minus the fixes) or None without a run.
        """
        fit = self.monitor.line(self.sins.t)
        R = self._last_R
        if fit is None or R is None:
            return None
        value, slope = fit
        p = len(value) - 3  # position rows of the form (the paper's has no height)
        dr = np.zeros(3)
        dr[:p] = value[:p]
        dv = np.zeros(3)
        dv[:p] = slope[:p]
        d = np.concatenate((dr, dv, value[p:]))
        self.sins.correct_inplace(dr, dv, value[p:], (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
        P = self.config.P0()
        Rs = self.monitor.scaled(R)
        rows = [*range(p), 6, 7, 8]
        P[np.ix_(rows, rows)] = Rs
        run = self.monitor.run
        span = run[-1][0] - run[0][0]
        # the slope of a line through n points over span s with the position sigma at each
        vel_sd = math.sqrt(max(Rs[:p, :p].diagonal().max() * 12.0 / (len(run) * span * span), 0.01))
        P[eskf.VEL, eskf.VEL] = np.eye(3) * vel_sd * vel_sd
        self._set_P(P)
        self.monitor.forget_run()
        self._last_fix_t = t_fix
        self._history.clear()
        if self._horizon > 0.0:
            self._record(None, None)
        return d

    def _fuse_late(self, fix):
        """Go back to the record of the last sample at the fix, fuse, replay the samples after it."""
        history = self._history
        if history[0][0] > fix.t:
            return eskf.CorrectionResult(fix.t, False, math.nan, 0, Reason.STALE)
        t_last = fix.t + self.config.max_fix_age
        j = len(history) - 1
        while history[j][0] > t_last:  # the records are few after a fix's time: search back
            j -= 1
        if j > 0 and fix.t - history[j - 1][0] < history[j][0] - fix.t:
            j -= 1  # the sample before it is nearer
        if fix.t - history[j][3][0] > self.config.max_fix_age:  # the SINS time there
            # captured inside an IMU gap: there is no state at its time to compare it with
            return eskf.CorrectionResult(fix.t, False, math.nan, 0, Reason.IMU_GAP)
        h_aid_now = self.sins.h_aid
        later = []
        for _ in range(len(history) - j - 1):
            _, sample, reason, _, _ = history.pop()
            self.sins.uncount(reason)  # it is pushed again below
            later.append(sample)
        sample, reason = self._restore(history.pop())
        if sample is not None:
            self.sins.h_aid = sample[7]  # the aiding at the fix's sample
        result = self._fuse_now(fix)
        self._record(sample, reason)
        for sample in reversed(later):
            self._replay(sample)
        self.sins.h_aid = h_aid_now
        return result

    def _replay(self, sample):
        """A sample of the history again, with the external height it had (the loop's target then,
        not now: a stale one carried through the checkpoints once held the vertical errors at the
        loop's for the rest of the approach, and the vertical velocity drifted unseen)."""
        self.sins.h_aid = sample[7]
        self._record(sample, self._step(*sample[:7]))

    def _record(self, sample, reason):
        """Keep the state after a sample (or at the start: sample None) for the delayed fusion.

        A record is (t, sample, its Reason, SINS snapshot, filter) with t the sample's time and
        filter (P, t_cov, interval means) as saved at their last change by this class (a copy
        of P, shared by the records until the next change). The deque keeps one record at or
        before the horizon and all after it: ~0.7 us a sample, where replaying one costs ~6 us.
        """
        s = self.sins
        saved = self._filter_saved
        if saved is None:
            saved = self._filter_saved = (self.P.copy(), self._t_cov, self._last_means)
        history = self._history
        t = s.t
        history.append((t if sample is None else sample[0], sample, reason, s.snapshot(), saved))
        oldest = t - self._horizon
        while len(history) > 1 and history[1][0] <= oldest:
            history.popleft()

    def _restore(self, record):
        """Back to a record's state; returns its (sample, reason)."""
        _, sample, reason, snapshot, saved = record
        self.sins.restore_inplace(snapshot)
        P, self._t_cov, self._last_means = self._filter_saved = saved
        self.P = P.copy()
        return sample, reason

    def _set_P(self, P):
        """A new P from this class (the records' copy is made at the next record)."""
        self.P = P
        self._filter_saved = None

    # -- internals --------------------------------------------------------------------------

    def _count(self, result):
        self.fix_counts[result.reason] += 1
        return result

    def _numerical_fault(self, t):
        if not self.fault:
            log.warning("numerical fault in the filter at t=%.3f s: covariance reset to its initial value", t)
        self.fault = True
        self.fault_resets += 1
        self._set_P(self.config.P0())

    def _propagate(self):
        T, f_ib_n, C_nb = self.sins.take_interval_means()
        self._t_cov = self.sins.t
        self._filter_saved = None
        if T > 0.0:
            self._last_means = (f_ib_n, C_nb)
            self._propagate_over(T, f_ib_n, C_nb)

    def _propagate_over_gap(self):
        # the pending interval ends at the last integrated sample; the gap runs from there to now
        T, f_ib_n, C_nb = self.sins.take_interval_means()
        t_last = self._t_cov + T
        if T > 0.0:
            self._last_means = (f_ib_n, C_nb)
            self._propagate_over(T, f_ib_n, C_nb)
        s = self.sins
        f_ib_n, C_nb = self._last_means or (-earth.gravity_n(s.lat, s.h), s.state().C_nb)
        gap = s.t - t_last
        self._propagate_over(gap, f_ib_n, C_nb)
        # what the coast misses: the vehicle's own rotation and acceleration over the gap
        a_var, w_var = self.config.gap_accel_sd**2, self.config.gap_rate_sd**2
        P = self.P
        P[eskf.POS, eskf.POS] += np.eye(3) * a_var * gap**4 / 4.0
        P[eskf.POS, eskf.VEL] += np.eye(3) * a_var * gap**3 / 2.0
        P[eskf.VEL, eskf.POS] += np.eye(3) * a_var * gap**3 / 2.0
        P[eskf.VEL, eskf.VEL] += np.eye(3) * a_var * gap**2
        P[eskf.ATT, eskf.ATT] += np.eye(3) * w_var * gap**2
        self._t_cov = s.t
        self._filter_saved = None

    def _propagate_over(self, T, f_ib_n, C_nb):
        s = self.sins
        noise = self.config.imu_noise
        F = eskf.F_matrix(s.lat, s.h, (s.vn, s.ve, s.vd), f_ib_n, C_nb,
                          noise.gyro_bias_tau, noise.accel_bias_tau)
        Phi, Qd = eskf.van_loan(F, self._Q, T)
        self._set_P(eskf.propagate(self.P, Phi, Qd))
        if s.h_aid is not None:
            self._vertical_from_aid()

    def _vertical_from_aid(self):
        """The vertical errors of the aided loop, uncorrelated (see the module docstring)."""
        P = self.P
        for i, sd in ((2, self.aided_h_sd), (5, self.config.aided_vd_sd)):
            P[i, :] = 0.0
            P[:, i] = 0.0
            P[i, i] = sd * sd
