"""The ansfl real-flight CSV pair (Hurwitz & Klein, arXiv:2310.13452): an Xsens DOT IMU file and
its RTK ground truth, read into an :class:`companion.logs.readers.AutopilotLog` (see the readers
module docstring for the axes, units and time origin). Also the DJI Airdata CSV export that comes
from the same dataset, refused with what it is.
"""

import os
import re

import numpy as np

from companion.errors import InputFileError
from companion.logs.readers import (_ANSFL_IMU_HEADER, AutopilotLog, Solution, Truncation, _bad,
                                    _imu_or_fail, _q_from_rpy, _track)

_ANSFL_GT_HEADER = ("time(millisecond),latitude,longitude,altitude_above_seaLevel(meters),North,"
                    "East,Down, xSpeed(m/s), ySpeed(m/s), zSpeed(m/s), roll(degrees), "
                    "pitch(degrees), compass_heading(degrees)")
_FLU_TO_FRD = np.array([1.0, -1.0, -1.0])


def ansfl_partner(path):
    """The ground-truth file of an ansfl IMU file: ``*_xsens-imu<n>_120hz.csv`` ->
    ``*_gt_rtk_10hz.csv``, the dataset's own ``IMU_<n>.csv`` -> ``GTExtended.csv``; None for
    another name."""
    folder, name = os.path.split(path)
    if re.fullmatch(r"IMU_\d+\.csv", name):
        return os.path.join(folder, "GTExtended.csv")
    gt, n = re.subn(r"_xsens-imu\d+_120hz\.csv$", "_gt_rtk_10hz.csv", name)
    return os.path.join(folder, gt) if n else None


def _read_csv(path, data, header):
    """Rows of floats of a CSV with exactly this header: ((n, k) array, Truncation or None).

    A last line without its newline and with too few fields is a cut (Truncation); any other
    wrong line raises InputFileError with the line and its byte offset."""
    text_end = data.find(b"\n")
    first = data[:text_end if text_end >= 0 else len(data)].decode("utf-8", "replace")
    if first.rstrip("\r").lstrip("\ufeff") != header:
        raise _bad(path, 0, f"line 1: expected the header '{header}'")
    k = header.count(",") + 1
    rows, truncated = [], None
    ofs, lineno = text_end + 1, 1
    while 0 < ofs < len(data):
        nl = data.find(b"\n", ofs)
        line = data[ofs:nl if nl >= 0 else len(data)]
        lineno += 1
        fields = line.rstrip(b"\r").split(b",")
        if line.strip():
            try:
                if len(fields) != k:
                    raise ValueError(f"{len(fields)} fields, expected {k}")
                rows.append([float(x) for x in fields])
            except ValueError as exc:
                if nl < 0 and len(fields) <= k:
                    truncated = Truncation(ofs, len(data), f"line {lineno} cut: {exc}")
                    break
                raise _bad(path, ofs, f"line {lineno}: {exc}") from None
        ofs = nl + 1 if nl >= 0 else len(data)
    return np.array(rows, dtype=float).reshape(-1, k), truncated


def read_ansfl(path, data):
    """The ansfl real-flight CSV pair, LOG being its IMU file (see the module docstring)."""
    if not data.startswith(_ANSFL_IMU_HEADER.encode()):
        if data.startswith(b"time(millisecond),datetime(utc),"):
            raise _bad(path, 0, "a DJI Airdata CSV export (a flight record at 10 Hz): it has no raw "
                                "IMU, so there is nothing here for the SINS to integrate")
        if data.startswith(_ANSFL_GT_HEADER.split(",North")[0].encode()):
            raise _bad(path, 0, "this is the ground-truth file of an ansfl pair: give its IMU "
                                "file (*_xsens-imu<n>_120hz.csv)")
        raise _bad(path, 0, f"not an ansfl IMU file: expected the header '{_ANSFL_IMU_HEADER}'")
    imu_rows, truncated = _read_csv(path, data, _ANSFL_IMU_HEADER)
    gt_path = ansfl_partner(path)
    if gt_path is None:
        raise InputFileError(path, "an ansfl IMU file is found with its ground truth by its name: "
                                   "*_xsens-imu<n>_120hz.csv with *_gt_rtk_10hz.csv, or IMU_<n>.csv "
                                   "with GTExtended.csv")
    try:
        with open(gt_path, "rb") as f:
            gt_data = f.read()
    except OSError as exc:
        raise InputFileError(gt_path, f"cannot read the ground truth of {path}: "
                                      f"{exc.strerror or exc}") from None
    gt, gt_truncated = _read_csv(gt_path, gt_data, _ANSFL_GT_HEADER)
    if gt_truncated is not None:
        raise _bad(gt_path, gt_truncated.offset, gt_truncated.problem)
    if len(gt) < 2:
        raise InputFileError(gt_path, "fewer than two ground-truth rows")
    imu = _imu_or_fail(path, imu_rows[:, 0], np.radians(imu_rows[:, 7:10]) * _FLU_TO_FRD,
                       imu_rows[:, 4:7] * _FLU_TO_FRD, False, "Xsens Gyr/Acc", "no rows")
    t = (gt[:, 0] - gt[0, 0]) * 1e-3
    pos = _track(t, np.column_stack([np.radians(gt[:, 1:3]), gt[:, 3]]),
                 "GT latitude/longitude/altitude_above_seaLevel")
    vel = _track(t, gt[:, 7:10], "GT x/y/zSpeed")
    att = _track(t, _q_from_rpy(np.radians(gt[:, 10:13])), "GT roll/pitch/compass_heading")
    notes = (f"ground truth: {gt_path}",
             "IMU axes: Xsens x forward, y left, z up -> FRD (x, -y, -z); Gyr deg/s -> rad/s",
             f"time: IMU time 0 = GT time(millisecond) {gt[0, 0]:.0f}")
    info = {"hardware": "Xsens DOT strapped to a DJI Phantom 4 RTK (the ansfl dataset)",
            "firmware": None, "vehicle": "quadrotor", "sitl": False,
            "reference": "RTK ground truth (the GT file), not an autopilot's estimate"}
    return AutopilotLog(path, "ansfl", imu, Solution(pos, "msl", vel, att), (), None, notes,
                        truncated, info)
