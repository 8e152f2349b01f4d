"""companion.logs.imu_stats and verdict: known answers on synthetic IMUs.

White noise of root PSD N read through the overlapping Allan deviation gives N / sqrt(tau)
(IEEE Std 952, annex C); a constant bias is its own mean at rest; a flat top is clipping; the
verdict is its worst check and suggests a setting above what was measured.
"""

import math

import numpy as np
import pytest

from companion.logs import imu_stats, verdict
from companion.logs.readers import ImuStream, Solution, Track

RATE_HZ = 200.0


def still_imu(rng, seconds=60.0, gyro_psd=1e-3, accel_psd=2e-3, gyro_bias=(1e-3, -2e-3, 3e-3),
              increments=False, t0=0.0):
    """A level IMU at rest: omega = bias + white noise, f = (0, 0, -g) + white noise."""
    n = int(seconds * RATE_HZ)
    t = t0 + np.arange(n) / RATE_HZ
    sd_w, sd_f = gyro_psd * math.sqrt(RATE_HZ), accel_psd * math.sqrt(RATE_HZ)
    w = np.array(gyro_bias) + sd_w * rng.standard_normal((n, 3))
    f = np.array([0.0, 0.0, -imu_stats.G0]) + sd_f * rng.standard_normal((n, 3))
    if increments:
        return ImuStream(t, w / RATE_HZ, f / RATE_HZ, True, "test")
    return ImuStream(t, w, f, False, "test")


def test_allan_of_white_noise_gives_its_density(rng):
    x = 0.01 * math.sqrt(RATE_HZ) * rng.standard_normal((200_000, 3))
    a = imu_stats.allan(x, 1.0 / RATE_HZ)
    assert a.noise_density == pytest.approx(np.full(3, 0.01), rel=0.03)
    expected = 0.01 / np.sqrt(a.tau)
    short = a.tau <= 10.0  # the estimate's own scatter grows with tau
    assert np.allclose(a.adev[short], expected[short, None], rtol=0.1)
    # white noise has no flat bottom within the data: the minimum is at the longest tau
    assert a.bound


def test_overlapping_adev_of_a_known_sequence():
    # x = +1, -1, +1, ... : the m = 1 clusters differ by 2 each step -> avar = 4 / 2 = 2
    x = np.tile([1.0, -1.0], 50)[:, None]
    assert imu_stats.overlapping_adev(x, 1.0, [1])[0, 0] == pytest.approx(math.sqrt(2.0))
    assert np.isnan(imu_stats.overlapping_adev(x, 1.0, [60])[0, 0])  # 2 m > n


@pytest.mark.parametrize("increments", [False, True])
def test_a_still_segment_its_bias_and_its_noise(rng, increments):
    imu = still_imu(rng, increments=increments)
    segments = imu_stats.stationary_segments(imu)
    assert segments[0][0] == 0.0 and segments[0][1] > 59.0
    rest = imu_stats.at_rest(imu, segments[0])
    assert rest["gyro_mean"] == pytest.approx([1e-3, -2e-3, 3e-3], abs=2e-4)
    assert rest["accel_norm_minus_g"] == pytest.approx(0.0, abs=1e-3)
    g, a = imu_stats.allan_of_segment(imu, segments[0])
    assert g.noise_density == pytest.approx(np.full(3, 1e-3), rel=0.1)
    assert a.noise_density == pytest.approx(np.full(3, 2e-3), rel=0.1)
    # armed time is never still
    assert imu_stats.stationary_segments(imu, armed=[(20.0, 70.0)])[0][1] < 20.0


def test_motion_is_not_still_and_vibration_ignores_slow_manoeuvres(rng):
    imu = still_imu(rng, seconds=20.0)
    w = imu.gyro_b.copy()
    w[:, 2] += 0.5 * np.sin(imu.t)  # a slow yaw swing of 0.5 rad/s
    f = imu.accel_b.copy()
    f[:, 0] += 3.0 * np.sin(0.5 * imu.t)  # and a slow surge of 3 m/s^2
    moving = ImuStream(imu.t, w, f, False, "test")
    assert imu_stats.stationary_segments(moving) == [] or \
        all(b - a < 3.0 for a, b in imu_stats.stationary_segments(moving))
    _, vib = imu_stats.vibration(moving)
    # the white noise's own sd (2e-3 * sqrt(200) = 0.028), not the surge's 2 m/s^2
    assert np.max(vib) < 0.05


def test_clipping_is_a_flat_top(rng):
    imu = still_imu(rng, seconds=5.0)
    f = imu.accel_b.copy()
    f[100:140, 2] = -16 * imu_stats.G0  # 40 samples at the +-16 g range
    assert imu_stats.clipping(ImuStream(imu.t, imu.gyro_b, f, False, "test")).tolist() == [0, 0, 40]
    assert imu_stats.clipping(imu).tolist() == [0, 0, 0]
    assert imu_stats.clipping(still_imu(rng, seconds=1.0, increments=True)) is None


def test_biases_implied_by_the_autopilots_attitude(rng):
    # the autopilot's attitude stays level: the gyro's bias is what it took out
    imu = still_imu(rng, seconds=30.0, gyro_psd=1e-4)
    t = np.arange(0.0, 30.0, 0.02)
    att = Track(t, np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1)), "test")
    vel = Track(t, np.zeros((len(t), 3)), "test")
    b = imu_stats.implied_biases(imu, Solution(None, "msl", vel, att))
    assert b["windows"] == 5
    assert b["gyro_b"] == pytest.approx([1e-3, -2e-3, 3e-3], abs=5e-5)
    assert b["accel_n"] == pytest.approx([0.0, 0.0, 0.0], abs=2e-3)
    assert imu_stats.implied_biases(imu, Solution(None, "msl", None, None)) is None


def test_verdict_is_the_worst_check_and_suggests_a_setting():
    checks = [verdict.Check("a", verdict.PASS, "", ""), verdict.Check("b", verdict.ATTENTION, "", "")]
    assert verdict.overall(checks) == "attention" and verdict.overall([]) == "pass"
    assert verdict.overall(checks + [verdict.Check("c", verdict.FAIL, "", "")]) == "fail"
    c = verdict._against("gyro bias", 575.0, 10.0, "gyro_bias_dph", "deg/h", "at rest")
    assert c.result == "fail" and "suggest `gyro_bias_dph: 1000`" in c.why
    assert verdict._against("gyro bias", 15.0, 10.0, "gyro_bias_dph", "deg/h", "").result == "attention"
    assert verdict._against("gyro bias", 5.0, 10.0, "gyro_bias_dph", "deg/h", "").result == "pass"
    assert [verdict._nice_up(x) for x in (0.7, 1.0, 1.5, 3.0, 862.0)] == [1.0, 1.0, 2.0, 5.0, 1000.0]
    as_json = verdict.as_json(checks)
    assert as_json["verdict"] == "attention" and as_json["checks"][1]["name"] == "b"


def test_imu_settings_from_a_config(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("imu: {gyro_bias_dph: 300}\n")
    s = verdict.imu_settings(path)
    assert s["gyro_bias_dph"] == 300.0 and s["gyro_noise_dph_rthz"] == 10.0 and s["file"] == str(path)


def test_a_bias_from_few_windows_fails_no_verdict():
    st = {"gyro_bias_dph": (500.0, "against the autopilot's attitude"), "bias_windows": 1}
    settings = {**verdict.IMU_KEYS}
    (c,) = verdict.sensor_checks(st, settings)
    assert c.result == "attention" and c.why.startswith("from 1 window(s) only")
    (c,) = verdict.sensor_checks({**st, "bias_windows": 3}, settings)
    assert c.result == "fail"


def test_imu_checks_of_a_telemetry_stream_and_of_gaps():
    from companion.logs.analyze import ImuTiming

    class Log:
        info, format, gps, messages = {}, "tlog", None, ((10.0, "critical", "GPS Glitch"),)

    slow = ImuTiming(1.25, 0.8, (), 0)
    checks = verdict.imu_checks(Log(), slow, None, "too slow", {}, verdict.IMU_KEYS, 0.5)
    assert [c.name for c in checks] == ["IMU rate", "GNSS"] and checks[0].result == "fail"
    gappy = ImuTiming(200.0, 0.005, ((3.0, 0.6),), 0)
    checks = {c.name: c for c in verdict.imu_checks(Log(), gappy, None, "no run", {}, verdict.IMU_KEYS, 0.5)}
    assert checks["IMU gaps"].result == "fail" and checks["free-inertial drift"].result == "attention"
