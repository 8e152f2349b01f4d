"""The filter watching its own fixes: how noisy they are among themselves, how far they are from
the filter, a bounded scale on their covariance, and the evidence a reset needs.

Two statistics over a window of the latest fixes (accepted or gated alike):

* **NIS** per row, ``z^T S^-1 z / m`` (z the innovation SINS - PS, S = H P H^T + R with R as
  fused): about 1 when the filter and the fixes agree; reported, not acted on alone — a large
  NIS says the two disagree, not which of them is wrong.
* **Fix-to-fix scatter** per row, ``d^T (R_k + R_j)^-1 d / m`` with ``d = z_k - z_j+`` the
  change of the residual from the previous fix j (its residual after its own update, ``z_j -
  H dx_j``): the SINS's motion between two fixes 0.1 s apart is known to millimetres, so d is
  the difference of the two fixes' own errors, whatever the filter's state. About 1 when the
  fixes are as noisy as their covariance says; its robust mean (the window's median over the
  chi-square median) is how much noisier they are.

A fix passes the filter's gate on its own NIS and, besides, the **sequential test**: the sum of
the NIS of the latest ``sequence`` fixes, this one included, within the chi-square quantile of
``gate_probability`` for their rows together. A subtle fault (a landmark a few pixels off: each
fix's NIS 15-25 under the single gate of 22.5 for six rows, p ~ 0.01 each) passes fix after fix
and pulls the filter, which then sends positions it shrinks its sigma around; five such fixes in
a row do not pass (59.7 for 30 rows), while one noisy fix among agreeing ones does.

The scales multiply every fix's R, one per row group (position, attitude: R becomes D R D with
D the square roots of the groups' scales, its correlations kept): the group's scatter's robust
mean (the window's median over chi-square's) once that is ``ENGAGE`` (2) or more — the median's
own spread leaves fixes as noisy as their R at 1 — else 1, and at most r_scale_max, once the window holds ``window`` steps (a fix after more than ``max_step_s``
starts a new chain). It never goes below 1 (the configured noise is a floor) and a few spurious
fixes cannot move a median. A run of ``consistent_run`` fixes whose steps each pass the scatter
test at ``gate_probability`` (with the scaled R) is what a reset asks for: fixes that agree with
each other while the filter refuses them.

Pure and deterministic: fed by :class:`companion.estimator.Estimator` at each fix.
"""

import collections
import dataclasses
import math

import numpy as np

from companion import eskf

# a group's scale is its scatter's robust mean once that is ENGAGE or more, else 1: the median of
# 30 steps of 3 rows spreads ~24 % (1 sigma) about the truth, so fixes as noisy as stated never
# move it, where a scale that followed every excursion (1.2-1.3 a few windows in ten) had made P
# pessimistic and the NIS of a consistent filter fail its chi-square test
ENGAGE = 2.0
GROWTH = 2.0  # P grows with the scale once it has doubled since P last grew


@dataclasses.dataclass(frozen=True, slots=True)
class MonitorConfig:
    """window: fix-to-fix steps in the windows; sequence: fixes in the sequential test; r_scale_max: the largest factor on R (variance);
    max_step_s: the longest interval between two fixes that still forms a step, s;
    gate_probability: the chi-square probability a consistent step stays within."""

    window: int = 30
    sequence: int = 5
    r_scale_max: float = 16.0
    max_step_s: float = 0.5
    gate_probability: float = 0.999

    def __post_init__(self):
        if self.window < 3:
            raise ValueError(f"MonitorConfig.window must be >= 3, got {self.window}")
        if not 1.0 <= self.r_scale_max < math.inf:
            raise ValueError(f"MonitorConfig.r_scale_max must be in [1, inf), got {self.r_scale_max}")
        if not self.max_step_s > 0.0:
            raise ValueError(f"MonitorConfig.max_step_s must be > 0 s, got {self.max_step_s}")


class FixMonitor:
    """Windows of NIS and fix-to-fix scatter over a filter's fixes; state changes in place.

    Attributes: ``scales`` (the factors on R now, position and attitude rows), ``r_scale`` (the
    larger), ``nis_mean`` and ``scatter_median`` (per row,
    over the windows; nan before the first), ``consistent_run`` (consecutive fixes whose step
    agreed since the last accepted one), ``run`` (those fixes as (t, z) pairs: capture time s,
    residual (m,); an accepted fix starts it anew with its residual after the update: the SINS
    the refused ones after it are compared with).
    """

    def __init__(self, config, dof):
        self.config = config
        self.dof = dof
        self.scales = (1.0, 1.0)
        self.growth = 1.0
        self._grown_for = 1.0  # the scale P was last grown for
        self._rows = (slice(0, dof - 3), slice(dof - 3, dof))  # position, attitude
        self._D = np.ones(dof)
        self._nis = collections.deque(maxlen=config.window)
        self._scatter = collections.deque(maxlen=config.window)  # the whole vector's, per row
        self._group_scatter = tuple(collections.deque(maxlen=config.window) for _ in self._rows)
        self._prev = None  # (t, z after its update, R unscaled) of the previous fix
        self._step_gate = eskf.chi2_gate(config.gate_probability, dof) / dof
        # the median of chi2_m / m: a group's scatter's median is that when the fixes are as their R says
        self._medians = tuple(eskf.chi2_gate(0.5, r.stop - r.start) / (r.stop - r.start) for r in self._rows)
        self.consistent_run = 0
        self.run = collections.deque(maxlen=4 * config.window)
        self._recent = collections.deque(maxlen=config.sequence - 1)  # the NIS of the latest fixes
        self._sequence_gate = [eskf.chi2_gate(config.gate_probability, n * dof)
                               for n in range(1, config.sequence + 1)]

    def sequence_passes(self, nis):
        """Whether a fix of this NIS passes the sequential test with the fixes before it."""
        return sum(self._recent) + nis <= self._sequence_gate[len(self._recent)]

    @property
    def r_scale(self):
        return max(self.scales)

    def scaled(self, R):
        """R (m, m) with the scales applied: D R D."""
        D = self._D
        return R * np.outer(D, D)

    @property
    def nis_mean(self):
        return sum(self._nis) / len(self._nis) if self._nis else math.nan

    @property
    def scatter_median(self):
        return float(np.median(self._scatter)) if self._scatter else math.nan

    def on_fix(self, t, z, z_post, R, nis, accepted):
        """One fix at capture time t s: its residual z (m,) before the update and z_post after it
        (z itself when it was not applied), R (m, m) unscaled, the NIS it got (nan: none), and
        whether it was applied. Returns how much the scale grew (>= 1): the filter's P came from
        fixes weighted with the old one, so it is that much too small (a P made of fixes scales
        with their R) and the caller grows it by this."""
        self.growth = 1.0
        if math.isfinite(nis):
            self._nis.append(nis / self.dof)
            self._recent.append(nis)
        prev = self._prev
        self._prev = (t, z_post, R)
        if prev is None or not 0.0 < t - prev[0] <= self.config.max_step_s:
            self.consistent_run = 0
            self.run.clear()
            self.run.append((t, z_post))
            return self.growth
        d = z - prev[1]
        S = R + prev[2]
        group = [float(d[r] @ np.linalg.solve(S[r, r], d[r])) / (r.stop - r.start) for r in self._rows]
        s = float(d @ np.linalg.solve(self.scaled(S), d)) / self.dof
        if not (math.isfinite(s) and all(map(math.isfinite, group))):
            return self.growth
        self._scatter.append(s)
        for window, value in zip(self._group_scatter, group, strict=True):
            window.append(value)
        if len(self._scatter) == self.config.window:
            raw = [float(np.median(w)) / m for w, m in zip(self._group_scatter, self._medians, strict=True)]
            self.scales = tuple(min(x, self.config.r_scale_max) if x >= ENGAGE else 1.0 for x in raw)
            for r, scale in zip(self._rows, self.scales, strict=True):
                self._D[r] = math.sqrt(scale)
            # P grows only with a real misfit (the scale at least GROWTH times the one P was last grown
            # for): a window's chance excursions (1.2 where the fixes are as stated) would ratchet it
            self._grown_for = min(self._grown_for, self.r_scale)
            if self.r_scale >= GROWTH * self._grown_for:
                self.growth = self.r_scale / self._grown_for
                self._grown_for = self.r_scale
        if accepted or s > self._step_gate:
            self.consistent_run = 0
            self.run.clear()
            self.run.append((t, z_post))
            return self.growth
        self.consistent_run += 1
        self.run.append((t, z))
        return self.growth

    def forget_run(self):
        """After a reset: the run that led to it is spent."""
        self.consistent_run = 0
        self.run.clear()
        self._prev = None
        self._recent.clear()

    def line(self, t_now):
        """The run's residuals fitted by a line in time (least squares): (value at t_now (m,),
        slope (m,) per s); None with fewer than 3 fixes in the run."""
        if len(self.run) < 3:
            return None
        t = np.array([r[0] for r in self.run])
        Z = np.array([r[1] for r in self.run])
        tc = t - t.mean()
        slope = (tc @ (Z - Z.mean(axis=0))) / (tc @ tc)
        return Z.mean(axis=0) + slope * (t_now - t.mean()), slope
