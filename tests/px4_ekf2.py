"""A PX4 ULog from the PX4 EKF2 tool's run on a recorded session (../shared/tools/px4-ekf2): what
PX4's logger would have written of that flight, for ``companion analyze SESSION --autopilot-log``.

The tool's event stream (``--events``: the imu and ev lines, on the autopilot's clock) and
EKF2's output (``--ekf-csv``, every 20 ms) become the topics companion.logs.autopilot_vision
reads: sensor_combined (imu: the increments' means over dt), vehicle_visual_odometry (ev:
timestamp_sample = time_us), vehicle_attitude (EKF2's q), estimator_innovation_test_ratios
(ev_hpos from ev_pos_test_ratio, ev_vpos from ev_hgt_test_ratio), estimator_status_flags
(cs_ev_pos, cs_ev_yaw, cs_ev_hgt) and estimator_status (the reset counters).

    python -m tests.px4_ekf2 EVENTS.csv EKF2.csv OUT.ulg
"""

import csv
import struct
import sys

FORMATS = {
    "sensor_combined": "uint64_t timestamp;float[3] gyro_rad;uint32_t gyro_integral_dt;"
                       "float[3] accelerometer_m_s2;uint32_t accelerometer_integral_dt;",
    "vehicle_attitude": "uint64_t timestamp;float[4] q;",
    "vehicle_visual_odometry": "uint64_t timestamp;uint64_t timestamp_sample;float[3] position;",
    "estimator_innovation_test_ratios": "uint64_t timestamp;float[2] ev_hpos;float ev_vpos;",
    "estimator_status_flags": "uint64_t timestamp;bool cs_ev_pos;bool cs_ev_yaw;bool cs_ev_hgt;",
    "estimator_status": "uint64_t timestamp;uint8_t reset_count_pos_ne;uint8_t reset_count_pod_d;"
                        "uint8_t reset_count_vel_ne;uint8_t reset_count_quat;",
}
PACK = {"sensor_combined": "<Q3fI3fI", "vehicle_attitude": "<Q4f", "vehicle_visual_odometry": "<QQ3f",
        "estimator_innovation_test_ratios": "<Q3f", "estimator_status_flags": "<Q???",
        "estimator_status": "<QBBBB"}


def _msg(kind, payload):
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def write_ulog(path, t0_us, data, info=(("char[8] ver_hw", b"PX4_SITL"),), formats=None, pack=None):
    """A ULog: data {topic: [tuple of values, time first]}, written in time order."""
    formats, pack = formats or FORMATS, pack or PACK
    out = [b"ULog\x01\x12\x35\x01" + struct.pack("<Q", t0_us), _msg("B", bytes(40))]
    out += [_msg("F", f"{name}:{fields}".encode()) for name, fields in formats.items()]
    out += [_msg("I", bytes([len(k)]) + k.encode() + v) for k, v in info]
    ids = {name: k for k, name in enumerate(formats)}
    out += [_msg("A", struct.pack("<BH", 0, k) + name.encode()) for name, k in ids.items()]
    rows = sorted(((r[0], k, name, r) for name, rs in data.items() for k, r in enumerate(rs)),
                  key=lambda x: (x[0], x[1]))
    out += [_msg("D", struct.pack("<H", ids[name]) + struct.pack(pack[name], *r)) for _, _, name, r in rows]
    with open(path, "wb") as f:
        f.write(b"".join(out))
    return path


def ulog_from_ekf2(events_csv, ekf_csv, out):
    """EVENTS.csv and EKF2.csv of the tool -> OUT.ulg; returns the number of ev lines."""
    imu, odo = [], []
    with open(events_csv) as f:
        for line in f:
            p = line.strip().split(",")
            if p[0] == "imu":
                t, dt = int(p[1]), float(p[2])
                d = [float(x) / dt for x in p[3:9]]
                imu.append((t, *d[:3], round(dt * 1e6), *d[3:], round(dt * 1e6)))
            elif p[0] == "ev":
                t = int(p[1])
                odo.append((t, t, float(p[2]), float(p[3]), float(p[4])))
    att, ratios, flags, status = [], [], [], []
    with open(ekf_csv) as f:
        for r in csv.DictReader(f):
            t = int(r["time_us"])
            att.append((t, *(float(r[k]) for k in ("qw", "qx", "qy", "qz"))))
            hpos = float(r["ev_pos_test_ratio"] or "nan")
            ratios.append((t, hpos, hpos, float(r["ev_hgt_test_ratio"] or "nan")))
            flags.append((t, r["ev_pos"] == "1", r["ev_yaw"] == "1", r["ev_hgt"] == "1"))
            status.append((t, *(int(r[k]) % 256 for k in ("resets_posNE", "resets_posD", "resets_velNE",
                                                          "resets_quat"))))
    write_ulog(out, imu[0][0], {"sensor_combined": imu, "vehicle_visual_odometry": odo,
                                "vehicle_attitude": att, "estimator_innovation_test_ratios": ratios,
                                "estimator_status_flags": flags, "estimator_status": status})
    return len(odo)


if __name__ == "__main__":
    print(ulog_from_ekf2(*sys.argv[1:4]), "ev samples")
