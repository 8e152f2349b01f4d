"""Command line: ``companion <command> ...`` (also ``python -m companion``).

Commands
--------
ins
    Offline mechanisation of an IMU file (:func:`companion.ins.run_ins`).
pose
    One photogrammetric fix from one camera frame (:func:`companion.photogrammetry.pose.
    process_frame`), printed as one JSON object on stdout.

Exit status: 0 success; 2 usage, configuration, input- or output-file error (a one-line
message on stderr, no traceback); 130 interrupted. ``pose`` also exits 1 when the frame gives
no fix (the JSON status is the reason) and prints its JSON object whatever the outcome.
This is the only module that prints for the user or calls sys.exit.
"""

import argparse
import json
import math
import sys

from companion.errors import CompanionError, TransportError

EXIT_OK = 0
EXIT_REJECTED = 1
EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports it


def _positive_seconds(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (value > 0.0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text!r}")
    return value


def build_parser():
    """The argparse parser of ``companion`` with its subcommands."""
    from companion.ins import DEFAULT_MAX_GAP

    parser = argparse.ArgumentParser(
        prog="companion",
        description="GNSS-free landing navigation: strapdown INS + photogrammetric fixes.")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    ins = commands.add_parser(
        "ins", help="mechanise an IMU file offline (no aiding)",
        description="Integrate an IMU file from an initial solution with the NED strapdown "
                    "mechanisation and write the navigation solution, one row per integrated "
                    "sample. Rows that cannot be integrated (NaN/inf, time not increasing, out "
                    "of range, gaps) are skipped and listed on stderr by line number.")
    ins.add_argument("--imu", required=True, metavar="IMU.csv",
                     help="header t_s,gx,gy,gz,ax,ay,az; body axes forward-right-down; "
                          "rad/s and m/s^2 (or rad and m/s with --increments)")
    ins.add_argument("--init", required=True, metavar="INIT.yaml",
                     help="lat_deg, lon_deg, h_m (ellipsoidal), v_ned_mps [vn, ve, vd], "
                          "rpy_deg [roll, pitch, yaw], t_s (required with --increments)")
    ins.add_argument("--out", required=True, metavar="NAV.csv",
                     help="output: t_s,lat_deg,lon_deg,h_m,vn_mps,ve_mps,vd_mps,roll_deg,"
                          "pitch_deg,yaw_deg (written only if the whole input was read)")
    ins.add_argument("--increments", action="store_true",
                     help="the IMU columns are increments dtheta (rad) and dv (m/s) over the "
                          "interval ending at t_s, not rates")
    ins.add_argument("--vertical", choices=("free", "hold"), default="free",
                     help="free: integrate the (unstable) vertical channel; hold: keep h and "
                          "vd at their initial values (default: %(default)s)")
    ins.add_argument("--max-gap", type=_positive_seconds, default=DEFAULT_MAX_GAP, metavar="S",
                     help="longest interval integrated, s; after a longer one the solution "
                          "restarts there without integrating the gap (default: %(default)s)")
    ins.set_defaults(handler=_cmd_ins)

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
                     help="service configuration (default: the shipped example, which documents "
                          "every key)")
    run.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    run.set_defaults(handler=_cmd_run)

    check = commands.add_parser("check-config", help="validate a service configuration and exit",
                                description="Load companion.yaml and every file it names; exit 0 "
                                            "if all is valid, 2 with the key and file otherwise.")
    check.add_argument("config", metavar="companion.yaml")
    check.set_defaults(handler=_cmd_check_config)
    return parser


def _cmd_ins(args):
    from companion import ins

    summary = ins.run_ins(args.imu, args.init, args.out, increments=args.increments,
                          vertical=args.vertical, max_gap=args.max_gap)
    for line in ins.summary_lines(summary):
        print(f"companion ins: {line}", file=sys.stderr)
    return EXIT_OK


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
