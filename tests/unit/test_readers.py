"""companion.logs.readers: each format's conversion to our frames and units, and bad files.

DataFlash and tlog files are written here (the DataFlash writer is also the integration tests'):
their values are known, so the conversions are checked against them exactly. The ULog and ansfl
files are the real ones in tests/data (see its README); the ArduPilot tlog is read from
../shared when it is there.
"""

import math
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from companion import earth, frames
from companion.errors import InputFileError
from companion.logs import readers

DATA = Path(__file__).resolve().parents[1] / "data"
SHARED_LOGS = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "real-logs"
SITL_ULOG = DATA / "px4_SITL_takeoff-rtl-land_pyulog-sample_px4_events.ulg"
BENCH_ULOG = DATA / "px4_real_auav-x21_bench_pyulog-sample_first639762.ulg"
ANSFL_IMU = DATA / "ansfl_straightline_path1_xsens-imu1_120hz.csv"
ANSFL_GT = DATA / "ansfl_straightline_path1_gt_rtk_10hz.csv"
REAL_TLOG = SHARED_LOGS / "ardupilot_copter357_pixhawk_6xAUTOland_2018-09-25.tlog"


# -- a DataFlash writer -------------------------------------------------------------------------

# name: (type id, format, columns), in ArduPilot's format characters (c: int16 x 100, C: uint16
# x 100, L: int32 x 1e7, M: the mode byte); the layouts are cut-down versions of ArduPilot's own
DF_FORMATS = {
    "MSG": (10, "QZ", "TimeUS,Message"),
    "IMU": (20, "QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"),
    "IMT": (21, "QBfffffffff", "TimeUS,I,DelT,DelvT,DelaT,DelAX,DelAY,DelAZ,DelVX,DelVY,DelVZ"),
    "ATT": (22, "QccccCC", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw"),
    "POS": (23, "QLLfff", "TimeUS,Lat,Lng,Alt,RelHomeAlt,RelOriginAlt"),
    "XKF1": (24, "QBcccfff", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD"),
    "MODE": (25, "QMBB", "TimeUS,Mode,ModeNum,Rsn"),
    "ARM": (26, "QBIB", "TimeUS,ArmState,ArmChecks,Method"),
    "GPS": (27, "QBBIHB", "TimeUS,I,Status,GMS,GWk,NSats"),  # DFReader reads GMS/GWk
    "NKF1": (28, "Qcccfff", "TimeUS,Roll,Pitch,Yaw,VN,VE,VD"),  # EKF2, no core field
    "ATTX": (29, "Qcc", "TimeUS,DesRoll,Roll"),  # a layout without Pitch/Yaw, named ATT below
    # the autopilot's side of our vision (cut down): VISION_POSITION_ESTIMATE received, EKF3's
    # position test ratio and innovations, the source-set events
    "VISP": (30, "QQQffffffffBB", "TimeUS,RTimeUS,CTimeUS,PX,PY,PZ,Roll,Pitch,Yaw,PErr,AErr,Rst,Ign"),
    "XKF4": (31, "QBffff", "TimeUS,C,SV,SP,SH,SM"),
    "XKF3": (32, "QBfff", "TimeUS,C,IPN,IPE,IPD"),
    "EV": (33, "QB", "TimeUS,Id"),
    "XKFS": (35, "QBB", "TimeUS,C,SS"),
    "PARM": (34, "QNf", "TimeUS,Name,Value"),
}
_DF_STRUCT = {"Q": "Q", "B": "B", "f": "f", "c": "h", "C": "H", "L": "i", "M": "b", "I": "I", "H": "H",
              "Z": "64s", "N": "16s"}
_DF_SCALE = {"c": 100.0, "C": 100.0, "L": 1e7}


def df_record(name, *values):
    """One DataFlash record: header a3 95, type, the packed values (scaled as the format says)."""
    type_id, fmt, _ = DF_FORMATS[name]
    packed = []
    for ch, v in zip(fmt, values, strict=True):
        if ch in _DF_SCALE:
            v = int(round(v * _DF_SCALE[ch]))
        elif ch in "ZN":
            v = v.encode()
        packed.append(v)
    return b"\xa3\x95" + bytes([type_id]) + struct.pack("<" + "".join(_DF_STRUCT[c] for c in fmt),
                                                         *packed)


def df_fmt_records():
    """The FMT record of FMT itself, then one per message of DF_FORMATS."""
    out = [b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", 0x80, 89, b"FMT", b"BBnNZ",
                                         b"Type,Length,Name,Format,Columns")]
    for name, (type_id, fmt, columns) in DF_FORMATS.items():
        length = 3 + struct.calcsize("<" + "".join(_DF_STRUCT[c] for c in fmt))
        out.append(b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", type_id, length, name.encode(),
                                                 fmt.encode(), columns.encode()))
    return out


STATION = {"lat_deg": 47.3977419, "lon_deg": 8.5455938, "h_m": 488.0,
           "rpy_deg": (2.0, -3.0, 30.0)}  # angles exactly representable in centidegrees


def stationary_records(*, duration_s=30.0, rate_hz=200.0, imt=False, t0_us=5_000_000):
    """The records of a vehicle standing still at STATION with an ideal IMU (earth rate and
    -g in body axes): FMT, MSG (ArduCopter), MODE/ARM, IMU or IMT, ATT, POS, XKF1, GPS.
    Returns (list of record bytes, omega_ib_b (3,), f_ib_b (3,))."""
    lat = math.radians(STATION["lat_deg"])
    C_nb = frames.C_nb_from_euler(*np.radians(STATION["rpy_deg"]))
    omega_ib_b = C_nb.T @ earth.omega_ie_n(lat)
    f_ib_b = -C_nb.T @ earth.gravity_n(lat, STATION["h_m"])
    recs = df_fmt_records()
    recs.append(df_record("MSG", t0_us, "ArduCopter V4.5.0 (test)"))
    recs.append(df_record("MODE", t0_us, 5, 5, 0))  # LOITER
    n = int(duration_s * rate_hz)
    dt_us = int(round(1e6 / rate_hz))
    roll, pitch, yaw = STATION["rpy_deg"]
    for k in range(n + 1):
        t_us = t0_us + k * dt_us
        if imt:
            dt = dt_us * 1e-6
            recs.append(df_record("IMT", t_us, 0, dt, dt, dt, *(omega_ib_b * dt), *(f_ib_b * dt)))
        else:
            recs.append(df_record("IMU", t_us, 0, *omega_ib_b, *f_ib_b))
            recs.append(df_record("IMU", t_us, 1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))  # instance 1
        if k % int(rate_hz / 10) == 0:
            recs.append(df_record("ATT", t_us, 0.0, roll, 0.0, pitch, 0.0, yaw))
            recs.append(df_record("XKF1", t_us, 0, roll, pitch, yaw, 0.0, 0.0, 0.0))
            recs.append(df_record("XKF1", t_us, 1, 0.0, 0.0, 0.0, 9.0, 9.0, 9.0))  # core 1
            recs.append(df_record("POS", t_us, STATION["lat_deg"], STATION["lon_deg"],
                                  STATION["h_m"], 0.0, 0.0))
            recs.append(df_record("GPS", t_us, 0, 3, 0, 0, 12))
        if k == int(rate_hz):
            recs.append(df_record("ARM", t_us, 1, 0, 0))
        if k == int(2 * rate_hz):
            recs.append(df_record("MODE", t_us, 9, 9, 0))  # LAND
    return recs, omega_ib_b, f_ib_b


def write_dataflash(path, records):
    path.write_bytes(b"".join(records))
    return path


@pytest.fixture(scope="module")
def stationary_bin(tmp_path_factory):
    recs, omega, f = stationary_records(duration_s=5.0)
    return write_dataflash(tmp_path_factory.mktemp("df") / "still.bin", recs), recs, omega, f


def test_dataflash_imu_solution_modes_as_written(stationary_bin):
    path, recs, omega, f = stationary_bin
    log = readers.read_log(path)
    assert log.format == "DataFlash" and log.truncated is None
    assert log.notes == ()  # DFReader found nothing odd to say
    imu = log.imu
    # instance 0 only, at 200 Hz, t from the first TimeUS; float32 in the file: 1e-7 relative
    assert not imu.increments and imu.source == "IMU[0]"
    assert len(imu.t) == 1001 and imu.t[0] == 0.0 and np.allclose(np.diff(imu.t), 0.005)
    np.testing.assert_allclose(imu.gyro_b, np.tile(omega, (1001, 1)), rtol=1e-6)
    np.testing.assert_allclose(imu.accel_b, np.tile(f, (1001, 1)), rtol=1e-6)
    sol = log.solution
    assert sol.height == "msl"
    lat, lon, h = sol.position.at(1.23)
    # int32 degE7: 1e-7 deg (1 cm) resolution
    assert math.degrees(lat) == pytest.approx(STATION["lat_deg"], abs=1e-7)
    assert math.degrees(lon) == pytest.approx(STATION["lon_deg"], abs=1e-7)
    assert h == STATION["h_m"]
    assert sol.velocity.source.startswith("XKF1") and np.all(sol.velocity.values == 0.0)
    C_nb = frames.C_nb_from_euler(*np.radians(STATION["rpy_deg"]))
    np.testing.assert_allclose(frames.C_from_q(sol.q_nb_at(2.345)), C_nb, atol=1e-12)
    # ArduCopter's mode numbers (MSG names the vehicle); armed from the ARM record at 1 s
    assert [(m.t, m.mode, m.armed) for m in log.modes] == [(0.0, "LOITER", False),
                                                          (2.0, "LAND", True)]
    assert log.gps.values[0].tolist() == [3.0, 12.0]


def test_dataflash_imt_gives_increments_bridging_a_missing_record(tmp_path):
    recs, omega, f = stationary_records(duration_s=1.0, imt=True)
    imt = [i for i, r in enumerate(recs) if r[2] == DF_FORMATS["IMT"][0]]
    del recs[imt[50]]  # record 50 never logged: record 51's mean rate covers 10 ms
    log = readers.read_log(write_dataflash(tmp_path / "imt.bin", recs))
    imu = log.imu
    assert imu.increments and imu.source == "IMT[0]" and len(imu.t) == 200
    span = np.diff(imu.t, prepend=imu.t[0] - 0.005)
    assert span[50] == pytest.approx(0.010)
    np.testing.assert_allclose(imu.gyro_b, omega * span[:, None], rtol=1e-6)
    np.testing.assert_allclose(imu.accel_b, f * span[:, None], rtol=1e-6)


def _df_offsets(recs):
    return np.cumsum([0] + [len(r) for r in recs])


def test_dataflash_cut_is_read_to_its_last_whole_record(stationary_bin, tmp_path):
    _, recs, _, _ = stationary_bin
    data = b"".join(recs)
    ends = _df_offsets(recs)
    cut = int(ends[-40]) + 7  # seven bytes into a record
    path = tmp_path / "cut.bin"
    path.write_bytes(data[:cut])
    log = readers.read_log(path)
    assert log.truncated.offset == ends[-40] and log.truncated.size == cut
    assert "cut after 7" in log.truncated.problem
    assert len(log.imu.t) < 1001


def test_dataflash_garbage_tail_is_a_cut_but_garbage_inside_is_corruption(stationary_bin,
                                                                            tmp_path, rng):
    _, recs, _, _ = stationary_bin
    data = b"".join(recs)
    tail = rng.integers(0, 256, 600, dtype=np.uint8).tobytes()
    path = tmp_path / "tail.bin"
    path.write_bytes(data + tail)
    assert readers.read_log(path).truncated.offset == len(data)
    ends = _df_offsets(recs)
    bad = int(ends[len(recs) // 2])
    path.write_bytes(data[:bad] + b"\x00\x00" + data[bad + 2:])
    with pytest.raises(InputFileError) as exc:
        readers.read_log(path)
    assert str(exc.value).startswith(f"{path}: at byte {bad}: no record header")
    assert "corrupt" in str(exc.value)


def test_dataflash_undefined_type_and_wrong_start(tmp_path):
    recs = df_fmt_records()
    path = tmp_path / "x.bin"
    path.write_bytes(b"".join(recs) + b"\xa3\x95\x63" + bytes(40) + b"".join(recs[1:4]))
    with pytest.raises(InputFileError, match=rf"at byte {len(b''.join(recs))}: record type 99 "
                                             "was not defined"):
        readers.read_log(path)
    path.write_bytes(b"PK\x03\x04 a zip file")
    with pytest.raises(InputFileError, match="at byte 0: not a DataFlash log"):
        readers.read_log(path)


def test_dataflash_ekf2_velocity_missing_imu_and_unknown_layouts(tmp_path):
    fmts = df_fmt_records()
    base = fmts + [df_record("ATT", 1000, 0, 1, 0, 2, 0, 3), df_record("ATT", 2000, 0, 1, 0, 2, 0, 3),
                   df_record("POS", 1000, 47.0, 8.0, 400.0, 0, 0),
                   df_record("POS", 2000, 47.0, 8.0, 400.0, 0, 0)]
    path = tmp_path / "x.bin"
    write_dataflash(path, base)
    with pytest.raises(InputFileError, match="no IMU in the log"):
        readers.read_log(path)
    imu = [df_record("IMU", 1000 + 5000 * k, 0, 0, 0, 0, 0, 0, -9.8) for k in range(3)]
    write_dataflash(path, base + imu + [df_record("NKF1", 1000, 1, 2, 3, 4.0, 5.0, 6.0),
                                        df_record("NKF1", 2000, 1, 2, 3, 4.0, 5.0, 6.0)])
    vel = readers.read_log(path).solution.velocity
    assert vel.source == "NKF1 VN/VE/VD" and vel.values[0].tolist() == [4.0, 5.0, 6.0]
    # an ATT without Pitch and Yaw: a layout we do not read, said so
    type_id, fmt, cols = DF_FORMATS["ATTX"]
    att_fmt = b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", DF_FORMATS["ATT"][0], 3 + 12, b"ATT",
                                            fmt.encode(), cols.encode())
    odd = [r for r in fmts if r[3:5] != bytes([DF_FORMATS["ATT"][0], 3 + 20])] + [att_fmt]
    rec = b"\xa3\x95" + bytes([DF_FORMATS["ATT"][0]]) + struct.pack("<Qhh", 1000, 0, 100)
    write_dataflash(path, odd + imu + [rec, rec])
    with pytest.raises(InputFileError, match="the ATT records have no field 'Pitch'"):
        readers.read_log(path)
    # an FMT record declaring a length shorter than a header
    bad_fmt = b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", 77, 2, b"BAD", b"", b"")
    write_dataflash(path, fmts + [bad_fmt] + imu * 3)
    with pytest.raises(InputFileError, match="an FMT record with length 2"):
        readers.read_log(path)
    # a format character pymavlink does not know (the fuzz campaign's find: its bare Exception)
    odd_char = b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", 78, 3 + 8, b"ODD", b"QY", b"TimeUS,X")
    write_dataflash(path, fmts + [odd_char] + imu * 3)
    with pytest.raises(InputFileError, match="pymavlink cannot read its formats"):
        readers.read_log(path)


def test_track_keeps_increasing_finite_samples_only():
    tr = readers._track([0.0, 1.0, 1.0, 0.5, 2.0, 3.0], [[0], [1], [9], [9], [np.nan], [3]], "x")
    assert tr.t.tolist() == [0.0, 1.0, 3.0] and tr.values[:, 0].tolist() == [0.0, 1.0, 3.0]
    assert readers._track([0.0], [[1.0]], "x") is None


# -- ULog ---------------------------------------------------------------------------------------

def test_ulog_sitl_increments_are_the_logged_means_times_the_interval():
    from pyulog import ULog

    log = readers.read_log(SITL_ULOG)
    raw = {d.name: d.data for d in ULog(str(SITL_ULOG), ["sensor_combined"]).data_list}
    sc = raw["sensor_combined"]
    imu = log.imu
    assert imu.increments and imu.source == "sensor_combined" and len(imu.t) == len(sc["timestamp"])
    assert 1.0 / np.median(np.diff(imu.t)) == pytest.approx(250.0)
    dt = np.diff(imu.t)
    gyro = np.column_stack([sc[f"gyro_rad[{i}]"] for i in range(3)])
    accel = np.column_stack([sc[f"accelerometer_m_s2[{i}]"] for i in range(3)])
    # uint32 microseconds in this layout: the first row's own 4000 us interval
    np.testing.assert_allclose(imu.gyro_b[0], gyro[0] * 4e-3, rtol=1e-6)
    np.testing.assert_allclose(imu.gyro_b[1:], gyro[1:] * dt[:, None], rtol=1e-6)
    np.testing.assert_allclose(imu.accel_b[1:], accel[1:] * dt[:, None], rtol=1e-6)
    # at rest before take-off: |f| = g (simulated) over 4 ms
    assert np.linalg.norm(imu.accel_b[100]) == pytest.approx(9.8 * 0.004, rel=0.01)


def test_ulog_sitl_solution_and_the_flight_modes():
    log = readers.read_log(SITL_ULOG)
    sol = log.solution
    assert sol.height == "ellipsoidal" and "alt_ellipsoid" in sol.position.source
    lat, lon, h = sol.position.values[0]
    assert (math.degrees(lat), math.degrees(lon)) == pytest.approx((47.397742, 8.545594), abs=1e-5)
    assert h == pytest.approx(487.99, abs=0.01)
    assert abs(np.linalg.norm(sol.q_nb_at(5.0)) - 1.0) < 1e-12
    # ../shared/data/real-logs/README.md: armed (take-off) 14.9 s, RTL 22.1 s, disarmed 30.1 s
    modes = [(round(m.t, 1), m.mode, m.armed) for m in log.modes]
    assert modes[1:] == [(14.9, "AUTO_TAKEOFF", True), (21.3, "AUTO_LOITER", True),
                         (22.1, "AUTO_RTL", True), (30.1, "AUTO_LOITER", False)]
    assert set(log.gps.values[:, 0]) == {0.0, 2.0, 3.0}


def test_ulog_2016_layout_bench_board_without_global_position():
    log = readers.read_log(BENCH_ULOG)
    imu = log.imu
    # the intervals are float seconds in this layout: a uint32-us reading would make the
    # increments a million times too small
    assert np.median(np.linalg.norm(imu.accel_b, axis=1)) == pytest.approx(9.7 * 0.004, rel=0.05)
    assert log.solution.position is None and log.solution.velocity is None
    assert log.solution.attitude is not None
    assert log.modes == (readers.ModeChange(log.modes[0].t, "MANUAL", False),)
    # one interval of 4 records never logged; its increment is the next record's mean times it
    dt = np.diff(imu.t)
    k = int(np.argmax(dt)) + 1
    assert dt[k - 1] > 0.01
    assert np.linalg.norm(imu.accel_b[k]) / dt[k - 1] == pytest.approx(9.7, rel=0.1)
    assert any("bridged" in n for n in log.notes)


def test_ulog_cut_and_corrupt(tmp_path):
    data = SITL_ULOG.read_bytes()
    path = tmp_path / "cut.ulg"
    cut = len(data) // 2
    path.write_bytes(data[:cut])
    log = readers.read_log(path)
    good = log.truncated.offset
    assert cut - 3 - 10000 < good <= cut and log.truncated.size == cut
    assert readers._ulog_step(data, good) is not None  # a whole message starts there
    assert log.imu.t[-1] < 20.0
    path.write_bytes(data[:good] + bytes(64) + data[good + 64:])
    with pytest.raises(InputFileError, match=rf"at byte {good}: no ULog message type.*corrupt"):
        readers.read_log(path)
    path.write_bytes(data[:10])
    with pytest.raises(InputFileError, match="at byte 0: not a ULog"):
        readers.read_log(path)


def test_ulog_unsubscribed_data_no_imu_and_incompatible_flags(tmp_path):
    data = SITL_ULOG.read_bytes()
    ofs = 16
    while data[ofs + 2] != ord("D"):
        ofs = readers._ulog_step(data, ofs)
    definitions_end = 16
    while data[definitions_end + 2] != ord("A"):
        definitions_end = readers._ulog_step(data, definitions_end)
    path = tmp_path / "x.ulg"
    path.write_bytes(data[:ofs + 3] + b"\xff\x7f" + data[ofs + 5:])
    with pytest.raises(InputFileError, match=rf"at byte {ofs}: data for message id 32767, never "
                                             "subscribed.*corrupt"):
        readers.read_log(path)
    path.write_bytes(data[:definitions_end])  # formats and info, no data
    with pytest.raises(InputFileError, match="no IMU in the log .no sensor_combined topic"):
        readers.read_log(path)
    assert data[18] == ord("B")  # the flag bits: compat[8], incompat[8], appended offsets
    path.write_bytes(data[:27] + b"\x02" + data[28:])
    with pytest.raises(InputFileError, match="at byte 16: pyulog cannot read it: Unknown incompat"):
        readers.read_log(path)


# -- tlog ---------------------------------------------------------------------------------------

def write_tlog(path, rng, *, cut=None, n_imu=200):
    """A tlog of an ArduCopter (system 1) and a GCS (system 255): HIGHRES_IMU at 50 Hz, RAW_IMU,
    GLOBAL_POSITION_INT and ATTITUDE at 10 Hz, HEARTBEAT at 1 Hz (LOITER, then AUTO armed at
    2 s). Receive time = boot time + 1000 s + a link lag of 5 to 15 ms.
    Returns (record offsets, boot times of the HIGHRES_IMU samples)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    records, offsets, boots = [], [], []

    def add(mav, msg, boot_s):
        rx_us = int(round((boot_s + 1000.0 + 0.005 + 0.01 * rng.random()) * 1e6))
        records.append(struct.pack(">Q", rx_us) + msg.pack(mav))

    for k in range(n_imu):
        boot = 3.0 + 0.02 * k
        if k % 50 == 0:
            armed, mode = (128, 3) if boot >= 5.0 else (0, 5)
            add(ap, ap.heartbeat_encode(2, 3, 1 | armed, mode, 4, 3), boot)
            add(gcs, gcs.heartbeat_encode(6, 8, 0, 0, 0, 3), boot)
        boots.append(boot)
        add(ap, ap.highres_imu_encode(round(boot * 1e6), 0.1, 0.2, -9.8, 0.01, -0.02, 0.03,
                                      0, 0, 0, 0, 0, 0, 0, 0x3F), boot)
        if k % 5 == 0:
            add(ap, ap.raw_imu_encode(round(boot * 1e6), 1000, 0, 0, 10, 0, 0, 0, 0, 0), boot)
            add(ap, ap.global_position_int_encode(round(boot * 1e3), 473977419, 85455938, 488000,
                                                  10000, 100, -200, 50, 0), boot)
            add(ap, ap.attitude_encode(round(boot * 1e3), 0.1, -0.05, 1.0, 0, 0, 0), boot)
    offsets = np.cumsum([0] + [len(r) for r in records])
    data = b"".join(records)
    path.write_bytes(data if cut is None else data[:cut])
    return offsets, np.array(boots)


def test_tlog_highres_imu_on_the_receive_clock_and_the_autopilot_only(tmp_path, rng):
    path = tmp_path / "flight.tlog"
    _, boots = write_tlog(path, rng)
    log = readers.read_log(path)
    imu = log.imu
    assert log.format == "tlog" and imu.source == "HIGHRES_IMU" and not imu.increments
    # the boot clock's intervals, moved by one offset onto the receive clock (t = 0 at the
    # first record, a HEARTBEAT sent with the first IMU sample): the least-delayed IMU message
    # sets the offset, so the first sample is within the lag spread (10 ms) of t = 0
    np.testing.assert_allclose(np.diff(imu.t), np.diff(boots), atol=1e-9)
    assert abs(imu.t[0]) < 0.0101
    np.testing.assert_allclose(imu.gyro_b[0], (0.01, -0.02, 0.03), rtol=1e-6)
    np.testing.assert_allclose(imu.accel_b[0], (0.1, 0.2, -9.8), rtol=1e-6)
    sol = log.solution
    assert sol.height == "msl" and sol.position.values[0][2] == 488.0
    np.testing.assert_allclose(sol.velocity.values[0], (1.0, -2.0, 0.5))
    np.testing.assert_allclose(frames.C_from_q(sol.attitude.values[0]),
                               frames.C_nb_from_euler(0.1, -0.05, 1.0), atol=1e-7)
    assert [(m.mode, m.armed) for m in log.modes] == [("LOITER", False), ("AUTO", True)]
    assert any("system 1" in n for n in log.notes)


def test_tlog_raw_imu_scaled_as_the_live_path(tmp_path, rng):
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    recs = [struct.pack(">Q", 10**15 + k) + ap.raw_imu_encode(1000 * k, 1000, -500, 0, 10, 0, -20,
                                                               0, 0, 0).pack(ap)
            for k in range(3)]
    path = tmp_path / "raw.tlog"
    path.write_bytes(b"".join(recs))
    imu = readers.read_log(path).imu
    assert imu.source == "RAW_IMU"
    # mG and mrad/s, with ArduPilot's GRAVITY_MSS
    np.testing.assert_allclose(imu.accel_b[0], (9.80665, -4.903325, 0.0))
    np.testing.assert_allclose(imu.gyro_b[0], (0.01, 0.0, -0.02))


def test_tlog_cut_and_crc(tmp_path, rng):
    path = tmp_path / "cut.tlog"
    offsets, _ = write_tlog(path, rng)
    data = path.read_bytes()
    cut = int(offsets[300]) + 20
    path.write_bytes(data[:cut])
    assert readers.read_log(path).truncated.offset == offsets[300]
    # one payload byte of a HIGHRES_IMU (record 301) changed: its CRC fails, records follow
    k = 301
    assert data[offsets[k] + 8 + 7] == 105  # MAVLink 2 message id of HIGHRES_IMU
    spoiled = bytearray(data)
    spoiled[offsets[k] + 8 + 20] ^= 0xFF
    path.write_bytes(bytes(spoiled))
    with pytest.raises(InputFileError, match=rf"at byte {offsets[k]}: invalid MAVLink CRC.*corrupt"):
        readers.read_log(path)


def test_tlog_not_a_tlog_no_imu_and_refused_samples(tmp_path):
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    path = tmp_path / "x.tlog"
    path.write_bytes(b"\x00" * 8 + b"\x42" + bytes(40))
    with pytest.raises(InputFileError, match="at byte 0: not a tlog: no MAVLink packet start"):
        readers.read_log(path)
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    beat = struct.pack(">Q", 10**15) + ap.heartbeat_encode(2, 3, 1, 5, 4, 3).pack(ap)
    spoiled = bytearray(beat)
    spoiled[-3] ^= 0xFF
    path.write_bytes(bytes(spoiled) + beat)
    with pytest.raises(InputFileError, match="at byte 0: not a tlog: invalid MAVLink CRC"):
        readers.read_log(path)
    path.write_bytes(beat * 3)
    with pytest.raises(InputFileError, match="no IMU in the log .no HIGHRES_IMU"):
        readers.read_log(path)
    imu = [struct.pack(">Q", 10**15 + k) + ap.highres_imu_encode(
        1000 * k, 0, 0, -9.8, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0x3F if k != 2 else 0x07).pack(ap)
        for k in range(5)]
    path.write_bytes(beat + b"".join(imu))
    log = readers.read_log(path)
    assert len(log.imu.t) == 4 and "HIGHRES_IMU: refused 1 incomplete_sample" in log.notes


@pytest.mark.skipif(not REAL_TLOG.exists(), reason="../shared is absent (the tlog has no licence "
                                                   "and is not copied into the project)")
def test_real_ardupilot_tlog():
    log = readers.read_log(REAL_TLOG)
    # ../shared/data/real-logs/README.md: RAW_IMU 1627 at 1.2 Hz; armed 462.6 s, AUTO 466.6 s
    assert log.imu.source == "RAW_IMU" and len(log.imu.t) == 1627
    assert 1.0 / np.median(np.diff(log.imu.t)) == pytest.approx(1.25, abs=0.05)
    first_armed = next(m for m in log.modes if m.armed)
    first_auto = next(m for m in log.modes if m.mode == "AUTO" and m.armed)
    assert first_armed.t == pytest.approx(462.6, abs=0.2)
    assert first_auto.t == pytest.approx(466.6, abs=0.2)
    # at rest at the start: RAW_IMU's z reads -g (FRD, about 1 g in mG)
    assert log.imu.accel_b[0][2] == pytest.approx(-9.8, abs=0.3)


# -- the ansfl pair -----------------------------------------------------------------------------

def test_ansfl_axes_against_the_drones_own_attitude():
    """Independent of the SINS: the IMU's mean specific force in FRD must be what the drone's
    attitude and RTK velocity say, C_bn (a_n - g_n), averaged over the segment.

    Tolerance 0.3 m/s^2 per axis: the uncorrected mounting (about 1 deg: 0.17 m/s^2 of
    gravity) plus a consumer MEMS accelerometer's offset (about 0.1 m/s^2: |f| averages 9.68
    where g is 9.80)."""
    log = readers.read_log(ANSFL_IMU)
    sol = log.solution
    assert log.imu.t[0] == 0.0 and sol.position.t[0] == 0.0 and sol.position.t[-1] == 23.8
    t = sol.velocity.t
    a_n = np.diff(sol.velocity.values, axis=0) / np.diff(t)[:, None]
    lat, _, h = sol.position.values[0]
    f_b = [frames.C_from_q(sol.q_nb_at(t[i])).T @ (a_n[i] - earth.gravity_n(lat, h))
           for i in range(len(a_n))]
    inside = (log.imu.t >= t[0]) & (log.imu.t < t[-1])
    np.testing.assert_allclose(log.imu.accel_b[inside].mean(0), np.mean(f_b, 0), atol=0.3)
    # the gyros: deg/s -> rad/s; the attitude changes by at most tens of degrees over 24 s
    assert np.abs(log.imu.gyro_b.mean(0)).max() < math.radians(2.0)


def test_ansfl_partner_cut_and_bad_lines(tmp_path):
    imu = tmp_path / "x_xsens-imu1_120hz.csv"
    data = ANSFL_IMU.read_bytes()
    imu.write_bytes(data)
    with pytest.raises(InputFileError, match="x_gt_rtk_10hz.csv: cannot read the ground truth"):
        readers.read_log(imu)
    (tmp_path / "x_gt_rtk_10hz.csv").write_bytes(ANSFL_GT.read_bytes())
    lines = data.split(b"\n")
    cut = len(b"\n".join(lines[:101])) + 1 + 25  # 25 bytes into line 102
    imu.write_bytes(data[:cut])
    log = readers.read_log(imu)
    assert log.truncated.offset == cut - 25 and "line 102 cut" in log.truncated.problem
    assert len(log.imu.t) == 100
    bad = b"\n".join(lines[:50] + [lines[50].replace(b",", b";", 1)] + lines[51:])
    imu.write_bytes(bad)
    offset = len(b"\n".join(lines[:50])) + 1
    with pytest.raises(InputFileError, match=rf"at byte {offset}: line 51: 9 fields, expected 10"):
        readers.read_log(imu)
    with pytest.raises(InputFileError, match="ground-truth file of an ansfl pair: give its IMU"):
        readers.read_log(tmp_path / "x_gt_rtk_10hz.csv")
    assert readers.ansfl_partner(os.path.join("d", "IMU_3.csv")) == os.path.join("d", "GTExtended.csv")
    other = tmp_path / "imu.csv"
    other.write_bytes(data)
    with pytest.raises(InputFileError, match="is found with its ground truth by its name"):
        readers.read_log(other)
    imu.write_bytes(data)
    gt = ANSFL_GT.read_bytes()
    (tmp_path / "x_gt_rtk_10hz.csv").write_bytes(gt[:-30])  # the last line cut
    with pytest.raises(InputFileError, match=r"x_gt_rtk_10hz.csv: at byte \d+: line 240 cut"):
        readers.read_log(imu)


# -- common -------------------------------------------------------------------------------------

def test_empty_unknown_and_folder(tmp_path, rng):
    for name in ("a.bin", "a.ulg", "a.tlog", "a.csv", "a.dat"):
        (tmp_path / name).write_bytes(b"")
        with pytest.raises(InputFileError, match="at byte 0: empty file"):
            readers.read_log(tmp_path / name)
    (tmp_path / "a.dat").write_bytes(b"hello world, not a log")
    with pytest.raises(InputFileError, match="at byte 0: not a log format read here"):
        readers.read_log(tmp_path / "a.dat")
    with pytest.raises(InputFileError, match="is a folder"):
        readers.read_log(tmp_path)
    with pytest.raises(InputFileError, match="cannot read"):
        readers.read_log(tmp_path / "missing.bin")
    # without a known extension the first bytes decide
    (tmp_path / "sitl.log").write_bytes(SITL_ULOG.read_bytes()[:200_000])
    assert readers.read_log(tmp_path / "sitl.log").format == "ULog"
    recs, _, _ = stationary_records(duration_s=0.1)
    write_dataflash(tmp_path / "df.log", recs)
    assert readers.read_log(tmp_path / "df.log").format == "DataFlash"
    write_tlog(tmp_path / "t.log", rng, n_imu=5)
    assert readers.read_log(tmp_path / "t.log").format == "tlog"
    (tmp_path / "a_xsens-imu1_120hz.txt").write_bytes(ANSFL_IMU.read_bytes()[:3000])
    with pytest.raises(InputFileError, match="is found with its ground truth by its name"):
        readers.read_log(tmp_path / "a_xsens-imu1_120hz.txt")  # read as ansfl, named otherwise


def test_track_and_solution_interpolate():
    t = np.array([0.0, 1.0, 2.0])
    pos = readers.Track(t, np.array([[0.1, 0.2, 10.0], [0.1, 0.2, 12.0], [0.1, 0.2, 16.0]]), "p")
    vel = readers.Track(t, np.array([[1.0, 0, 0], [3.0, 0, 0], [3.0, 0, 0]]), "v")
    q0 = frames.q_from_C(frames.C_nb_from_euler(0.0, 0.0, 0.0))
    q1 = frames.q_from_C(frames.C_nb_from_euler(0.0, 0.0, 0.2))
    att = readers.Track(t, np.array([q0, q1, q1]), "a")
    sol = readers.Solution(pos, "msl", vel, att)
    nav = sol.nav_state(0.5)
    assert nav.h == 11.0 and nav.v_eb_n[0] == 2.0
    # normalised linear interpolation of quaternions 0.2 rad apart: yaw 0.1 to 1e-4 rad
    assert nav.rpy[2] == pytest.approx(0.1, abs=1e-4)
    assert pos.covers(2.0) and not pos.covers(2.01) and not pos.covers(-0.01)


def test_dataflash_vision_records_and_the_source_set_events(tmp_path):
    """VISP, XKF4, XKF3 and EV are kept for the autopilot's side of our vision; a MSG naming the
    firmware and the board is the header."""
    from companion.logs import autopilot_vision

    recs, _, _ = stationary_records(duration_s=4.0)
    recs.append(df_record("MSG", 5_000_000, "CubeOrange 0041002B 3030510E 37383339"))
    for k in range(30):  # 10 Hz from 6 s: every fifth rejected by EKF3 (test ratio 2)
        t_us = 6_000_000 + k * 100_000
        recs.append(df_record("VISP", t_us, t_us - 20_000, t_us - 30_000, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0,
                              0.2, 0.05, 0, 0))
        recs.append(df_record("XKF4", t_us + 5_000, 0, 0.1, 2.0 if k % 5 == 0 else 0.3, 0.2, 0.1))
        recs.append(df_record("XKF3", t_us + 5_000, 0, 0.3, 0.4, 0.1))
    recs.append(df_record("EV", 6_500_000, 86))  # source set secondary
    recs += [df_record("XKFS", 6_000_000, 0, 0), df_record("XKFS", 6_500_000, 0, 1)]
    log = readers.read_log(write_dataflash(tmp_path / "vision.bin", recs))
    assert log.info["firmware"] == "ArduCopter V4.5.0 (test)" and log.info["hardware"] == "CubeOrange"
    assert log.info["sitl"] is False and log.info["t0_boot_us"] == 5_000_000
    v = autopilot_vision.summary(log)
    assert v["received"] == 30 and v["source"] == "VISP"
    assert v["rate_hz"] == pytest.approx(10.0)
    assert v["t"][0] == pytest.approx(1.0)  # s from the log's start (its first TimeUS, 5 s)
    assert v["test_ratio"]["above_1"] == pytest.approx(6 / 29, abs=0.04)
    assert v["innovation"] == pytest.approx(np.full(len(v["innovation"]), 0.5))
    assert v["events"] == [(pytest.approx(1.5), "XKFS source set 2"),
                           (pytest.approx(1.5), "source set secondary")]
    assert v["fused_fraction"] == 1.0


def test_dataflash_of_ardupilot_sitl_is_said_so(tmp_path):
    """The simulator's SIM_ parameters mark an ArduPilot SITL log."""
    recs, _, _ = stationary_records(duration_s=1.0)
    log = readers.read_log(write_dataflash(tmp_path / "real.bin", recs + [df_record("PARM", 5_000_000,
                                                                                   "ATC_RAT_RLL_P", 0.1)]))
    assert log.info["sitl"] is False
    sim = recs + [df_record("PARM", 5_000_000, "SIM_SPEEDUP", 1.0)]
    assert readers.read_log(write_dataflash(tmp_path / "sitl.bin", sim)).info["sitl"] is True
