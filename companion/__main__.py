"""Command line: ``companion <command> ...`` (also ``python -m companion``).

Commands
--------
ins
    Offline mechanisation of an IMU file (:func:`companion.ins.run_ins`), or free-inertial on an
    autopilot log's IMU from the autopilot's own solution (:func:`companion.ins.run_log_file`).
analyze
    A report on an autopilot log or a recorded session (:func:`companion.logs.analyze.analyze`):
    DIR/report.md and
    its PNG figures. ``ins --log`` and ``analyze`` exit 3 when the log was cut short (a crash
    log: processed up to its last whole record, with a warning naming the byte offset).
pose
    One photogrammetric fix from one camera frame (:func:`companion.photogrammetry.pose.
    process_frame`), printed as one JSON object on stdout.
run, check-config
    The service (:class:`companion.daemon.Daemon`) and its config check.
status
    The running service's state and counters (its Unix socket), as JSON; exit 2 when nothing
    listens.
check
    The pre-flight report (:func:`companion.daemon.check`): exit 0 ready, 1 not ready (the
    reasons are printed), 2 for a bad config or a link that cannot be opened.
replay
    A recorded session through the same core (:mod:`companion.logs.replay`); ``--check``
    exits 1 when a navigation output differs, 3 when the recording was cut (replayed up to its
    last whole record).

Exit status: 0 success; 2 usage, configuration, input- or output-file error (a one-line
message on stderr, no traceback); 130 interrupted. ``pose`` also exits 1 when the frame gives
no fix (the JSON status is the reason) and prints its JSON object whatever the outcome.
This is the only module that prints for the user or calls sys.exit.
"""

import argparse
import json
import math
import sys

from companion.cli import finite_number, positive_number, write_json
from companion.errors import CompanionError, TransportError

EXIT_OK = 0
EXIT_REJECTED = 1
EXIT_USAGE = 2
EXIT_TRUNCATED = 3  # a log cut short (a crash): processed up to its last whole record
EXIT_NOT_ANALYSED = 4  # analyze: the report is written, but its main job could not be done
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports it


def _version():
    from companion import __version__

    return __version__


def build_parser():
    """The argparse parser of ``companion`` with its subcommands."""
    from companion.ins import DEFAULT_MAX_GAP

    parser = argparse.ArgumentParser(
        prog="companion",
        description="GNSS-free landing navigation: strapdown INS + photogrammetric fixes.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    ins = commands.add_parser(
        "ins", help="mechanise an IMU file offline (no aiding)",
        description="Integrate an IMU file from an initial solution with the NED strapdown "
                    "mechanisation and write the navigation solution, one row per integrated "
                    "sample. Rows that cannot be integrated (NaN/inf, time not increasing, out "
                    "of range, gaps) are skipped and listed on stderr by line number.")
    source = ins.add_mutually_exclusive_group(required=True)
    source.add_argument("--imu", metavar="IMU.csv",
                        help="header t_s,gx,gy,gz,ax,ay,az; body axes forward-right-down; "
                             "rad/s and m/s^2 (or rad and m/s with --increments)")
    source.add_argument("--log", metavar="LOG",
                        help="an autopilot log instead: ArduPilot DataFlash .bin, PX4 ULog .ulg, "
                             "MAVLink .tlog, or the ansfl IMU CSV (its ground truth beside it); "
                             "the SINS starts from the autopilot's own solution at --start and "
                             "its drift against that solution is printed (docs/logs.md)")
    ins.add_argument("--init", metavar="INIT.yaml",
                     help="with --imu: lat_deg, lon_deg, h_m (ellipsoidal), v_ned_mps [vn, ve, "
                          "vd], rpy_deg [roll, pitch, yaw], t_s (required with --increments)")
    ins.add_argument("--out", required=True, metavar="NAV.csv",
                     help="output: t_s,lat_deg,lon_deg,h_m,vn_mps,ve_mps,vd_mps,roll_deg,"
                          "pitch_deg,yaw_deg (written only if the whole input was read)")
    ins.add_argument("--increments", action="store_true",
                     help="the IMU columns are increments dtheta (rad) and dv (m/s) over the "
                          "interval ending at t_s, not rates")
    ins.add_argument("--vertical", choices=("free", "hold"), default="free",
                     help="free: integrate the (unstable) vertical channel; hold: keep h and "
                          "vd at their initial values (default: %(default)s)")
    ins.add_argument("--max-gap", type=positive_number, default=DEFAULT_MAX_GAP, metavar="S",
                     help="longest interval integrated, s; after a longer one the solution "
                          "restarts there without integrating the gap (default: %(default)s)")
    ins.add_argument("--start", type=finite_number, metavar="T_S",
                     help="with --log (required): seconds from the log's start; the SINS starts "
                          "at the first IMU sample from there")
    ins.add_argument("--duration", type=positive_number, metavar="S",
                     help="with --log: seconds to run (default: to the end of the log)")
    ins.add_argument("--origin", type=_log_origin, metavar="LAT_DEG,LON_DEG,H_M",
                     help="with --log: start there instead of at the log's position (a bench "
                          "log has none); at rest where the log has no velocity")
    ins.set_defaults(handler=_cmd_ins)

    an = commands.add_parser(
        "analyze", help="report on an autopilot log (IMU rate and gaps, free-inertial drift, modes) or a "
                        "recorded session (phases, solution and sigma, NIS, fixes, outputs, truth)",
        description="Read an autopilot log (ArduPilot .bin, PX4 .ulg, MAVLink .tlog, the ansfl "
                    "IMU CSV) and write DIR/report.md with PNG figures beside it: the IMU's rate "
                    "and gaps, our free-inertial drift against the autopilot's own solution, "
                    "and the modes timeline where the log has one. Or a session recorded by "
                    "`companion run` (a session folder or a recording folder: its newest "
                    "session), replayed: phases, the solution and its sigma, NIS against chi2, "
                    "fixes by reason, IMU and TIMESYNC, what was sent against the autopilot's "
                    "estimate and, with a truth.csv beside it, against truth (wrong positions). "
                    "Every report starts with its verdict (pass / attention / fail, also in "
                    "DIR/summary.json), which is printed on stdout. Exit 0: analysed (whatever the "
                    "verdict); 2: bad input; 3: the log was cut short (read up to its last whole "
                    "record); 4: the report is written, but the IMU could not be integrated "
                    "(a telemetry-rate stream).")
    an.add_argument("path", metavar="LOG|SESSION")
    an.add_argument("--out", required=True, metavar="DIR", help="the report's folder (created)")
    an.add_argument("--start", type=finite_number, default=None, metavar="T_S",
                    help="where the free-inertial run starts, s from the log's start (default: "
                         "the first IMU sample where the autopilot's solution is complete)")
    an.add_argument("--duration", type=positive_number, default=60.0, metavar="S",
                    help="seconds of free-inertial run (default: %(default)s)")
    an.add_argument("--origin", type=_log_origin, metavar="LAT_DEG,LON_DEG,H_M",
                    help="start the run there (a bench log has no global position)")
    an.add_argument("--max-gap", type=positive_number, default=DEFAULT_MAX_GAP, metavar="S",
                    help="longest IMU interval integrated, s (default: %(default)s)")
    an.add_argument("--config", default=None, metavar="companion.yaml",
                    help="judge an autopilot log's IMU against this config's imu: section (default: "
                         "the shipped companion.yaml)")
    an.add_argument("--autopilot-log", default=None, metavar="LOG",
                    help="with a session: the autopilot's own log (.bin, .ulg) of the same flight, "
                         "read for what it did with our vision, on the session's clock")
    an.add_argument("--json", default=None, metavar="FILE",
                    help="also write DIR/summary.json's object (verdict, checks, the numbers) to FILE; "
                         "'-': to stdout, the summary lines then going to stderr")
    an.add_argument("--csv", action="store_true",
                    help="also write every plotted series as CSV in DIR/csv/ (PlotJuggler, spreadsheets)")
    an.set_defaults(handler=_cmd_analyze)

    pose = commands.add_parser(
        "pose", help="one photogrammetric fix from one camera frame (JSON on stdout)",
        description="Find the landmarks R, G, B in a frame, solve the camera pose (P3P) and "
                    "print the body pose in the touchdown NED frame with its covariance as one "
                    "JSON object: status ('ok' or the rejection reason), detections (raw "
                    "pixels), pose (x_m, y_m, z_m, roll_deg, pitch_deg, yaw_deg), covariance "
                    "(6 x 6, x y z roll pitch yaw, m^2 and rad^2), range_m. Exit 0 for a fix, "
                    "1 for a rejection, 2 for bad input (status 'error').")
    pose.add_argument("--image", required=True, metavar="FRAME",
                      help="the camera frame (any format OpenCV reads: PNG, JPEG, ...)")
    pose.add_argument("--calib", required=True, metavar="CAMERA.yaml",
                      help="OpenCV calibration file: camera_matrix, distortion_coefficients, "
                           "image_width, image_height")
    pose.add_argument("--landmarks", required=True, metavar="LANDMARKS.yaml",
                      help="landmarks: {R|G|B: {position_m, diameter_m, color}}")
    pose.add_argument("--mount", metavar="MOUNT.yaml",
                      help="rpy_deg and r_cb_b_m of the camera on the body (default: zeros)")
    pose.add_argument("--prior", metavar="PRIOR.yaml",
                      help="x_m, y_m, z_m, roll_deg, pitch_deg, yaw_deg [, sigma_pos_m, "
                           "sigma_att_deg]; without it the solution must be unique")
    pose.add_argument("--covariance", choices=("pixel", "table1"), default="pixel",
                      help="pixel-noise propagation through P3P, or the paper's Table 1 "
                           "(default: %(default)s)")
    pose.set_defaults(handler=_cmd_pose)

    run = commands.add_parser(
        "run", help="the service: fuse the autopilot's IMU with camera fixes, send vision",
        description="Connect to the autopilot over MAVLink 2, run the SINS and the filter on its IMU, "
                    "fuse the camera's landmark detections, and send VISION_POSITION_ESTIMATE and "
                    "VISION_SPEED_ESTIMATE while fusing. Logs to stderr (journald under systemd).")
    run.add_argument("--config", default=None, metavar="companion.yaml",
                     help="service configuration (required: copy the shipped example, which documents "
                          "every key, and set your touchdown point and link)")
    run.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                     help="what is logged to stderr (default: %(default)s)")
    run.set_defaults(handler=_cmd_run)

    check = commands.add_parser("check-config", help="validate a service configuration and exit",
                                description="Load companion.yaml and every file it names; exit 0 "
                                            "if all is valid, 2 with the key and file otherwise.")
    check.add_argument("config", metavar="companion.yaml")
    check.set_defaults(handler=_cmd_check_config)

    status = commands.add_parser(
        "status", help="print the running service's state and counters (JSON)",
        description="Connect to the Unix socket of a running `companion run` (service.status_socket "
                    "of the config, or --socket) and print its state and counters as JSON. Exit 2 "
                    "when nothing listens there.")
    where = status.add_mutually_exclusive_group()
    where.add_argument("--config", default=None, metavar="companion.yaml",
                       help="the service's configuration (default: the shipped example)")
    where.add_argument("--socket", default=None, metavar="PATH", help="the status socket itself")
    status.set_defaults(handler=_cmd_status)

    pre = commands.add_parser(
        "check", help="pre-flight report: listen to the autopilot and camera, say if ready",
        description="Connect with the config (no vision is sent, nothing is persisted), listen for "
                    "--seconds, and report: the autopilot found, the IMU message and the rate "
                    "received, TIMESYNC, whether GNSS/EKF are trusted for alignment, our attitude "
                    "against the autopilot's (ArduPilot refuses to arm beyond 10 deg), the output "
                    "frame and origin, camera detections and barometer. Exit 0 ready, 1 not ready "
                    "(with the reasons), 2 for a bad config or a link that cannot be opened. "
                    "Stop `companion run` first: both use the same ports.")
    pre.add_argument("--config", default=None, metavar="companion.yaml",
                     help="service configuration (default: the shipped example)")
    pre.add_argument("--seconds", type=positive_number, default=5.0, metavar="S",
                     help="how long to listen (default: %(default)s)")
    pre.add_argument("--json", nargs="?", const="-", default=None, metavar="FILE",
                     help="the report as JSON to FILE (- or no FILE: stdout)")
    pre.add_argument("--log-level", default="WARNING", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                     help="what is logged to stderr (default: %(default)s)")
    pre.set_defaults(handler=_cmd_check)

    rp = commands.add_parser(
        "replay", help="replay a recorded session through the same core (offline, fast)",
        description="Feed the calls a `companion run` session recorded (recording.dir) through the "
                    "same core, offline. SESSION is a session folder or a recording folder (its "
                    "newest session). --check compares every navigation output the daemon sent "
                    "with the replayed one: exit 0 when none differ, 1 otherwise; 3 when the "
                    "recording was cut short (replayed up to its last whole record).")
    rp.add_argument("session", metavar="SESSION")
    rp.add_argument("--out", default=None, metavar="OUT.tlog",
                    help="write the replay as a tlog: the recorded inputs and the replayed outputs")
    rp.add_argument("--check", action="store_true",
                    help="compare the replayed navigation outputs with the recorded ones")
    rp.set_defaults(handler=_cmd_replay)
    return parser


def _cmd_ins(args):
    from companion import ins

    if args.log is not None:
        return _cmd_ins_log(args)
    if args.init is None:
        raise CompanionError("--imu needs --init INIT.yaml")
    given = [f"--{k}" for k in ("start", "duration", "origin") if getattr(args, k) is not None]
    if given:
        raise CompanionError(f"{', '.join(given)}: only with --log")
    summary = ins.run_ins(args.imu, args.init, args.out, increments=args.increments,
                          vertical=args.vertical, max_gap=args.max_gap)
    for line in ins.summary_lines(summary):
        print(f"companion ins: {line}", file=sys.stderr)
    return EXIT_OK


def _cmd_ins_log(args):
    from companion import ins
    from companion.logs import readers

    given = [o for o, v in (("--init", args.init), ("--increments", args.increments)) if v]
    if given:
        raise CompanionError(f"{', '.join(given)}: only with --imu (a log says what it holds)")
    log = readers.read_log(args.log)
    start = args.start
    if start is None:  # as analyze: where the autopilot's solution first is complete
        from companion.logs.analyze import default_start

        start = default_start(log, args.origin)
        print(f"companion ins: no --start: from t = {start:.3f} s, the first IMU sample where the "
              "autopilot's solution is complete")
    run = ins.run_log_file(log, args.out, start, duration=args.duration,
                           vertical=args.vertical, max_gap=args.max_gap, origin=args.origin)
    for line in ins.log_run_lines(run):
        print(f"companion ins: {line}")
    return _truncation_status("ins", log.path, log.truncated)


def _cmd_analyze(args):
    from companion.logs import analyze

    import tqdm

    total = analyze.STAGES[analyze.input_kind(args.path)]
    # on a terminal only (disable=None): the stages of a long analysis, on stderr
    bar = tqdm.tqdm(total=total, desc="analyze", unit=" stages", file=sys.stderr, disable=None, leave=False)

    def progress(stage):
        bar.set_description_str(f"analyze: {stage}")
        bar.update(1)

    try:
        report = analyze.analyze(args.path, args.out, start=args.start, duration=args.duration,
                                 origin=args.origin, max_gap=args.max_gap, config=args.config,
                                 autopilot_log=args.autopilot_log, csv=args.csv, progress=progress)
    finally:
        bar.close()
    to_stdout = args.json == "-"
    for line in report.lines:
        print(f"companion analyze: {line}", file=sys.stderr if to_stdout else sys.stdout)
    if args.json is not None:
        import os

        from companion.errors import OutputFileError

        with open(os.path.join(args.out, "summary.json"), encoding="utf-8") as f:
            summary = f.read()
        if to_stdout:
            print(summary)
        else:
            try:
                with open(args.json, "w", encoding="utf-8") as f:
                    f.write(summary)
            except OSError as exc:
                raise OutputFileError(f"{args.json}: cannot write: {exc.strerror or exc}") from None
    print(f"companion analyze: wrote {report.path}", file=sys.stderr)
    status = _truncation_status("analyze", args.path, report.truncated)
    if report.failed is not None and status == EXIT_OK:
        print(f"companion analyze: {args.path}: {report.failed}", file=sys.stderr)
        return EXIT_NOT_ANALYSED
    return status


def _truncation_status(command, path, truncated):
    """EXIT_OK, or the warning of a log cut short and EXIT_TRUNCATED."""
    if truncated is None:
        return EXIT_OK
    print(f"companion {command}: warning: {path}: truncated at byte {truncated.offset} of "
          f"{truncated.size} ({truncated.problem}); read up to the last whole record",
          file=sys.stderr)
    return EXIT_TRUNCATED


def _log_origin(text):
    """LAT_DEG,LON_DEG,H_M -> (lat_deg, lon_deg, h_m), latitude strictly inside (-90, 90)."""
    parts = text.split(",")
    try:
        lat, lon, h = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LAT_DEG,LON_DEG,H_M, got {text!r}") from None
    if not (-90.0 < lat < 90.0 and math.isfinite(lon) and math.isfinite(h)):
        raise argparse.ArgumentTypeError(f"latitude strictly inside (-90, 90) and finite "
                                         f"longitude and height, got {text!r}")
    return lat, lon, h


def _pose_json(status, fix=None, error=None):
    out = {"status": status, "detections": {}, "pose": None, "covariance": None,
           "range_m": None}
    if error is not None:
        out["error"] = error
    if fix is not None:
        out["detections"] = {k: [float(v[0]), float(v[1])] for k, v in fix.uv_px.items()}
        if fix.r_bw_w is not None:
            roll, pitch, yaw = (math.degrees(a) for a in fix.rpy)
            out["pose"] = {"x_m": float(fix.r_bw_w[0]), "y_m": float(fix.r_bw_w[1]),
                           "z_m": float(fix.r_bw_w[2]), "roll_deg": roll, "pitch_deg": pitch,
                           "yaw_deg": yaw}
            out["covariance"] = [[float(x) for x in row] for row in fix.cov]
            out["range_m"] = float(fix.range_m)
    return out


def _cmd_pose(args):
    """Never raises: every outcome is one JSON object on stdout and an exit status."""
    try:
        import cv2
        import numpy as np

        from companion import config
        from companion.errors import InputFileError
        from companion.photogrammetry import pose
        from companion.photogrammetry.camera import Mount
        from companion.reasons import Reason

        camera = config.load_calibration(args.calib)
        landmark_map = config.load_landmarks(args.landmarks)
        mount = config.load_mount(args.mount) if args.mount else Mount()
        prior = config.load_prior(args.prior) if args.prior else None
        try:
            with open(args.image, "rb") as f:
                raw = f.read()
        except OSError as exc:
            raise InputFileError(args.image, f"cannot read: {exc.strerror or exc}") from None
        from companion.camera_sources import declared_size

        size = declared_size(raw)  # checked before decoding: a 1 MB PNG may decode to 1.2 GB
        if size is not None and size != (camera.width_px, camera.height_px):
            raise InputFileError(args.image, f"{size[0]}x{size[1]} px, the calibration's camera gives "
                                             f"{camera.width_px}x{camera.height_px}: not decoded")
        # imdecode, not imread: imread logs its own warning on stderr for a bad path
        image = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR) if raw else None
        if image is None:
            raise InputFileError(args.image, "not an image in a format OpenCV decodes")
        fix = pose.process_frame(0.0, image, camera, mount, landmark_map, prior,
                                 covariance=pose.CovarianceMode(args.covariance))
    except CompanionError as exc:
        print(json.dumps(_pose_json("error", error=str(exc))))
        print(f"companion pose: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as exc:  # a bug of ours: still one JSON object and no traceback
        print(json.dumps(_pose_json("error", error=f"internal error: {type(exc).__name__}: {exc}")))
        print(f"companion pose: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    ok = fix.reason is Reason.ACCEPTED
    print(json.dumps(_pose_json("ok" if ok else str(fix.reason), fix)))
    return EXIT_OK if ok else EXIT_REJECTED


def _load_service(path):
    from companion import config

    return config.load_service(path if path is not None else config.DEFAULT_SERVICE)


def _cmd_run(args):
    import asyncio
    import logging

    from companion import daemon

    from companion import config

    if args.config is None:  # the shipped example's touchdown point (55 N 37 E) is nobody's field
        print(f"companion run: error: --config is required: the shipped example ({config.DEFAULT_SERVICE}) "
              "flies its own touchdown point (55 N, 37 E) and link; copy it, set touchdown: and mavlink:, "
              "and pass it (`companion check-config FILE` validates it)", file=sys.stderr)
        return EXIT_USAGE
    service = _load_service(args.config)  # a ConfigError stops start-up here, before the loop
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return asyncio.run(daemon.Daemon(service).run())
    except OSError as exc:
        raise TransportError(f"cannot open {service.connection} or the detections input: {exc}") from None


def _cmd_check_config(args):
    service = _load_service(args.config)
    link = service.connection
    where = f"{link.host}:{link.port}" if link.kind != "serial" else f"{link.device},{link.baud}"
    print(f"companion check-config: {service.path}: valid; MAVLink {link.kind} {where}, output "
          f"{service.settings.output_frame} at {service.settings.output_rate_hz:g} Hz")
    return EXIT_OK


def _cmd_status(args):
    from companion import daemon

    path = args.socket if args.socket is not None else _load_service(args.config).status_socket
    try:
        text = daemon.read_status(path)
        status = json.loads(text)
    except (FileNotFoundError, ConnectionRefusedError):
        print(f"companion status: error: nothing listens on {path} (is `companion run` running, "
              "with this config?)", file=sys.stderr)
        return EXIT_USAGE
    except (OSError, ValueError) as exc:
        print(f"companion status: error: {path}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    print(json.dumps(status, indent=2))
    return EXIT_OK


def _cmd_check(args):
    import asyncio
    import logging

    from companion import daemon

    service = _load_service(args.config)
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        ready, reasons, warnings, status = asyncio.run(daemon.check(service, args.seconds))
    except OSError as exc:
        raise TransportError(f"cannot open {service.connection} or the detections input: {exc}") from None
    report = {"ready": ready, "reasons": reasons, "warnings": warnings, **status}
    if args.json is not None:
        write_json(args.json, report)
    else:
        for line in _check_lines(report):
            print(line)
    return EXIT_OK if ready else EXIT_REJECTED


def _cmd_replay(args):
    import logging
    import time

    import tqdm

    from companion.logs import recording, replay
    from companion.session import compile_kernels

    logging.basicConfig(level="WARNING", stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s")
    try:
        folder = recording.session_folder(args.session)
    except FileNotFoundError as exc:
        print(f"companion replay: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.out is not None:
        replay.check_out_path(args.out, folder)  # before the replay, not after it
    bar = tqdm.tqdm(unit=" records", desc="replay", file=sys.stderr, disable=None, leave=False)
    loading = time.perf_counter()
    compile_kernels()  # numba's import and the kernels' cache: start-up, not the replay's speed
    started = time.perf_counter()

    def progress(done):
        bar.update(done - bar.n)

    result = replay.replay(folder, progress=progress)
    bar.close()
    wall_s = time.perf_counter() - started
    span_s = replay.span_s(result)
    print(f"companion replay: {folder}: {result.calls} calls, {len(result.outputs)} outputs, "
          f"{span_s:.1f} s of session in {wall_s:.2f} s ({span_s / max(wall_s, 1e-9):.0f}x real time; "
          f"the compiled kernels loaded in {started - loading:.2f} s before)")
    status = EXIT_OK
    if args.out is not None:
        replay.write_tlog(args.out, replay.replayed_tlog_packets(result, folder))
        print(f"companion replay: wrote {args.out}")
    if args.check:
        recorded = replay.nav_messages(replay.recorded_packets(folder))
        replayed = replay.nav_messages(result.outputs)
        cut = replay.tlog_cut(folder)
        if cut is not None:  # compare what the tlog kept; the rest is not a difference
            replayed = replayed[:len(recorded)]
        compared, differing, notes = replay.compare(recorded, replayed)
        print(f"companion replay --check: {compared} navigation outputs compared, {differing} differ")
        if cut is not None:
            print(f"companion replay --check: the recorded tlog is cut short ({cut}): its {len(recorded)} "
                  "navigation outputs compared with the replay's first ones")
            status = EXIT_TRUNCATED
        for note in notes:
            print(f"  {note}")
        recorded_by = result.header.get("code_sha256")
        if differing and recorded_by != recording.code_sha256():
            code = "not recorded" if recorded_by is None else str(recorded_by)[:12]
            print(f"  the session was recorded by another build of companion (code {code}, "
                  f"this one {recording.code_sha256()[:12]}): replay it with that build to compare bits")
        if differing:
            status = EXIT_REJECTED
    if result.truncated is not None:
        print(f"companion replay: warning: the recording is cut at {result.truncated}: replayed up "
              "to its last whole record", file=sys.stderr)
        status = EXIT_TRUNCATED if status == EXIT_OK else status
    return status


def _check_lines(r):
    ap, imu, ts, att = r["autopilot"], r["imu"], r["timesync"], r["attitude_vs_autopilot_deg"]
    rate = "no samples" if imu["rate_hz"] is None else f"{imu['rate_hz']:.1f} Hz"
    yield (f"autopilot: autopilot {ap['autopilot']} type {ap['vehicle_type']} on system {ap['system_id']}"
           if ap["found"] else "autopilot: no HEARTBEAT")
    yield f"imu: {imu['message'] or 'none'} at {rate} (requested {imu['requested_hz']:g} Hz)"
    yield (f"timesync: converged, offset {ts['offset_ns'] * 1e-6:.3f} ms" if ts["converged"]
           else "timesync: not converged")
    yield (f"gnss/ekf: {'trusted' if ap['trusted'] else 'NOT trusted'} (fix type {ap['gnss_fix_type']}, "
           f"EKF flags {ap['ekf_flags']})")
    yield ("attitude vs autopilot: unknown" if att is None else
           f"attitude vs autopilot: roll/pitch {att['roll_pitch']:.2f} deg, "
           f"yaw {att['yaw']:.2f} deg (limit 10)")
    yield f"output: {r['output']['frame']}, origin {'known' if r['output']['origin_known'] else 'UNKNOWN'}"
    yield f"camera: {r['camera']['detections']} detections, {r['camera']['accepted']} accepted"
    yield f"baro: {r['baro']['samples']} samples, {r['baro']['refused']} refused"
    if r["warnings"]:
        yield f"warnings: {', '.join(r['warnings'])}"
    yield "READY" if r["ready"] else f"NOT READY: {', '.join(r['reasons'])}"


def main(argv=None):
    """Entry point of the ``companion`` console script. Returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except CompanionError as exc:
        print(f"companion {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        # outputs are written atomically, so an interrupted run leaves none behind
        print(f"companion {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
