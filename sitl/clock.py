"""One simulated clock for the SITL processes: simulated seconds since a shared wall-clock start,
running ``speed`` times faster than the wall clock. Each process gets the same start (a Unix
time, passed on its command line), so the autopilot and the camera agree on "now"."""

import time


class SimClock:
    def __init__(self, start_unix, speed=1.0):
        if not speed > 0.0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self.start_unix = float(start_unix)
        self.speed = float(speed)
        self.late_s = 0.0  # the largest lag behind schedule seen, simulated seconds

    def now(self):
        """Simulated seconds since the start (negative before it)."""
        return (time.time() - self.start_unix) * self.speed

    def wait_until(self, t_sim, poll=None, step_s=0.0005):
        """Sleep until simulated time t_sim, calling poll() while waiting; records lateness."""
        while True:
            lag = self.now() - t_sim
            if lag >= 0.0:
                self.late_s = max(self.late_s, lag)
                return
            if poll is not None:
                poll()
            time.sleep(min(step_s, -lag / self.speed))
