"""IMU error models: what a real IMU adds to the ideal rates of :mod:`sitl.trajectory`.

Per sensor triad (gyro or accelerometer), per axis:

    measured = (I + S + M) ideal + b + g(t) + w,   then quantised to the LSB

* b: constant bias drawn per run, sd ``bias_sd`` (the paper's "constant drift");
* w: white noise of root PSD ``noise_psd`` (per sample at interval dt: ``psd / sqrt(dt)``);
* g(t): optional bias instability, first-order Gauss-Markov of steady-state sd
  ``instability_sd`` and correlation time ``instability_tau`` (exact discrete recursion);
* S: diagonal scale-factor errors, sd ``scale_factor_sd`` (fraction); M: off-diagonal
  misalignment / cross-coupling, sd ``misalignment_sd`` (rad), both drawn per run;
* quantisation to ``quantum`` (rad/s or m/s^2 per LSB; 0 for none), by rounding each sample.

Truth side: imports nothing of companion.
"""

import dataclasses

import numpy as np
import scipy.signal


@dataclasses.dataclass(frozen=True, slots=True)
class SensorErrors:
    """One triad's error model; units rad/s (gyro) or m/s^2 (accelerometer), PSDs per sqrt(Hz),
    tau in s, scale factor as a fraction, misalignment in rad."""

    bias_sd: float
    noise_psd: float
    instability_sd: float = 0.0
    instability_tau: float = 300.0
    scale_factor_sd: float = 0.0
    misalignment_sd: float = 0.0
    quantum: float = 0.0

    def __post_init__(self):
        for name in ("bias_sd", "noise_psd", "instability_sd", "scale_factor_sd",
                     "misalignment_sd", "quantum"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.instability_tau > 0.0:
            raise ValueError(f"instability_tau must be > 0 s, got {self.instability_tau}")


@dataclasses.dataclass(frozen=True, slots=True)
class ImuErrorModel:
    gyro: SensorErrors
    accel: SensorErrors

    def draw_biases(self, rng):
        """(gyro_bias_b (3,) rad/s, accel_bias_b (3,) m/s^2): the constant biases of one run."""
        return rng.normal(0.0, self.gyro.bias_sd, 3), rng.normal(0.0, self.accel.bias_sd, 3)

    def sample_rates(self, omega_ib_b, f_ib_b, dt, biases, rng):
        """Measured rates from ideal ones sampled every dt s: (n, 3) rad/s and (n, 3) m/s^2.

        biases: from :meth:`draw_biases`. Draws the run's scale factors, misalignments, noise
        and instability from rng (in a fixed order, so a seed gives one IMU).
        """
        return (_corrupt(omega_ib_b, self.gyro, biases[0], dt, rng),
                _corrupt(f_ib_b, self.accel, biases[1], dt, rng))


def _corrupt(ideal, errors, bias, dt, rng):
    n = ideal.shape[0]
    K = np.eye(3) + np.diag(rng.normal(0.0, errors.scale_factor_sd, 3))
    off = ~np.eye(3, dtype=bool)
    K[off] += rng.normal(0.0, errors.misalignment_sd, 6)
    out = ideal @ K.T + bias + rng.normal(0.0, errors.noise_psd / np.sqrt(dt), (n, 3))
    if errors.instability_sd > 0.0:
        phi = np.exp(-dt / errors.instability_tau)
        drive = rng.normal(0.0, errors.instability_sd * np.sqrt(1.0 - phi * phi), (n, 3))
        drive[0] = rng.normal(0.0, errors.instability_sd, 3)  # stationary from the start
        out += scipy.signal.lfilter([1.0], [1.0, -phi], drive, axis=0)
    if errors.quantum > 0.0:
        out = np.round(out / errors.quantum) * errors.quantum
    return out
