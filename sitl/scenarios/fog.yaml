# The paper's scenario 2: fibre-optic gyros (constant and random drift 0.1 deg/h), the same
# accelerometers as scenario 1 (0.01 m/s^2 constant and random).
description: "paper scenario 2: fibre-optic gyros 0.1 deg/h, accelerometers 0.01 m/s^2"
imu_rate_hz: 200
gyro:
  bias_sd_degph: 0.1
  noise_degph_per_rthz: 0.1
accel:
  bias_sd_mps2: 0.01
  noise_mps2_per_rthz: 0.01
