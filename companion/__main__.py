"""Command line: ``companion <command> ...`` (also ``python -m companion``).

Commands
--------
ins
    Offline mechanisation of an IMU file (:func:`companion.ins.run_ins`).

Exit status: 0 success; 2 usage, configuration, input- or output-file error (a one-line
message on stderr, no traceback); 130 interrupted. This is the only module that prints for
the user or calls sys.exit.
"""

import argparse
import math
import sys

from companion.errors import CompanionError

EXIT_OK = 0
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
    return parser


def _cmd_ins(args):
    from companion import ins

    summary = ins.run_ins(args.imu, args.init, args.out, increments=args.increments,
                          vertical=args.vertical, max_gap=args.max_gap)
    for line in ins.summary_lines(summary):
        print(f"companion ins: {line}", file=sys.stderr)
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
