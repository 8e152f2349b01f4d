"""The offset between the autopilot's clock and ours, from TIMESYNC exchanges. Pure: every time
comes in as an argument (ns on our monotonic clock, ns on the autopilot's).

Protocol (MAVLink TIMESYNC): a request carries ``tc1 = 0`` and ``ts1 = the sender's time``; the
reply carries ``tc1 = the responder's time`` and ``ts1`` mirrored. For a reply to our request
sent at ``ts1`` and received at ``now``: ``rtt = now - ts1`` and, the path taken as symmetric,
``offset = tc1 - (ts1 + now) / 2`` (remote minus local), as PX4's Timesync does.

Filtering: replies with rtt above ``max_rtt_ns`` are refused; the last ``window`` accepted
(our time, offset) pairs are fitted with a line, offset = a + skew (t - t_ref), by Theil-Sen (the
median of the pairwise slopes, then the median intercept): robust to a delayed reply, and right
when the two clocks do not run at the same rate (a crystal's tens of ppm; a simulator run K
times faster than the wall clock, skew K - 1, where a constant offset was seconds off within a
minute). It is converged after ``min_samples`` and ``settled`` when the window is full: the
line through ~1 s of samples, extrapolated over 1 s gaps, was up to 100 ms off on a link whose
legs take 0-10 ms, so requests stay fast until it is settled (the daemon's FAST_TIMESYNC_HZ).
``jump_samples`` consecutive offsets further than ``jump_ns`` from the fit mean the remote clock
jumped (an autopilot reboot): the estimate restarts and ``resets`` counts it.
"""

import collections
import statistics


class TimeSync:
    def __init__(self, *, max_rtt_ns=10_000_000, window=15, min_samples=5, jump_ns=10_000_000,
                 jump_samples=5):
        if window < min_samples or min_samples < 1:
            raise ValueError(f"need 1 <= min_samples ({min_samples}) <= window ({window})")
        self.max_rtt_ns = max_rtt_ns
        self.min_samples = min_samples
        self.jump_ns = jump_ns
        self.jump_samples = jump_samples
        self._samples = collections.deque(maxlen=window)  # (our time ns, offset ns)
        self._fit = None  # (t_ref ns, offset at t_ref ns, skew)
        self._outliers = 0
        self._t_last = None
        self.refused_rtt = 0
        self.resets = 0
        self.last_rtt_ns = None

    @staticmethod
    def answer(tc1, ts1, now_ns):
        """The reply (tc1, ts1) to a remote request, or None when the message is not a request."""
        return (now_ns, ts1) if tc1 == 0 else None

    def on_reply(self, tc1, ts1, now_ns):
        """Take the reply (tc1 remote ns, ts1 our send time ns) received at now_ns.

        Returns True when the sample was used; False when refused (rtt too long or negative, or
        an outlier being watched for a jump).
        """
        rtt = now_ns - ts1
        if not 0 <= rtt <= self.max_rtt_ns:
            self.refused_rtt += 1
            return False
        self.last_rtt_ns = rtt
        t_mid = (ts1 + now_ns) // 2
        offset = tc1 - t_mid
        if self.converged and abs(offset - self._offset_at(t_mid)) > self.jump_ns:
            self._outliers += 1
            if self._outliers < self.jump_samples:
                return False
            self._samples.clear()
            self.resets += 1
        self._outliers = 0
        self._samples.append((t_mid, offset))
        self._fit = self._theil_sen()
        self._t_last = t_mid
        return True

    def _theil_sen(self):
        pts = list(self._samples)
        slopes = [(o2 - o1) / (t2 - t1) for i, (t1, o1) in enumerate(pts)
                  for t2, o2 in pts[i + 1:] if t2 != t1]
        skew = statistics.median(slopes) if slopes else 0.0
        t_ref = pts[len(pts) // 2][0]
        a = statistics.median(o - skew * (t - t_ref) for t, o in pts)
        return t_ref, a, skew

    def _offset_at(self, t_local_ns):
        t_ref, a, skew = self._fit
        return a + skew * (t_local_ns - t_ref)

    @property
    def converged(self):
        return len(self._samples) >= self.min_samples

    @property
    def settled(self):
        """The window is full: its fit spans long enough to be extrapolated over slow requests."""
        return len(self._samples) == self._samples.maxlen

    @property
    def offset_ns(self):
        """Remote minus local clock at the latest sample, ns; None before the first sample."""
        return None if self._fit is None else int(round(self._offset_at(self._t_last)))

    @property
    def skew(self):
        """The remote clock's rate minus ours, relative (1e-6 is 1 ppm); None before a sample."""
        return None if self._fit is None else self._fit[2]

    def local_from_remote_us(self, t_remote_us):
        """Our clock (us) at the remote time t_remote_us; None until converged."""
        if not self.converged:
            return None
        t_ref, a, skew = self._fit
        # t_r = t_l + a + skew (t_l - t_ref), solved for t_l
        return int(round((t_remote_us * 1000 - a + skew * t_ref) / (1.0 + skew) / 1000))

    def remote_from_local_us(self, t_local_us):
        """The remote clock (us) at our time t_local_us; None until converged."""
        if not self.converged:
            return None
        return int(round((t_local_us * 1000 + self._offset_at(t_local_us * 1000)) / 1000))
