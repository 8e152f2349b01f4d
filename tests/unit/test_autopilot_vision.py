"""The PX4 side of our vision, from a ULog written here (what PX4's logger writes of the topics
companion.logs.autopilot_vision reads): vehicle_visual_odometry, the EV innovation test ratios,
the EV fusion flags and the reset counters; and its text messages and header.
"""

import struct

import numpy as np
import pytest

from companion.logs import autopilot_vision, readers

T0_US = 1_000_000  # the header's timestamp: the log's t = 0
FORMATS = {
    "sensor_combined": "uint64_t timestamp;float[3] gyro_rad;uint32_t gyro_integral_dt;"
                       "float[3] accelerometer_m_s2;uint32_t accelerometer_integral_dt;",
    "vehicle_attitude": "uint64_t timestamp;float[4] q;",
    "vehicle_visual_odometry": "uint64_t timestamp;uint64_t timestamp_sample;float[3] position;",
    "estimator_innovation_test_ratios": "uint64_t timestamp;float[2] ev_hpos;float ev_vpos;",
    "estimator_status_flags": "uint64_t timestamp;bool cs_ev_pos;bool cs_ev_yaw;",
    "estimator_status": "uint64_t timestamp;uint8_t reset_count_pos_ne;",
}
PACK = {"sensor_combined": "<Q3fI3fI", "vehicle_attitude": "<Q4f", "vehicle_visual_odometry": "<QQ3f",
        "estimator_innovation_test_ratios": "<Q3f", "estimator_status_flags": "<Q??",
        "estimator_status": "<QB"}


def _msg(kind, payload):
    return struct.pack("<HB", len(payload), ord(kind)) + payload


def write_ulog(path, data, messages=()):
    """A ULog of FORMATS: data {topic: [tuple of values]} in time order per topic; messages
    [(t_us, level char, text)]."""
    out = [b"ULog\x01\x12\x35\x01" + struct.pack("<Q", T0_US),
           _msg("B", bytes(8) + bytes(8) + bytes(24))]
    for name, fields in FORMATS.items():
        out.append(_msg("F", f"{name}:{fields}".encode()))
    for key, value in (("char[10] ver_hw", b"PX4_FMU_V5"), ("char[3] sys_name", b"PX4")):
        out.append(_msg("I", bytes([len(key)]) + key.encode() + value))
    ids = {name: k for k, name in enumerate(FORMATS)}
    for name, k in ids.items():
        out.append(_msg("A", struct.pack("<BH", 0, k) + name.encode()))
    rows = sorted(((r[0], name, r) for name, rs in data.items() for r in rs), key=lambda x: x[0])
    texts = sorted(messages)
    for t, name, r in rows:
        while texts and texts[0][0] <= t:
            tt, level, text = texts.pop(0)
            out.append(_msg("L", struct.pack("<BQ", ord(level), tt) + text.encode()))
        out.append(_msg("D", struct.pack("<H", ids[name]) + struct.pack(PACK[name], *r)))
    path.write_bytes(b"".join(out))
    return path


def px4_flight(path):
    """20 s: IMU at 100 Hz, vision at 30 Hz from 5 to 15 s, EV test ratios at 10 Hz (1.5 from 10
    to 11 s, else 0.5), EV position fused from 6 s, one position reset at 12 s."""
    imu = [(T0_US + k * 10_000, 0.0, 0.0, 0.0, 10_000, 0.0, 0.0, -9.8, 10_000) for k in range(2001)]
    att = [(T0_US + k * 50_000, 1.0, 0.0, 0.0, 0.0) for k in range(401)]
    odo = [(T0_US + 5_000_000 + k * 33_333, T0_US + 5_000_000 + k * 33_333 - 20_000, 1.0, 2.0, -3.0)
           for k in range(301)]
    ratios = [(T0_US + k * 100_000, 1.5 if 100 <= k < 110 else 0.5, 0.2, 0.3) for k in range(200)]
    flags = [(T0_US + k * 100_000, k >= 60, False) for k in range(200)]
    status = [(T0_US + k * 100_000, 0 if k < 120 else 1) for k in range(200)]
    return write_ulog(path, {"sensor_combined": imu, "vehicle_attitude": att, "vehicle_visual_odometry": odo,
                             "estimator_innovation_test_ratios": ratios, "estimator_status_flags": flags,
                             "estimator_status": status},
                      [(T0_US + 6_000_000, "6", "[ekf2] starting vision pos fusion"),
                       (T0_US + 10_500_000, "4", "[ekf2] vision position rejected")])


def test_px4_vision_fusion_read_from_its_ulog(tmp_path):
    log = readers.read_log(px4_flight(tmp_path / "px4.ulg"))
    assert log.info["hardware"] == "PX4_FMU_V5" and log.info["sitl"] is False
    assert log.info["t0_boot_us"] == T0_US
    assert log.messages[1] == (pytest.approx(10.5), "warning", "[ekf2] vision position rejected")
    v = autopilot_vision.summary(log)
    assert v["received"] == 301 and v["source"] == "vehicle_visual_odometry"
    assert v["rate_hz"] == pytest.approx(30.0, rel=1e-3)
    assert v["t"][0] == pytest.approx(5.0)
    tr = v["test_ratio"]
    # samples from 5 to 14.99 s (the last vision): 100, of which 10 above 1
    assert tr["above_1"] == pytest.approx(10 / 100) and tr["median"] == pytest.approx(0.5)
    assert v["fused_fraction"] == pytest.approx(90 / 100) and v["cs_ev_yaw_fraction"] == 0.0
    assert v["resets"]["reset_count_pos_ne"] == 1
    text = "\n".join(autopilot_vision.markdown(v, "px4.ulg"))
    assert "10.0 % above 1 (rejected)" in text and "reset_count_pos_ne 1" in text


def test_px4_log_analysed_with_its_vision(tmp_path):
    from companion.logs import analyze

    report = analyze.analyze(px4_flight(tmp_path / "px4.ulg"), tmp_path / "out", csv=True)
    text = (tmp_path / "out" / "report.md").read_text()
    assert "## The autopilot's side (px4.ulg)" in text and (tmp_path / "out" / "vision.png").exists()
    assert "| 10.500 | warning | [ekf2] vision position rejected |" in text
    import json

    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    checks = {c["name"]: c["result"] for c in s["checks"]}
    assert checks["vision received by the autopilot"] == "pass"
    assert checks["autopilot's innovation test"] == "attention"  # 10 % rejected
    assert checks["autopilot fused vision"] == "pass" and s["verdict"] == report.verdict
    assert np.isfinite(s["imu"]["rate_hz"])
    # --csv: every plotted series, a header of names with units
    csv = tmp_path / "out" / "csv"
    rows = (csv / "vision_test_ratio.csv").read_text().splitlines()
    assert rows[0] == "t_s,test_ratio" and len(rows) == 1 + 100
    assert (csv / "imu.csv").read_text().splitlines()[0] == (
        "t_s,gyro_x_deg_s,gyro_y_deg_s,gyro_z_deg_s,accel_x_m_s2,accel_y_m_s2,accel_z_m_s2")
    assert len((csv / "vision_received.csv").read_text().splitlines()) == 1 + 301
    assert '"warning","[ekf2] vision position rejected"' in (csv / "messages.csv").read_text()


def test_the_guards_of_the_side_by_side(tmp_path):
    import dataclasses

    from companion.errors import InputFileError
    from companion.logs import analyze, session_analysis

    log = readers.read_log(px4_flight(tmp_path / "px4.ulg"))
    # the log's boot clock through TIMESYNC: autopilot 5 s ahead of companion, t0_ns 1 s
    rows = [(2_000_000_000, True, 5_000_000_000, 1000), (3_000_000_000, True, 5_000_000_000, 1000)]
    v = session_analysis._autopilot_side(log, rows, 1_000_000_000)
    # vision from the log's 5 s = boot 6 s = companion 1 s = 0 s from the session's start
    assert v["t_first"] == pytest.approx(0.0, abs=1e-9)
    # a log without a boot clock (a tlog), or a session whose TIMESYNC never converged: refused
    no_clock = dataclasses.replace(log, info={**log.info, "t0_boot_us": None})
    with pytest.raises(InputFileError, match="not the autopilot's boot clock"):
        session_analysis._autopilot_side(no_clock, rows, 0)
    with pytest.raises(InputFileError, match="TIMESYNC never converged"):
        session_analysis._autopilot_side(log, [(0, False, 0, None)], 0)
    # --autopilot-log goes with a session, --config with a log
    with pytest.raises(InputFileError, match="goes with a session"):
        analyze.analyze(tmp_path / "px4.ulg", tmp_path / "out", autopilot_log=tmp_path / "px4.ulg")
    with pytest.raises(InputFileError, match="are for autopilot logs"):
        analyze.analyze(tmp_path, tmp_path / "out", config="companion.yaml")
