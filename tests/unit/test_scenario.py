"""Scenario files: the shipped ones load, bad ones are refused with file and key."""

import math

import numpy as np
import pytest

from companion.errors import ConfigError
from sitl import scenario
from companion.photogrammetry.pose import table1_sd


def test_shipped_scenarios_and_the_papers_reading():
    assert scenario.scenario_names() == ["consumer-mems", "fog", "mems"]
    mems = scenario.load_scenario("mems")
    deg_h = math.radians(1.0) / 3600.0
    assert mems.imu.gyro.bias_sd == pytest.approx(deg_h) and mems.imu.gyro.noise_psd == pytest.approx(deg_h)
    assert mems.imu.accel.bias_sd == 0.01 and mems.imu_rate_hz == 200.0
    assert scenario.load_scenario("fog").imu.gyro.bias_sd == pytest.approx(0.1 * deg_h)
    config = scenario.filter_config(mems)
    # the filter is told the same reading of the "random drift"
    assert config.imu_noise.gyro_noise_psd == mems.imu.gyro.noise_psd
    assert config.level_sd == pytest.approx(0.01 / 9.80665)
    consumer = scenario.filter_config(scenario.load_scenario("consumer-mems"))
    assert consumer.imu_noise.gyro_bias_walk_psd > 0.0


@pytest.mark.parametrize("text, key", [
    ("imu_rate_hz: 200\ngyro: {bias_sd_degph: 1, noise_degph_per_rthz: 1}\n", "accel"),
    ("imu_rate_hz: 200\ngyro: {bias_sd_degph: 1, noise_degph_per_rthz: 1, bogus: 2}\n"
     "accel: {bias_sd_mps2: 0.01, noise_mps2_per_rthz: 0.01}\n", "gyro.bogus"),
    ("imu_rate_hz: -1\ngyro: {bias_sd_degph: 1, noise_degph_per_rthz: 1}\n"
     "accel: {bias_sd_mps2: 0.01, noise_mps2_per_rthz: 0.01}\n", "imu_rate_hz"),
    ("imu_rate_hz: 200\ngyro: {bias_sd_degph: one, noise_degph_per_rthz: 1}\n"
     "accel: {bias_sd_mps2: 0.01, noise_mps2_per_rthz: 0.01}\n", "gyro.bias_sd_degph"),
])
def test_bad_scenario_files_name_the_key_and_file(tmp_path, text, key):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        scenario.load_scenario(path)
    assert info.value.key == key and str(path) in str(info.value)


def test_unknown_scenario_lists_the_shipped_ones():
    with pytest.raises(ConfigError, match="consumer-mems, fog, mems"):
        scenario.load_scenario("nonesuch")


def test_table_mode_sigma_matches_table_1_at_0_100_500_and_1000_m():
    sd = np.array([table1_sd(d) for d in (0.0, 500.0, 1000.0)]).T
    assert table1_sd(100.0)[0] == pytest.approx(7.8)  # the gate test's fix range
    np.testing.assert_allclose(sd[0], [2.0, 31.0, 60.0])
    np.testing.assert_allclose(sd[1], [1.5, 23.25, 45.0])
    np.testing.assert_allclose(np.degrees(sd[2]), [0.5, 1.75, 3.0])
    np.testing.assert_allclose(np.degrees(sd[3]), [0.1, 0.8, 1.5])
    np.testing.assert_allclose(np.degrees(sd[4]), [0.25, 1.125, 2.0])
