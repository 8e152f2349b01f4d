# The paper's scenario 1: MEMS-class rate gyros (constant and random drift 1 deg/h) and
# accelerometers with constant and random error 0.01 m/s^2. "Random" is read as white noise whose
# root PSD is the figure per sqrt(Hz) (docs/simulator.md); the filter's Q uses the same reading.
description: "paper scenario 1: MEMS gyros 1 deg/h, accelerometers 0.01 m/s^2"
imu_rate_hz: 200
gyro:
  bias_sd_degph: 1.0
  noise_degph_per_rthz: 1.0
accel:
  bias_sd_mps2: 0.01
  noise_mps2_per_rthz: 0.01
