"""``companion-sitl campaign``: a Monte Carlo of landings over a world (:mod:`sitl.world`).

Each run is one landing flown **in process** on a simulated clock, deterministic and as fast as
the machine goes:

* the autopilot is :class:`sitl.autopilot.Emulator` (the one ``companion-sitl landing`` runs as
  a process), flying the world's trajectory with the world's IMU errors; its MAVLink bytes go
  through a stand-in socket straight into :meth:`companion.session.Session.on_bytes` and the
  Session's bytes back into the emulator, which records them and judges them at the end
  (:meth:`Emulator.report`: errors against truth at each message's state time, and the
  product's wrong position, d^2 > ``sitl.autopilot.WRONG_POSITION``);
* the Session is built from the shipped ``companion.yaml`` loaded by :mod:`companion.config`
  with only what a user configures changed (:meth:`sitl.world.World.daemon_config`: the
  connection, the camera source, the layout's landmarks file, the nominal calibration file, the
  mount as nominally surveyed, the folders), so the filter is told the shipped ``imu:`` belief,
  not the world's IMU;
* each camera frame is rendered by the world (true camera, mount, ground, distractors, rolling
  shutter, effects), stamped with the world's offset and jitter, and run through the product's
  own path as ``companion run`` does on a ``camera.source``: :meth:`Session.frame_prior`, then
  :func:`companion.camera_sources.detect_frame`, then :meth:`Session.on_frame_detection`, at the
  frame's arrival (capture + ``LATENCY_S``). Every frame is processed (the daemon drops frames
  while its detector is busy; ``detect_ms`` and ``frames_over_budget`` say how often it would);
* ``tick_second`` at every whole second of our clock; our clock reads ``LOCAL_NS`` + t.

Per run (``per_run`` in the JSON) and overall:

* ``availability``: the fraction of 0.1 s slots, from the first accepted fix to 5 s before
  touchdown, in which a VPE arrived within the last ``AVAILABLE_GAP_S``;
* ``pos_err_rms_m``, ``pos_err_last_m`` (the last VPE), ``wrong_positions`` (the emulator's
  count), ``adaptation`` (the largest and last values, sampled
  once a second, of the Session's status() entries that are adaptation factors, e.g.
  ``filter.r_scale``; null when it exposes none), ``resets`` (the reset_counter the Session ends with:
  every reset bumps it, whatever its cause; ``reset_kinds`` the counters by cause);
* ``stopped``: the output stopped for good (no VPE after ``t_last_vpe_s``, or none at all) while
  a landmark was in the true camera's view more than ``STOP_GRACE_S`` after the last VPE and
  before touchdown.

Runs go to a process pool (``--workers``, default 2); run i flies world seed S + i, so one run
is flown again with ``campaign --runs 1 --seed S+i`` (the same numbers), or as processes with
``companion-sitl landing --world random --seed S+i --profile P --camera images`` (P the run's
profile: the same world, IMU and frames, on the wall clock).
"""

import concurrent.futures
import logging
import math
import statistics
import tempfile
import time

import numpy as np

from companion import config
from companion.cli import write_json
from companion.camera_sources import detect_frame
from companion.session import Session
from sitl import autopilot
from sitl.clock import BootClock
from sitl.world import TOUCHDOWN, make_world

LOCAL_NS = 5_000_000_000  # our monotonic clock at simulated t = 0
LATENCY_S = 0.05  # capture to the detector's result
IMU_RATE_HZ = 200.0
FRAME_RATE_HZ = 10.0
SLOT_S = 0.1  # availability slots
AVAILABLE_GAP_S = 0.2  # a slot is covered when a VPE arrived this recently
END_MARGIN_S = 5.0  # availability runs to this long before touchdown
STOP_GRACE_S = 1.0


class _Link:
    """The emulator's socket and clock in one: ``sendto`` hands its datagram to the Session (and
    queues the Session's answer), ``recv`` gives the emulator what the Session sent;
    ``wait_until`` moves the simulated clock, delivering camera frames and ticks due by then."""

    def __init__(self, session, frames, on_tick=None):
        self.session = session
        self.on_tick = on_tick
        self.t = 0.0
        self.frames = frames  # callable(t) -> delivers the frames due by t
        self.inbox = []
        self.next_tick = 1.0
        self.errors = 0
        # SimClock's attributes that the emulator's callers read
        self.speed, self.late_s, self.late_at_s, self.late_count = 1.0, 0.0, None, 0

    def now_ns(self, t=None):
        return LOCAL_NS + int(round((self.t if t is None else t) * 1e9))

    def now(self):
        return self.t

    def wait_until(self, t, poll=None):
        t = float(t)
        while self.next_tick <= t:  # our tick_second at whole seconds of our clock
            self.t = max(self.t, self.next_tick)
            self.inbox += self.session.tick_second(self.now_ns(self.next_tick))
            self.next_tick += 1.0
            if self.on_tick is not None:
                self.on_tick()
        self.frames(t)
        self.t = max(self.t, t)
        if poll is not None:
            poll()

    def sendto(self, data, peer):
        self.inbox += self.session.on_bytes(data, self.now_ns())

    def recv(self, size):
        if not self.inbox:
            raise BlockingIOError
        return self.inbox.pop(0)


def _truth(world, motion, t_td, rng):
    """(t, omega_m, f_m, lla, v, C) at the IMU rate from 0 to touchdown, the world's IMU errors."""
    t = np.arange(int(round(t_td * IMU_RATE_HZ)) + 1) / IMU_RATE_HZ
    omega, f = motion.imu_rates(t)
    omega_m, f_m = world.imu.sample_rates(omega, f, 1.0 / IMU_RATE_HZ, world.imu.draw_biases(rng), rng)
    lla, v, _, C = motion.truth(t)
    return t, omega_m, f_m, lla, v, C


ADAPTATION_KEYS = ("adapt", "r_scale", "q_scale", "inflation")  # status() keys that are factors


def _adaptation(status):
    """{dotted key: number} of the Session's status entries that are adaptation factors (their
    key says so: ADAPTATION_KEYS); {} when it exposes none."""
    found = {}

    def walk(node, prefix):
        if isinstance(node, dict):
            for k, v in node.items():
                key = f"{prefix}.{k}" if prefix else str(k)
                if any(word in str(k).lower() for word in ADAPTATION_KEYS) and isinstance(v, (int, float)) \
                        and not isinstance(v, bool):
                    found[key] = float(v)
                else:
                    walk(v, key)

    walk(status, "")
    return found


class _AdaptationLog:
    """The adaptation factors seen once a second: their largest and last values."""

    def __init__(self):
        self.max, self.last = {}, {}

    def sample(self, status):
        for k, v in _adaptation(status).items():
            self.max[k] = max(self.max.get(k, v), v)
            self.last[k] = v

    def result(self):
        return {"max": self.max, "last": self.last} if self.max else None


def availability(arrivals, t_from, t_to):
    """Fraction of SLOT_S slots in [t_from, t_to] with a VPE arrival within AVAILABLE_GAP_S
    before the slot's end (None when the window is empty)."""
    if t_from is None or not t_to > t_from:
        return None
    grid = np.arange(t_from + SLOT_S, t_to + 1e-9, SLOT_S)
    if grid.size == 0:
        return None
    arrivals = np.sort(np.asarray(arrivals, dtype=float))
    if arrivals.size == 0:
        return 0.0
    i = np.searchsorted(arrivals, grid, side="right") - 1
    last = np.where(i >= 0, arrivals[np.maximum(i, 0)], -math.inf)
    return float(np.mean(grid - last <= AVAILABLE_GAP_S))


def fly(world_name, seed, profile=None, *, frame_rate_hz=FRAME_RATE_HZ):
    """One landing over world (world_name, seed) in process: the per-run result dict."""
    wall0 = time.perf_counter()
    world = make_world(world_name, seed, profile)
    motion, t_td = world.approach()
    truth = _truth(world, motion, t_td, world.rng("imu"))
    emulator = autopilot.Emulator(truth, t_td, TOUCHDOWN, vehicle="plane", imu="highres",
                                  gnss_lost_s=world.gnss_lost_s, speed=1.0,
                                  rng=np.random.default_rng(seed))
    with tempfile.TemporaryDirectory(prefix="campaign-") as folder:
        cfg = world.daemon_config(folder, "udpin:127.0.0.1:14550", camera_source="sitl:127.0.0.1:5600")
        service = config.load_service(cfg)
    settings = service.settings
    session = Session(settings)
    renderer = world.renderer()
    patches = world.patches()
    noise_rng = world.rng("noise")
    t_cap, t_stamp = world.frame_times(frame_rate_hz, t_td)
    in_view = world.landmarks_in_view(motion, t_cap)
    boot = BootClock(autopilot.BOOT_US, ())
    state = {"k": 0, "first_fix_t": None, "render_ms": [], "detect_ms": [], "frame_errors": 0,
             "over_budget": 0, "reasons": {}}

    def frames(t):
        while state["k"] < t_cap.size and t_cap[state["k"]] + LATENCY_S <= t:
            k = state["k"]
            state["k"] += 1
            now_ns = link.now_ns(t_cap[k] + LATENCY_S)
            w0 = time.perf_counter()
            image = world.render(renderer, motion, float(t_cap[k]), noise_rng, patches)
            w1 = time.perf_counter()
            prior = session.frame_prior()
            try:
                record = detect_frame(image, prior, settings.camera, settings.mount, settings.landmark_map)
            except Exception as exc:  # the daemon logs and counts it: so do we, and go on
                state["frame_errors"] += 1
                state.setdefault("frame_error_text", repr(exc))
                continue
            w2 = time.perf_counter()
            state["render_ms"].append((w1 - w0) * 1e3)
            state["detect_ms"].append((w2 - w1) * 1e3)
            state["over_budget"] += (w2 - w1) > 1.0 / frame_rate_hz
            before = session.counters.get("fix_accepted", 0)
            link.inbox += session.on_frame_detection(boot.us(float(t_stamp[k])), record, now_ns)
            if state["first_fix_t"] is None and session.counters.get("fix_accepted", 0) > before:
                state["first_fix_t"] = float(t_cap[k])

    adaptation = _AdaptationLog()
    link = _Link(session, frames, on_tick=lambda: adaptation.sample(session.status()))
    emulator.fly(link, link, ("127.0.0.1", 0), linger_s=1.0)
    report = emulator.report(motion)
    adaptation.sample(session.status())
    series = report["vpe_series"]
    arrivals = np.array(series["t_s"], dtype=float)
    t_from = state["first_fix_t"]
    avail = availability(arrivals, t_from, t_td - END_MARGIN_S)
    t_last = float(arrivals[-1]) if arrivals.size else None
    after = t_cap > (-math.inf if t_last is None else t_last + STOP_GRACE_S)
    after &= t_cap < t_td
    stopped = bool(in_view[after].any()) if (t_last is None or t_last < t_td - STOP_GRACE_S) else False
    fixes = {k[4:]: v for k, v in sorted(session.counters.items()) if k.startswith("fix_")}
    texts = [s["text"] for s in report["statustext"]]
    return {"world_seed": int(seed), "world": world.summary(), "t_td_s": round(float(t_td), 3),
            "vpe_count": report["vpe_count"], "vpe_rate_hz": report["vpe_rate_hz"],
            "availability": avail, "t_first_fix_s": t_from, "t_last_vpe_s": t_last,
            "pos_err_rms_m": report["pos_err_rms_m"],
            "pos_err_last_m": float(series["err_m"][-1]) if series["err_m"] else None,
            "pos_err_touchdown_m": report["pos_err_touchdown_m"],
            "att_err_rms_deg": report["att_err_rms_deg"],
            "wrong_positions": report["wrong_positions"], "vpe_usec_off": report["vpe_usec_off"],
            # every reset the Session makes (an autopilot reboot, a clock jump, a reset to the
            # camera) bumps the reset_counter it sends; it starts at 0 here
            "resets": int(session.reset_counter),
            "reset_kinds": {k: v for k, v in sorted(session.counters.items()) if k.endswith("resets")},
            "adaptation": adaptation.result(), "stopped": stopped, "never_started": t_last is None,
            "fixes": fixes, "frames": int(t_cap.size), "frames_with_landmark_in_view": int(in_view.any(1).sum()),
            "frame_errors": state["frame_errors"], "frame_error_text": state.get("frame_error_text"),
            "frames_over_budget": state["over_budget"],
            "render_ms_median": _median(state["render_ms"]), "detect_ms_median": _median(state["detect_ms"]),
            "detect_ms_p95": _pct(state["detect_ms"], 95), "detect_ms_max": _pct(state["detect_ms"], 100),
            "statustext": texts[:40], "counters": dict(sorted(session.counters.items())),
            "wall_s": round(time.perf_counter() - wall0, 2)}


def _median(xs):
    return round(float(np.median(xs)), 3) if xs else None


def _pct(xs, q):
    return round(float(np.percentile(xs, q)), 3) if xs else None


def _fly_args(args):
    """A worker's run: the Session's log (warnings of every refused fix and stop) is not printed;
    its STATUSTEXT and counters are in the result."""
    logging.getLogger("companion").setLevel(logging.ERROR)
    try:
        return fly(*args)
    except Exception as exc:  # one run's failure is reported, not the campaign's end
        import traceback

        return {"world_seed": int(args[1]), "error": f"{type(exc).__name__}: {exc}",
                "traceback": traceback.format_exc()[-3000:]}


def run(runs, seed, *, world="random", profile=None, workers=2, json_out=None, stream=None,
        progress=False):
    """The campaign: runs landings over worlds seed, seed + 1, ...; returns the summary dict
    (and writes it to json_out). stream: where the table goes (None: nowhere)."""
    if runs < 1:
        raise ValueError(f"runs: expected >= 1, got {runs}")
    wall0 = time.perf_counter()
    jobs = [(world, seed + i, profile) for i in range(runs)]
    per_run = []

    def result(done):
        out = summarise(done)
        out.update(world=world, seed=seed, profile=profile, workers=workers,
                   wall_s=round(time.perf_counter() - wall0, 2), complete=len(done) == runs)
        out["per_run"] = done
        if json_out is not None:  # after every run: an interrupted campaign keeps what it flew
            write_json(json_out, out)
        return out

    if workers <= 1 or runs == 1:
        for j in jobs:
            per_run.append(_fly_args(j))
            result(per_run)
    else:
        with concurrent.futures.ProcessPoolExecutor(max_workers=min(workers, runs)) as pool:
            for r in pool.map(_fly_args, jobs):  # in run order, as they finish
                per_run.append(r)
                result(per_run)
    out = result(per_run)
    if stream is not None:
        print_table(out, stream)
    return out


def summarise(results):
    """The overall figures of a list of per-run results (runs that failed, with an ``error``,
    are counted in ``failed_runs`` and left out of the rest)."""
    per_run = [r for r in results if "error" not in r]
    if not per_run:
        return {"runs": len(results), "failed_runs": len(results), "availability_median": None,
                "availability_min": None, "pos_err_rms_m_median": None, "pos_err_last_m_median": None,
                "pos_err_rms_m_max": None, "wrong_positions": 0, "runs_with_wrong_positions": 0,
                "stopped_runs": 0, "never_started_runs": 0, "resets": 0, "adaptation_max": None,
                "frame_errors": 0, "detect_ms_p95_max": None, "run_wall_s_median": None}

    def values(key):
        return [r[key] for r in per_run if r[key] is not None]

    def med(key):
        v = values(key)
        return statistics.median(v) if v else None

    avail = [0.0 if r["availability"] is None else r["availability"] for r in per_run]
    return {"runs": len(results), "failed_runs": len(results) - len(per_run),
            "availability_median": statistics.median(avail), "availability_min": min(avail),
            "pos_err_rms_m_median": med("pos_err_rms_m"), "pos_err_last_m_median": med("pos_err_last_m"),
            "pos_err_rms_m_max": max(values("pos_err_rms_m"), default=None),
            "wrong_positions": sum(r["wrong_positions"] for r in per_run),
            "runs_with_wrong_positions": sum(r["wrong_positions"] > 0 for r in per_run),
            "stopped_runs": sum(r["stopped"] for r in per_run),
            "never_started_runs": sum(r["never_started"] for r in per_run),
            "resets": sum(r["resets"] for r in per_run),
            "adaptation_max": _adaptation_max(per_run),
            "frame_errors": sum(r["frame_errors"] for r in per_run),
            "detect_ms_p95_max": max(values("detect_ms_p95"), default=None),
            "run_wall_s_median": med("wall_s")}


def _adaptation_max(per_run):
    """{key: the largest value over the runs} of the adaptation factors (None: none exposed)."""
    out = {}
    for r in per_run:
        for k, v in ((r["adaptation"] or {}).get("max") or {}).items():
            out[k] = max(out.get(k, v), v)
    return out or None


def _f(x, fmt):
    return "-" if x is None else format(x, fmt)


def print_table(out, stream):
    lines = [f"companion-sitl campaign: {out['runs']} runs, world {out['world']}, seeds {out['seed']}-"
             f"{out['seed'] + out['runs'] - 1}, {out['workers']} workers, {out['wall_s']:.1f} s wall",
             "",
             f"{'seed':>6} {'profile':>10} {'VPE':>5} {'avail':>6} {'rms m':>7} {'last m':>7} {'wrong':>6} "
             f"{'resets':>6} {'stop':>5} {'accepted':>8} {'gated':>6} {'other rejected':<40} {'wall s':>6}"]
    for r in out["per_run"]:
        if "error" in r:
            lines.append(f"{r['world_seed']:>6} FAILED: {r['error'][:120]}")
            continue
        fixes = dict(r["fixes"])
        acc, gated = fixes.pop("accepted", 0), fixes.pop("gated", 0)
        other = ", ".join(f"{k} {v}" for k, v in sorted(fixes.items(), key=lambda kv: -kv[1])[:3])
        lines.append(f"{r['world_seed']:>6} {r['world']['profile']:>10} {r['vpe_count']:>5} "
                     f"{_f(r['availability'], '.3f'):>6} {_f(r['pos_err_rms_m'], '.2f'):>7} "
                     f"{_f(r['pos_err_last_m'], '.2f'):>7} {r['wrong_positions']:>6} {r['resets']:>6} "
                     f"{'yes' if r['stopped'] else 'no':>5} {acc:>8} {gated:>6} {other:<40.40} {r['wall_s']:>6.1f}")
    lines += ["",
              f"  availability median / min      {_f(out['availability_median'], '.3f')} / "
              f"{_f(out['availability_min'], '.3f')}  (first fix to {END_MARGIN_S:g} s before touchdown)",
              f"  position RMS median (max)      {_f(out['pos_err_rms_m_median'], '.2f')} "
              f"({_f(out['pos_err_rms_m_max'], '.2f')}) m",
              f"  error at the last VPE, median  {_f(out['pos_err_last_m_median'], '.2f')} m",
              f"  wrong positions                {out['wrong_positions']} (in {out['runs_with_wrong_positions']} runs)",
              f"  stopped for good in view       {out['stopped_runs']} runs ({out['never_started_runs']} never started)",
              f"  resets                         {out['resets']}",
              f"  adaptation factors, largest    "
              + (", ".join(f"{k} {v:.2f}" for k, v in out["adaptation_max"].items()) if out["adaptation_max"]
                 else "none (the Session exposes none)"),
              f"  detector exceptions            {out['frame_errors']}",
              f"  detector p95, worst run        {_f(out.get('detect_ms_p95_max'), '.1f')} ms",
              f"  runs that failed               {out['failed_runs']}"]
    print("\n".join(lines), file=stream)
