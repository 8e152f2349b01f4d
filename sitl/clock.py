"""Time in the SITL processes: one simulated clock, the autopilot's boot clock on it, and the
fault timeline every process follows.

:class:`SimClock`: simulated seconds since a shared wall-clock start, running ``speed`` times
faster than the wall clock. Each process gets the same start (a Unix time, passed on its command
line), so the autopilot and the camera agree on "now". It never blocks on anyone: a process that
falls behind runs late (``late_s`` records by how much) instead of slowing the clock.

:class:`BootClock`: the autopilot's clock (``time_usec`` of its IMU, ``time_boot_ms``) at a
simulated time: ``boot_us`` at t = 0, restarting from 0 at each reboot. The camera stamps its
captures on it too (the detections protocol's convention: capture time on the autopilot's IMU
clock), so both processes build it from the same fault list.

Faults (:func:`parse_fault`): ``NAME[=ARG]@T_S[:DURATION_S]``, T_S in simulated seconds from the
start of the flown segment, active over [T_S, T_S + DURATION_S) or to the end without a duration:

============== ======================= ==================================================
name           taken by                what happens
============== ======================= ==================================================
camera-stop    camera                  no frame is sent (detections or images)
occlude=L      camera                  landmark L (R, G or B) is not seen: null in the
                                       detections, not painted in the images
spurious=L     camera                  L's detection is a distractor's: the centroid of a
                                       disc like L's at ``SPURIOUS_OFFSET_M`` from it
reboot         autopilot, camera       the boot clock restarts from 0 at T_S; with a
                                       duration, the autopilot is silent for it (booting);
                                       streams fall back to their defaults (the IMU to a
                                       trickle) until asked again; the EKF origin is set
                                       anew where the vehicle is when it comes back
imu-stop       autopilot               no HIGHRES_IMU / RAW_IMU (the rest goes on)
garbage        autopilot               random bytes, corrupted, truncated and MAVLink 1
                                       frames on the link at ``GARBAGE_HZ``, between and
                                       in front of real messages
============== ======================= ==================================================
"""

import dataclasses
import os
import pathlib
import re
import time

LANDMARKS = ("R", "G", "B")
FAULTS = {"camera-stop": False, "occlude": True, "spurious": True, "reboot": False, "imu-stop": False,
          "garbage": False}  # name -> takes a landmark argument
SPURIOUS_OFFSET_M = (-20.0, 20.0)  # north, east of the landmark: a painted disc by a taxiway
GARBAGE_HZ = 50.0
LATE_COUNT_S = 0.01  # simulated s: two IMU periods at 200 Hz


class SimClock:
    def __init__(self, start_unix, speed=1.0):
        if not speed > 0.0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self.start_unix = float(start_unix)
        self.speed = float(speed)
        self.late_s = 0.0  # the largest lag behind schedule seen, simulated seconds
        self.late_at_s = None  # the scheduled time at which it was seen
        self.late_count = 0  # waits that found the clock more than LATE_COUNT_S past them

    def now(self):
        """Simulated seconds since the start (negative before it)."""
        return (time.time() - self.start_unix) * self.speed

    def wait_until(self, t_sim, poll=None, step_s=0.0005):
        """Sleep until simulated time t_sim, calling poll() while waiting; records lateness."""
        t_sim = float(t_sim)
        while True:
            lag = self.now() - t_sim
            if lag >= 0.0:
                if lag > self.late_s:
                    self.late_s, self.late_at_s = lag, t_sim
                self.late_count += lag > LATE_COUNT_S
                return
            if poll is not None:
                poll()
            time.sleep(min(step_s, -lag / self.speed))


def start_from_file(path, name, timeout_s=120.0):
    """The start handshake of the SITL processes: create ``path.name.ready``, then wait for path
    to hold the start's Unix time and return it (TimeoutError after timeout_s)."""
    pathlib.Path(f"{path}.{name}.ready").touch()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            return float(pathlib.Path(path).read_text())
        except (FileNotFoundError, ValueError):  # not yet, or being written
            time.sleep(0.01)
    raise TimeoutError(f"no start time in {path} after {timeout_s:g} s")


def release_start(path, names, lead_s=0.3, timeout_s=60.0, alive=lambda: True):
    """Wait until each of names has created ``path.name.ready`` (or alive() turns False), then
    write the start time, lead_s from now, into path (atomically). Returns it."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and alive():
        if all(pathlib.Path(f"{path}.{n}.ready").exists() for n in names):
            break
        time.sleep(0.01)
    start = time.time() + lead_s
    tmp = pathlib.Path(f"{path}.tmp")
    tmp.write_text(repr(start))
    os.replace(tmp, path)
    return start


@dataclasses.dataclass(frozen=True)
class Fault:
    """One fault: name (a key of FAULTS), arg (a landmark name or None), t_s, duration_s (None:
    to the end), simulated seconds from the segment's start."""

    name: str
    arg: str | None
    t_s: float
    duration_s: float | None = None

    def active(self, t):
        return self.t_s <= t and (self.duration_s is None or t < self.t_s + self.duration_s)

    def __str__(self):
        arg = f"={self.arg}" if self.arg else ""
        dur = f":{self.duration_s:g}" if self.duration_s is not None else ""
        return f"{self.name}{arg}@{self.t_s:g}{dur}"


_FAULT = re.compile(r"([a-z-]+)(?:=([A-Za-z]+))?@([0-9.]+)(?::([0-9.]+))?")


def parse_fault(text):
    """A :class:`Fault` from ``NAME[=ARG]@T_S[:DURATION_S]``; ValueError naming what is wrong."""
    m = _FAULT.fullmatch(text.strip())
    if not m:
        raise ValueError(f"fault {text!r}: expected NAME[=ARG]@T_S[:DURATION_S], e.g. occlude=G@6:3")
    name, arg, t_s, dur = m.groups()
    if name not in FAULTS:
        raise ValueError(f"fault {text!r}: unknown name {name!r} (one of {', '.join(FAULTS)})")
    if FAULTS[name] and arg not in LANDMARKS:
        raise ValueError(f"fault {text!r}: {name} needs a landmark, {name}=R, =G or =B")
    if not FAULTS[name] and arg is not None:
        raise ValueError(f"fault {text!r}: {name} takes no argument")
    try:
        t_s, dur = float(t_s), (None if dur is None else float(dur))
    except ValueError:
        raise ValueError(f"fault {text!r}: times must be numbers of seconds") from None
    if dur is not None and not dur > 0.0:
        raise ValueError(f"fault {text!r}: the duration must be > 0")
    return Fault(name, arg, t_s, dur)


def active(faults, name, t, arg=None):
    """Whether a fault called name (and arg, when given) is active at simulated time t."""
    return any(f.name == name and (arg is None or f.arg == arg) and f.active(t) for f in faults)


class BootClock:
    """The autopilot's boot clock: ``boot_us`` at simulated t = 0, restarting from 0 at each reboot
    fault's time."""

    def __init__(self, boot_us, faults=()):
        self.boot_us = int(boot_us)
        self.reboots = sorted(f.t_s for f in faults if f.name == "reboot")

    def last_reboot(self, t):
        """The time of the last reboot at or before t (s), or None."""
        past = [r for r in self.reboots if r <= t]
        return past[-1] if past else None

    def us(self, t):
        """The autopilot's clock (us) at simulated time t (s)."""
        r = self.last_reboot(t)
        if r is None:
            return self.boot_us + int(round(t * 1e6))
        return int(round((t - r) * 1e6))

    def booting(self, faults, t):
        """Whether the autopilot is silent (inside a reboot fault's duration) at t."""
        return any(f.name == "reboot" and f.duration_s is not None and f.active(t) for f in faults)


def fmt_faults(faults):
    return ", ".join(map(str, faults)) or "none"

