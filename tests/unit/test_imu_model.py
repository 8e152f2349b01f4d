"""IMU error models: each error term has the statistics it claims."""

import numpy as np
import pytest

from sitl.imu_model import ImuErrorModel, SensorErrors

N = 200_000
DT = 0.005


def corrupt(errors, rng, ideal=None):
    model = ImuErrorModel(errors, SensorErrors(0.0, 0.0))
    ideal = np.zeros((N, 3)) if ideal is None else ideal
    biases = model.draw_biases(rng)
    return model.sample_rates(ideal, np.zeros((N, 3)), DT, biases, rng)[0], biases[0]


def test_white_noise_has_its_psd(rng):
    out, _ = corrupt(SensorErrors(0.0, 1e-3), rng)
    # per-sample sd psd / sqrt(dt); the sample sd of 2e5 values is within 0.5 % (4 sd)
    np.testing.assert_allclose(out.std(axis=0), 1e-3 / np.sqrt(DT), rtol=0.005)
    # white: consecutive samples uncorrelated (|r| < 4 / sqrt(N))
    r = np.corrcoef(out[:-1, 0], out[1:, 0])[0, 1]
    assert abs(r) < 4 / np.sqrt(N)


def test_constant_bias_is_constant_and_drawn_per_run(rng):
    out, bias = corrupt(SensorErrors(1e-4, 0.0), rng)
    np.testing.assert_array_equal(out, np.broadcast_to(bias, out.shape))
    draws = np.array([ImuErrorModel(SensorErrors(1e-4, 0.0), SensorErrors(0.0, 0.0)).draw_biases(rng)[0]
                      for _ in range(2000)])
    assert draws.std() == pytest.approx(1e-4, rel=0.05)  # 6000 draws: 2 % sd


def test_bias_instability_is_a_stationary_gauss_markov_process(rng):
    out, _ = corrupt(SensorErrors(0.0, 0.0, instability_sd=2e-5, instability_tau=5.0), rng)
    # 1000 s at tau 5 s: ~100 independent stretches per axis, 300 in all: sd within ~10 %
    assert out.std() == pytest.approx(2e-5, rel=0.12)
    lag = int(5.0 / DT)
    r = np.mean([np.corrcoef(out[:-lag, i], out[lag:, i])[0, 1] for i in range(3)])
    assert r == pytest.approx(np.exp(-1.0), abs=0.1)


def test_scale_factor_misalignment_and_quantisation(rng):
    ideal = np.tile([0.5, 0.0, 0.0], (N, 1))
    model = ImuErrorModel(SensorErrors(0.0, 0.0, scale_factor_sd=1e-3, misalignment_sd=2e-3, quantum=1e-4),
                          SensorErrors(0.0, 0.0))
    outs = np.array([model.sample_rates(ideal[:10], ideal[:10], DT, (np.zeros(3), np.zeros(3)), rng)[0][0]
                     for _ in range(3000)])
    # x reads 0.5 (1 + s), y and z read 0.5 m with s ~ 1e-3, m ~ 2e-3, then rounded to 1e-4
    assert (outs[:, 0] - 0.5).std() == pytest.approx(0.5e-3, rel=0.1)
    assert outs[:, 1].std() == pytest.approx(1e-3, rel=0.1)
    np.testing.assert_allclose(outs / 1e-4, np.round(outs / 1e-4), atol=1e-9)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="noise_psd"):
        SensorErrors(0.0, -1.0)
    with pytest.raises(ValueError, match="instability_tau"):
        SensorErrors(0.0, 0.0, instability_tau=0.0)
