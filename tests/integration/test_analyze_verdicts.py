"""The verdict of ``companion analyze`` on the real logs, judged against an ``imu:`` section of a
given config (the first shipped one: 10 deg/h/rtHz, 10 deg/h, 7e-4 m/s^2/rtHz, 0.05 m/s^2).

What a navigation engineer would say of each (../shared/data/real-logs/README.md):
- the PX4 SITL ULog: a simulated sensor (attention whatever else), the drift is tiny, but its
  simulated gyro is noisier (124 deg/h/rtHz) than the filter would assume: fail;
- the PX4 bench board: at rest 62 s, a gyro bias of hundreds of deg/h (575 on z) against the
  assumed 10: fail, with a suggested setting that covers it;
- the ansfl Xsens DOT: an uncalibrated consumer MEMS, 0.64 deg/s of gyro bias against the RTK
  attitude: fail, and a 120 Hz rate below what the service asks for;
- the ArduPilot tlog: a 1.2 Hz telemetry stream, nothing can be integrated: fail, exit 4.
"""

import json

import pytest

from companion import __main__ as companion_main
from tests.unit.test_readers import ANSFL_IMU, REAL_TLOG, SHARED_LOGS, SITL_ULOG

BENCH_FULL = SHARED_LOGS / "px4_real_auav-x21_bench_pyulog-sample.ulg"
IMU_10 = ("imu:\n  gyro_noise_dph_rthz: 10.0\n  gyro_bias_dph: 10.0\n  accel_noise_mps2_rthz: 7.0e-4\n"
          "  accel_bias_mps2: 0.05\n")


def analyze(log, tmp_path, capsys):
    cfg = tmp_path / "imu.yaml"
    cfg.write_text(IMU_10)
    out = tmp_path / "out"
    code = companion_main.main(["analyze", str(log), "--out", str(out), "--config", str(cfg)])
    summary = json.loads((out / "summary.json").read_text())
    text = (out / "report.md").read_text()
    mark = {"attention": "**attention**", "fail": "**FAIL**"}.get(summary["verdict"], "pass")
    assert text.splitlines()[2] == f"## Verdict: {mark}"
    checks = {c["name"]: c for c in summary["checks"]}
    assert f"companion analyze: verdict: {summary['verdict']}" in capsys.readouterr().out
    return code, summary, checks, text, out


def test_px4_sitl(tmp_path, capsys):
    code, s, checks, text, out = analyze(SITL_ULOG, tmp_path, capsys)
    assert code == 0 and s["verdict"] == "fail"
    assert s["info"]["hardware"] == "PX4_SITL" and s["info"]["sitl"] is True
    assert checks["real sensor"]["result"] == "attention"
    assert checks["free-inertial drift"]["result"] == "pass"
    assert checks["gyro noise density"]["result"] == "fail"
    nd = max(s["imu"]["gyro_allan_rad_s"]["noise_density"]) * 180 / 3.141592653589793 * 3600
    assert 100 < nd < 150
    assert s["imu"]["stationary_s"][1] <= 14.9  # before arming
    assert "hardware: PX4_SITL" in text and "SITL: yes" in text
    assert "| 0.000 | info | [px4] Startup script returned successfully |" in text
    for name in ("imu.png", "allan.png", "drift.png", "modes.png"):
        assert (out / name).exists(), name


@pytest.mark.skipif(not BENCH_FULL.exists(), reason="../shared is absent")
def test_px4_bench_board(tmp_path, capsys):
    code, s, checks, text, _ = analyze(BENCH_FULL, tmp_path, capsys)
    assert code == 0 and s["verdict"] == "fail"
    bias = checks["gyro bias"]
    assert bias["result"] == "fail" and "suggest `gyro_bias_dph: 1000`" in bias["why"]
    assert 500 < s["imu"]["gyro_bias_dph"][0] < 650
    assert s["info"] == {**s["info"], "hardware": "AUAV_X21", "sitl": False}
    # no position and a velocity never valid: said, not just "not in the log"
    assert "none (see the notes)" in text and "no vehicle_global_position" in text
    assert "height:" not in text  # no position: no height kind


def test_ansfl_xsens(tmp_path, capsys):
    code, s, checks, text, _ = analyze(ANSFL_IMU, tmp_path, capsys)
    assert code == 0 and s["verdict"] == "fail"
    assert checks["IMU rate"]["result"] == "attention"
    bias = checks["gyro bias"]
    assert bias["result"] == "fail" and "RTK reference's attitude" in bias["value"]
    assert 1500 < s["imu"]["gyro_bias_dph"][0] < 3000  # 0.4-0.8 deg/s (docs/logs.md)
    assert checks["reference"]["value"] == "RTK ground truth"
    assert "the reference position: GT latitude" in text and "the autopilot's position" not in text


@pytest.mark.skipif(not REAL_TLOG.exists(), reason="../shared is absent")
def test_ardupilot_tlog(tmp_path, capsys):
    code, s, checks, text, _ = analyze(REAL_TLOG, tmp_path, capsys)
    assert code == 4 and s["verdict"] == "fail"
    assert checks["IMU rate"]["result"] == "fail" and checks["GNSS"]["result"] == "attention"
    assert s["info"]["firmware"] == "APM:Copter V3.5.7 (b11c6af3)" and s["info"]["hardware"] == "PX4v3"
    assert "| at t, s | gap, s |" not in text  # no gaps table for a telemetry stream


def test_json_to_stdout_or_a_file(tmp_path, capsys):
    out = tmp_path / "out"
    assert companion_main.main(["analyze", str(ANSFL_IMU), "--out", str(out), "--duration", "2",
                                "--json", "-"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)  # stdout is the JSON alone; the summary lines on stderr
    assert summary == json.loads((out / "summary.json").read_text())
    assert "companion analyze: verdict: fail" in captured.err
    assert companion_main.main(["analyze", str(ANSFL_IMU), "--out", str(out), "--duration", "2",
                                "--json", str(tmp_path / "s.json")]) == 0
    assert json.loads((tmp_path / "s.json").read_text())["verdict"] == "fail"
    assert "companion analyze: verdict: fail" in capsys.readouterr().out


def test_airdata_csv_is_named_for_what_it_is(tmp_path, capsys):
    csv = tmp_path / "flight.csv"
    csv.write_text("time(millisecond),datetime(utc),latitude,longitude\n0,2022-07-07 08:10:25,32.8,34.9\n")
    assert companion_main.main(["analyze", str(csv), "--out", str(tmp_path / "out")]) == 2
    assert "a DJI Airdata CSV export" in capsys.readouterr().err
