# Default camera mount: 2 deg below the body x axis (the approach flies at -3 deg pitch and
# sees the landmarks 0.5-5 deg below the horizon), 0.5 m ahead of and 0.1 m below the IMU.
rpy_deg: [0.0, -2.0, 0.0]
r_cb_b_m: [0.5, 0.0, 0.1]
