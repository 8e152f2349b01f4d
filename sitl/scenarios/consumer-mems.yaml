# Beyond the paper: the consumer MEMS IMU of a current ArduPilot/PX4 flight controller, modelled
# on TDK InvenSense ICM-42688-P (datasheet DS-000347): gyro noise 2.8 mdps/sqrt(Hz), accel noise
# 70 ug/sqrt(Hz), 16-bit output at +-2000 dps / +-16 g (quantum 0.061 dps, 0.488 mg).
# The raw factory offsets (+-0.5 dps, +-20 mg) are not what the SINS starts with: it takes the
# autopilot's in-flight bias estimates at hand-over, so the biases below are the residuals of
# that estimate (assumed: 10 deg/h, 5 mg), with a bias instability typical of this class
# (assumed: 5 deg/h and 0.5 mg, correlation 300 s) and post-calibration scale-factor (0.1 %) and
# cross-axis (1 mrad) residuals. The filter models the biases as random walks with the
# instability's drive and does not model scale factor or misalignment.
description: "consumer MEMS (ICM-42688-P class) with residual biases after autopilot hand-over"
imu_rate_hz: 200
gyro:
  bias_sd_degph: 10.0
  noise_degph_per_rthz: 10.08        # 2.8e-3 deg/s/sqrt(Hz)
  instability_sd_degph: 5.0
  instability_tau_s: 300.0
  scale_factor_ppm: 1000.0
  misalignment_mrad: 1.0
  quantum_dps: 0.061
accel:
  bias_sd_mps2: 0.049                # 5 mg
  noise_mps2_per_rthz: 6.86e-4       # 70 ug/sqrt(Hz)
  instability_sd_mps2: 0.0049        # 0.5 mg
  instability_tau_s: 300.0
  scale_factor_ppm: 1000.0
  misalignment_mrad: 1.0
  quantum_mps2: 4.79e-3
