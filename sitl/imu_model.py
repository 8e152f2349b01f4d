"""IMU error models: what a real IMU adds to the ideal rates of :mod:`sitl.trajectory`.

This first model carries a per-axis constant bias drawn per run and white noise, the paper's
sensor error model (``delta_omega_i = delta_omega_i0 + w_i``). Noise is given as a root PSD:
a sampled rate at interval dt gets a per-sample sigma of ``psd / sqrt(dt)``.

Truth side: imports only companion.frames and companion.earth (here: nothing of companion).
"""

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True, slots=True)
class ImuErrorModel:
    """gyro_bias_sd rad/s, gyro_noise_psd rad/s/sqrt(Hz), accel_bias_sd m/s^2,
    accel_noise_psd m/s^2/sqrt(Hz): per-axis one-sigma bias and white-noise root PSD."""

    gyro_bias_sd: float
    gyro_noise_psd: float
    accel_bias_sd: float
    accel_noise_psd: float

    def draw_biases(self, rng):
        """(gyro_bias_b (3,) rad/s, accel_bias_b (3,) m/s^2) for one run."""
        return rng.normal(0.0, self.gyro_bias_sd, 3), rng.normal(0.0, self.accel_bias_sd, 3)

    def sample_rates(self, omega_ib_b, f_ib_b, dt, biases, rng):
        """Measured rates from ideal ones: (n, 3) rad/s and (n, 3) m/s^2 sampled every dt s."""
        gyro_bias, accel_bias = biases
        n = omega_ib_b.shape[0]
        scale = 1.0 / np.sqrt(dt)
        return (omega_ib_b + gyro_bias + rng.normal(0.0, self.gyro_noise_psd * scale, (n, 3)),
                f_ib_b + accel_bias + rng.normal(0.0, self.accel_noise_psd * scale, (n, 3)))
