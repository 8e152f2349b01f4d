"""Command line of the simulator: ``companion-sitl <command> ...`` (also ``python -m sitl``).

Commands
--------
landing
    The SITL loopback landing: companion run, the emulated autopilot and the camera as separate
    processes on loopback (:func:`sitl.landing.run`); the main job.
autopilot, camera
    The emulated autopilot and camera on their own (``landing`` starts them).
campaign
    A Monte Carlo of landings over a randomised world, each flown in process
    (:func:`sitl.campaign.run`).
reproduce
    The paper's two scenarios (and ours) as a seeded Monte Carlo with report.json, figures and
    compare.md (:func:`sitl.reproduce.run`).
demo
    Fly the paper's approach through the estimator and print errors against sigma
    (:func:`sitl.demo.run_demo`).
ideal-imu
    Write an ideal IMU file and its INIT.yaml for a known-answer case
    (:func:`sitl.ideal_imu.write_case`).

Exit status: 0 success, 2 usage error. The only sitl module that prints or calls sys.exit.
"""

import argparse
import sys

from companion.cli import positive_number, whole_count
from companion.errors import CompanionError

EXIT_OK = 0
EXIT_USAGE = 2


def build_parser():
    """The argparse parser of ``companion-sitl`` with its subcommands."""
    from sitl import ideal_imu

    from companion import __version__

    parser = argparse.ArgumentParser(prog="companion-sitl",
                                     description="Simulator for the companion navigation core.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    land = commands.add_parser(
        "landing", help="the SITL loopback landing with companion run in the loop",
        description="Start companion run, an emulated ArduPilot and the camera (detections) as "
                    "separate processes on loopback UDP, fly the approach, and print what the "
                    "autopilot received against truth. Exit 0 when vision came, no wrong position "
                    "was sent and the daemon stopped cleanly.")
    land.add_argument("--vehicle", choices=("plane", "copter"), default="plane",
                      help="ArduPlane or ArduCopter (default: %(default)s)")
    land.add_argument("--profile", choices=("paper", "fixed-wing"), default=None,
                      help="approach profile (default: fixed-wing for plane, paper for copter)")
    land.add_argument("--scenario", default="consumer-mems",
                      help="IMU scenario: mems, fog, consumer-mems or a YAML file (default: %(default)s)")
    land.add_argument("--camera", choices=("images", "detections"), default="detections",
                      help="rendered frames over TCP (the daemon's camera.source 'sitl:HOST:PORT'), or "
                           "the detector's centroids over UDP (default: %(default)s)")
    land.add_argument("--record", default=None, metavar="DIR",
                      help="the daemon records its session in DIR (the config's recording.dir); kept")
    land.add_argument("--router", choices=("mavproxy",), default=None,
                      help="a MAVLink router between the autopilot and the daemon")
    _segment_and_faults(land)
    land.add_argument("--imu", choices=("highres", "raw"), default="highres",
                      help="HIGHRES_IMU, or RAW_IMU quantised as ArduPilot fills it")
    land.add_argument("--speed", type=positive_number, default=1.0, help="simulated-clock speed (default: 1)")
    land.add_argument("--gnss-lost-s", type=float, default=5.0, help="GNSS lost at this time, s")
    land.add_argument("--seed", type=int, default=1, help="the flight's random seed (default: %(default)s)")
    land.add_argument("--json", default=None, metavar="FILE", help="write the results as JSON to FILE (- for stdout)")
    land.add_argument("--frame-rate-hz", type=positive_number, default=10.0, help="camera frames, Hz")
    land.set_defaults(handler=_cmd_landing)
    land.add_argument("--world", choices=("nominal", "random"), default="nominal",
                      help="nominal: today's world (the daemon told the scenario's IMU); random: the "
                           "world drawn from --seed (sitl/world.py: calibration, timing, layout, ground, "
                           "distractors, a real-board IMU; the daemon keeps the shipped defaults but "
                           "for what a user configures) (default: %(default)s)")
    camp = commands.add_parser(
        "campaign", help="a Monte Carlo of landings over a randomised world, in process",
        description="Fly N landings, each over the world of seed S + i, in process on a simulated "
                    "clock: the emulated autopilot's MAVLink into the product's Session, rendered "
                    "frames through its detector; print a table and the overall figures "
                    "(availability, position RMS, error at the last VPE, wrong positions, resets, "
                    "stopped runs). Exit 0 when no wrong position was sent and every run flew.")
    camp.add_argument("--runs", type=whole_count, default=10, help="landings (default: %(default)s)")
    camp.add_argument("--world", choices=("nominal", "random"), default="random",
                      help="the randomised world of sitl/world.py, or today's (default: %(default)s)")
    camp.add_argument("--seed", type=int, default=1, help="the first run's world seed (default: %(default)s)")
    camp.add_argument("--profile", choices=("paper", "fixed-wing"), default=None,
                      help="approach profile of every run (default: drawn by each world)")
    camp.add_argument("--json", default=None, metavar="FILE", help="write the results as JSON to FILE (- for stdout)")
    camp.add_argument("--workers", type=whole_count, default=2, help="processes (default: %(default)s)")
    camp.set_defaults(handler=_cmd_campaign)
    soak = commands.add_parser(
        "soak", help="approaches back to back against one companion run, with random faults",
        description="One companion run serves approach after approach (images and detections "
                    "alternating, 200 Hz IMU, 30 Hz camera), each with random faults of the matrix "
                    "and now and then a SIGKILL of the daemon, restarted at once as systemd would. "
                    "Prints the totals: approaches, faults, wrong positions (must be 0), restarts, "
                    "the daemon's RSS after warm-up and at the end, its CPU. Exit 0 when no wrong "
                    "position was sent and every approach flew.")
    soak.add_argument("--minutes", type=positive_number, required=True,
                      help="wall time; the approach under way at the end is finished")
    soak.add_argument("--segment-s", type=positive_number, default=None, metavar="S",
                      help="fly this long of each approach instead of all of it (short soaks, tests)")
    soak.add_argument("--seed", type=int, default=1, help="the faults' random seed (default: %(default)s)")
    soak.add_argument("--json", default=None, metavar="FILE", help="write the totals as JSON to FILE (- for stdout)")
    soak.set_defaults(handler=_cmd_soak)
    for name, what in (("autopilot", "the emulated autopilot"), ("camera", "the emulated camera")):
        sub = commands.add_parser(name, help=f"{what} on its own (landing starts it)")
        sub.add_argument("--profile", choices=("paper", "fixed-wing"), default="fixed-wing",
                         help="approach profile (default: %(default)s)")
        sub.add_argument("--scenario", default="consumer-mems", help="IMU scenario (default: %(default)s)")
        sub.add_argument("--seed", type=int, default=1, help="random seed (default: %(default)s)")
        sub.add_argument("--speed", type=positive_number, default=1.0, help="simulated-clock speed (default: 1)")
        sub.add_argument("--start-at", type=float, default=None, metavar="UNIX_TIME",
                         help="wall-clock start of the simulated clock (default: now + 0.5 s)")
        sub.add_argument("--start-file", default=None, metavar="PATH",
                         help="once ready, create PATH.<command>.ready and start at the Unix time "
                              "written into PATH (how landing starts its processes together)")
        _segment_and_faults(sub)
        sub.add_argument("--world", choices=("nominal", "random"), default="nominal",
                         help="the world (default: %(default)s)")
        sub.add_argument("--report", default=None, metavar="OUT.json", help="write what it did as JSON")
        if name == "autopilot":
            sub.add_argument("--companion", required=True, metavar="HOST:PORT",
                             help="where companion run listens (its udpin)")
            sub.add_argument("--vehicle", choices=("plane", "copter"), default="plane",
                             help="ArduPlane or ArduCopter (default: %(default)s)")
            sub.add_argument("--imu", choices=("highres", "raw"), default="highres",
                             help="the IMU message (default: %(default)s)")
            sub.add_argument("--gnss-lost-s", type=float, default=5.0, help="GNSS lost at this time, s")
            sub.set_defaults(handler=_cmd_autopilot)
        else:
            out = sub.add_mutually_exclusive_group(required=True)
            out.add_argument("--detections", metavar="HOST:PORT",
                             help="send the detections (JSON over UDP) to where companion run receives them")
            out.add_argument("--images", metavar="HOST:PORT",
                             help="listen on HOST:PORT (TCP) and serve rendered frames to whoever connects")
            sub.add_argument("--latency-s", type=float, default=0.05, help="capture to send, s (default: %(default)s)")
            sub.add_argument("--frame-rate-hz", type=positive_number, default=10.0, help="camera frames, Hz")
            sub.add_argument("--encoding", choices=("jpeg", "raw"), default="jpeg",
                             help="how frames go over TCP (default: %(default)s)")
            sub.add_argument("--jpeg-quality", type=int, default=90, help="1-100 (default: %(default)s)")
            sub.set_defaults(handler=_cmd_camera)
    r = commands.add_parser(
        "reproduce", help="reproduce the paper's scenarios: report.json, figures, compare.md",
        description="Seeded Monte Carlo of the landing approach through the closed-loop filter; "
                    "writes report.json, one PNG per state group and compare.md into --out.")
    r.add_argument("--scenario", default="mems",
                   help="mems, fog, consumer-mems or a scenario YAML file (default: %(default)s)")
    r.add_argument("--runs", type=whole_count, default=50, help="Monte Carlo runs (default: %(default)s)")
    r.add_argument("--seed", type=int, default=1, help="random seed (default: %(default)s)")
    r.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    r.add_argument("--profile", choices=("paper", "fixed-wing"), default="paper",
                   help="approach: paper (10 m/s, ~100 s) or fixed-wing (22 m/s) (default: %(default)s)")
    r.add_argument("--ps", choices=("table", "image"), default="table",
                   help="photogrammetric fixes from the paper's Table 1, or frames rendered at the "
                        "true pose through the product's detector and P3P (~10 ms a frame, 1000 "
                        "frames a run on the paper's profile) (default: %(default)s)")
    r.add_argument("--measurements", type=int, choices=(5, 6), default=5,
                   help="the paper's 5 (x, y, heading, pitch, roll) or 6 with height "
                        "(default: %(default)s)")
    r.add_argument("--workers", type=whole_count, default=2, help="processes (default: %(default)s)")
    r.add_argument("--world", choices=("nominal", "random"), default="nominal",
                   help="with --ps image: random renders each run's frames in the world of its own "
                        "seed (sitl/world.py: true camera and mount off the nominal, timing errors, "
                        "layout, textured ground, distractors; the IMU stays the scenario's) "
                        "(default: %(default)s)")
    r.set_defaults(handler=_cmd_reproduce)
    d = commands.add_parser(
        "demo", help="fly the paper's landing approach through the estimator",
        description="A 5 deg glide from 1000 m at 10 m/s with the paper's IMU scenario and "
                    "Table 1 photogrammetric fixes at 10 Hz, flown through the closed-loop "
                    "filter; prints the true error against the filter's sigma along the approach.")
    d.add_argument("--scenario", default="mems",
                   help="a shipped scenario (mems, fog, consumer-mems) or a scenario YAML file "
                        "(default: %(default)s, the paper's scenario 1)")
    d.add_argument("--runs", type=whole_count, default=10, help="Monte Carlo runs (default: %(default)s)")
    d.add_argument("--seed", type=int, default=1, help="random seed (default: %(default)s)")
    d.add_argument("--fix", choices=("xyz_att", "xy_att"), default="xyz_att",
                   help="6-row fix with height, or the paper's 5 rows (default: %(default)s)")
    d.set_defaults(handler=_cmd_demo)
    p = commands.add_parser(
        "ideal-imu", help="write imu.csv and init.yaml for a known-answer case",
        description="Ideal IMU of a body at rest on the rotating Earth (lat 55 deg, lon 37 deg): "
                    "stationary (h 150 m, rpy (-5, 10, 110) deg, exact INIT.yaml) or schuler "
                    "(h 0, level, heading 0, INIT.yaml with a +0.1 m/s north-velocity error).")
    p.add_argument("--case", required=True, choices=tuple(ideal_imu.CASES), help="which known answer")
    p.add_argument("--out-dir", required=True, metavar="DIR",
                   help="folder for imu.csv and init.yaml (created if missing)")
    p.add_argument("--duration", type=positive_number, default=None, metavar="S",
                   help="length, s (default: stationary 3600, schuler 10800)")
    p.add_argument("--rate-hz", type=positive_number, default=ideal_imu.DEFAULT_RATE_HZ, metavar="R",
                   help="sample rate, Hz (default: %(default)s)")
    p.add_argument("--increments", action="store_true",
                   help="write increments (dtheta rad, dv m/s) instead of rates")
    p.set_defaults(handler=_cmd_ideal_imu)
    from sitl import px4  # companion-sitl px4 SESSION: its arguments and handler are sitl/px4.py's
    px4.add_arguments(commands.add_parser("px4", help="a recorded session's vision through PX4's EKF2"))
    return parser


def _segment_and_faults(sub):
    """The options landing, autopilot and camera share: the flown segment and the faults."""
    from sitl.clock import parse_fault

    def fault(text):
        try:
            return parse_fault(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    sub.add_argument("--start-s", type=float, default=0.0, metavar="T",
                     help="fly from this time of the approach, s (GNSS trusted there, lost "
                          "--gnss-lost-s later)")
    sub.add_argument("--duration-s", type=positive_number, default=None, metavar="D",
                     help="fly D seconds (default: to touchdown)")
    sub.add_argument("--fault", type=fault, action="append", default=[], metavar="NAME[=ARG]@T[:D]",
                     help="camera-stop, occlude=R|G|B, spurious=R|G|B, reboot, imu-stop, garbage; "
                          "from T s of the segment for D s (default: to the end); repeatable")


def _cmd_landing(args):
    from sitl import landing

    try:
        landing.segment_end(args.profile or ("fixed-wing" if args.vehicle == "plane" else "paper"),
                            args.start_s, args.duration_s)
        rc, _ = landing.run(vehicle=args.vehicle, profile=args.profile, scenario=args.scenario,
                            speed=args.speed, seed=args.seed, imu=args.imu, gnss_lost_s=args.gnss_lost_s,
                            json_out=args.json, camera=args.camera, record_dir=args.record,
                            router=args.router, faults=args.fault, start_s=args.start_s,
                            duration_s=args.duration_s, frame_rate_hz=args.frame_rate_hz,
                            world=args.world)
    except (ValueError, CompanionError) as exc:
        print(f"companion-sitl landing: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return rc


def _clock(args):
    import time

    from sitl.clock import SimClock, start_from_file

    if args.start_file:
        return SimClock(start_from_file(args.start_file, args.command), args.speed)
    return SimClock(args.start_at if args.start_at is not None else time.time() + 0.5, args.speed)


def _cmd_autopilot(args):
    import json

    import numpy as np

    from sitl import autopilot, landing

    try:
        peer = landing.parse_hostport(args.companion)
        motion, t_td, truth = landing.flight(args.profile, args.scenario, args.seed, start_s=args.start_s,
                                             duration_s=args.duration_s, world=args.world)
    except (ValueError, CompanionError) as exc:
        print(f"companion-sitl autopilot: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    gnss_lost_s = args.gnss_lost_s
    if args.world == "random":  # the world's GNSS loss, from the segment's start
        gnss_lost_s = max(landing.world_of(args.world, args.seed, args.profile).gnss_lost_s - args.start_s, 0.0)
    emulator = autopilot.Emulator(truth, t_td, landing.TOUCHDOWN, vehicle=args.vehicle, imu=args.imu,
                                  gnss_lost_s=gnss_lost_s, start_s=args.start_s, faults=args.fault,
                                  speed=args.speed,
                                  rng=np.random.default_rng(np.random.SeedSequence(args.seed).spawn(3)[2]))
    clock = _clock(args)
    with autopilot.open_socket() as sock:
        emulator.fly(clock, sock, peer)
    report = emulator.report(motion)
    report.update(late_s=clock.late_s, late_at_s=clock.late_at_s, late_count=clock.late_count)
    if clock.late_s > landing.LATE_WARN_S:
        print(f"companion-sitl autopilot: the machine did not keep up: up to {clock.late_s:.3f} simulated s "
              "behind schedule", file=sys.stderr)
    if args.report:
        with open(args.report, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=1)
    return EXIT_OK


def _cmd_camera(args):
    import numpy as np

    from companion import config
    from sitl import autopilot, camera_stream, landing
    from sitl.clock import BootClock

    try:
        host_port = landing.parse_hostport(args.detections or args.images)
        motion, _ = landing.landing_approach(np.array(landing.TOUCHDOWN), landing.PROFILES[args.profile])
        t_end = landing.segment_end(args.profile, args.start_s, args.duration_s)
        server = camera_stream.FrameServer(*host_port) if args.images else None  # listen at once
    except (ValueError, KeyError, OSError) as exc:
        print(f"companion-sitl camera: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    t_frames = np.arange(1, int(t_end * args.frame_rate_hz) + 1) / args.frame_rate_hz
    boot = BootClock(autopilot.BOOT_US, args.fault)
    if args.world == "random":
        return _camera_world(args, host_port, server, boot)
    cam, mount, landmarks = config.load_calibration(), config.load_mount(), config.load_landmarks()
    rng = np.random.default_rng(np.random.SeedSequence(args.seed).spawn(2)[1])
    if server is None:
        frames = camera_stream.detections(motion, t_frames, cam, mount, landmarks, landing.TOUCHDOWN, rng,
                                          start_s=args.start_s, faults=args.fault)
        clock = _clock(args)
        report = camera_stream.run(clock, frames, host_port, boot, args.latency_s, args.fault)
    else:
        from sitl.camera_model import Renderer

        renderer = Renderer.for_camera(cam)
        poses = camera_stream.camera_poses(motion, args.start_s + t_frames, mount, landing.TOUCHDOWN)
        clock = _clock(args)
        try:
            report = camera_stream.run_images(
                clock, t_frames, poses, renderer, landmarks, server, boot, latency_s=args.latency_s,
                encoding=camera_stream.JPEG if args.encoding == "jpeg" else camera_stream.RAW,
                quality=args.jpeg_quality, faults=args.fault, rng=rng)
        finally:
            server.close()
    return _camera_report(args, report, clock, t_frames.size, server)


def _camera_report(args, report, clock, frames, server):
    """The camera process's report: what it sent (frames), how late its clock ran, and for rendered
    images (server: the FrameServer, else None) what the stream dropped and the render times;
    written to --report. Returns the exit status."""
    import json

    import numpy as np

    if server is not None:
        report.update(server.counts)
        report["dropped"] = server.counts["dropped_no_reader"] + server.counts["dropped_busy"]
        ms = report.pop("render_ms")
        report["render_ms_median"] = float(np.median(ms)) if ms else None
        report["render_ms_p95"] = float(np.percentile(ms, 95)) if ms else None
    report["frames"] = int(frames)
    report.update(late_s=clock.late_s, late_at_s=clock.late_at_s, late_count=clock.late_count)
    if args.report:
        with open(args.report, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=1)
    return EXIT_OK


def _camera_world(args, host_port, server, boot):
    """The camera of a randomised world (--world random): the world's true camera, mount,
    ground, distractors, rolling shutter, effects and timing errors."""
    from sitl import camera_stream, landing

    world = landing.world_of(args.world, args.seed, args.profile)
    motion, t_td = world.approach()
    t_end = args.start_s + landing.segment_end(args.profile, args.start_s, args.duration_s, world=world)
    t_cap, t_stamp = world.frame_times(args.frame_rate_hz, t_end, args.start_s)
    # simulated time 0 is the segment's start
    t_cap, t_stamp = t_cap - args.start_s, t_stamp - args.start_s
    if server is None:
        frames = camera_stream.world_detections(world, motion, t_cap, t_stamp, args.start_s, args.fault)
        clock = _clock(args)
        report = camera_stream.run(clock, frames, host_port, boot, args.latency_s, args.fault)
    else:
        clock = _clock(args)
        try:
            report = camera_stream.run_world_images(clock, world, motion, t_cap, t_stamp, args.start_s, server,
                                                    boot, latency_s=args.latency_s,
                                                    encoding=camera_stream.JPEG if args.encoding == "jpeg"
                                                    else camera_stream.RAW, faults=args.fault)
        finally:
            server.close()
    return _camera_report(args, report, clock, t_cap.size, server)


def _cmd_campaign(args):
    from sitl import campaign

    try:
        out = campaign.run(args.runs, args.seed, world=args.world, profile=args.profile, workers=args.workers,
                           json_out=args.json, stream=sys.stdout)
    except ValueError as exc:
        print(f"companion-sitl campaign: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"companion-sitl campaign: error: {args.json}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    return EXIT_OK if out["wrong_positions"] == 0 and out["failed_runs"] == 0 else 1


def _cmd_soak(args):
    from sitl import soak

    rc, _ = soak.run(args.minutes, json_out=args.json, seed=args.seed, duration_s=args.segment_s)
    return rc


def _cmd_reproduce(args):
    from sitl import reproduce

    try:
        report = reproduce.run(args.scenario, args.runs, args.seed, args.out, profile=args.profile,
                               ps_mode=args.ps, measurements=args.measurements, workers=args.workers,
                               world=args.world)
    except (CompanionError, ValueError) as exc:
        print(f"companion-sitl reproduce: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"companion-sitl reproduce: error: {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_USAGE
    final = report["final"]
    print(f"companion-sitl reproduce: {report['scenario']}, {report['runs']} runs in "
          f"{report['wall_s']:.1f} s; at t = {report['t_s'][-1]:.1f} s position N/E RMS "
          f"{final['pos_n_m']['rms']:.2f}/{final['pos_e_m']['rms']:.2f} m (sigma "
          f"{final['pos_n_m']['sigma']:.2f}/{final['pos_e_m']['sigma']:.2f}); wrote {args.out}/"
          "report.json, compare.md and figures", file=sys.stderr)
    return EXIT_OK


def _cmd_demo(args):
    from companion.vision import FixForm
    from sitl import demo

    try:
        lines = demo.run_demo(args.scenario, args.runs, args.seed, FixForm(args.fix))
    except CompanionError as exc:
        print(f"companion-sitl demo: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    for line in lines:
        print(line)
    return EXIT_OK


def _cmd_ideal_imu(args):
    from sitl import ideal_imu

    try:
        imu_path, init_path = ideal_imu.write_case(
            args.out_dir, args.case, duration_s=args.duration, rate_hz=args.rate_hz,
            increments=args.increments)
    except ValueError as exc:
        print(f"companion-sitl ideal-imu: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"companion-sitl ideal-imu: error: {args.out_dir}: {exc.strerror or exc}",
              file=sys.stderr)
        return EXIT_USAGE
    print(f"companion-sitl ideal-imu: wrote {imu_path} and {init_path}", file=sys.stderr)
    return EXIT_OK


def main(argv=None):
    """Entry point of the ``companion-sitl`` console script. Returns the exit status."""
    args = build_parser().parse_args(argv)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
