"""The offset between the autopilot's clock and ours, from TIMESYNC exchanges. Pure: every time
comes in as an argument (ns on our monotonic clock, ns on the autopilot's).

Protocol (MAVLink TIMESYNC): a request carries ``tc1 = 0`` and ``ts1 = the sender's time``; the
reply carries ``tc1 = the responder's time`` and ``ts1`` mirrored. For a reply to our request
sent at ``ts1`` and received at ``now``: ``rtt = now - ts1`` and, the path taken as symmetric,
``offset = tc1 - (ts1 + now) / 2`` (remote minus local), as PX4's Timesync does.

Filtering: replies with rtt above ``max_rtt_ns`` are refused; the estimate is the median of the
last ``window`` accepted offsets (robust to a delayed reply); it is converged after
``min_samples``. ``jump_samples`` consecutive offsets further than ``jump_ns`` from the estimate
mean the remote clock jumped (an autopilot reboot): the estimate restarts and ``resets`` counts it.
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
        self._offsets = collections.deque(maxlen=window)
        self._outliers = 0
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
        offset = tc1 - (ts1 + now_ns) // 2
        if self.converged and abs(offset - self.offset_ns) > self.jump_ns:
            self._outliers += 1
            if self._outliers < self.jump_samples:
                return False
            self._offsets.clear()
            self.resets += 1
        self._outliers = 0
        self._offsets.append(offset)
        return True

    @property
    def converged(self):
        return len(self._offsets) >= self.min_samples

    @property
    def offset_ns(self):
        """Remote minus local clock, ns (median of the window); None before the first sample."""
        return int(statistics.median(self._offsets)) if self._offsets else None

    def local_from_remote_us(self, t_remote_us):
        """Our clock (us) at the remote time t_remote_us; None until converged."""
        if not self.converged:
            return None
        return t_remote_us - self.offset_ns // 1000

    def remote_from_local_us(self, t_local_us):
        """The remote clock (us) at our time t_local_us; None until converged."""
        if not self.converged:
            return None
        return t_local_us + self.offset_ns // 1000
