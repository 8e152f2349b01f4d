# companion service configuration: every key, with its default. Heights are ellipsoidal (WGS-84).
mavlink:
  # MAVProxy-style: udpin:HOST:PORT (listen; reply to whoever talks), udpout:HOST:PORT, tcp:HOST:PORT,
  # or a serial device DEVICE,BAUD (e.g. /dev/ttyAMA0,921600: raw 8N1, no flow control; a standard
  # termios speed)
  connection: udpin:0.0.0.0:14550
  system_id: null          # our MAVLink system id; null: the autopilot's (component is 197, VIO)
  imu_message: auto        # auto (HIGHRES_IMU when it comes, else RAW_IMU) | HIGHRES_IMU | RAW_IMU |
                           # SCALED_IMU (millisecond time stamps: accepted with a warning)
  imu_rate_hz: 200         # asked for with MAV_CMD_SET_MESSAGE_INTERVAL
  signing_key: null        # MAVLink 2 signing key file (64 hex digits, or a passphrase as MAVProxy's
                           # `signing setup` takes; mode 0600): we sign all we send and drop every
                           # unsigned or wrongly signed message (docs/security.md); null: no signing
camera:
  detections: udpin:127.0.0.1:14600   # pixel detections, one JSON object per frame:
                                      # {"time_usec": capture time on the autopilot's IMU clock,
                                      #  "uv_px": [[u, v] of R, [u, v] of G, [u, v] of B]}
                                      # (an entry null: that landmark was not found)
  source: null             # camera frames (the detector runs here): sitl:HOST:PORT (the simulator's
                           # stream), frames:FOLDER (image files + frames.csv time_usec,file on the
                           # autopilot's IMU clock), or an OpenCV VideoCapture device/file/stream
                           # (/dev/video0, 0, rtsp://..., video.mp4); null: detections only
  latency_s: 0.05          # capture to arrival of a VideoCapture frame (the others carry their time)
  calibration: null        # OpenCV calibration file (cv2.FileStorage); null: the shipped default
  landmarks: null          # landmarks.yaml (touchdown-frame NED); null: the shipped default
  mount: {rpy_deg: [0.0, -2.0, 0.0], r_cb_b_m: [0.5, 0.0, 0.1], sd_deg: 0.2}  # sd_deg: the
                           # alignment's one sigma per axis (a mount measured, not calibrated)
  # the fix noise budget (docs/photogrammetry.md "Noise budget"): each term goes into every fix's
  # covariance; the filter scales them up (within filter.r_scale_max) when the fixes scatter more
  detection_sigma_px: 1.0  # one-sigma of a landmark centroid: the detections stream's, and the floor
                           # of the detector's own (its pixel noise alone: JPEG, blur, edge sampling
                           # and the disc's print are not in it)
  focal_sd: 0.01           # the calibration's focal length, relative one sigma (fx, fy together)
  principal_point_sd_px: 3.0   # the calibration's cx, cy, one sigma each
  time_sd_ms: 10.0         # a frame's capture time, one sigma (exposure, trigger, clock jitter, a
                           # rolling shutter's readout): at the vehicle's speed and body rate it
                           # moves the whole pose
touchdown:                 # the surveyed touchdown point: the landmark frame's origin
  lat_deg: 55.0
  lon_deg: 37.0
  h_m: 150.0               # ellipsoidal
imu:                       # the filter's belief about the autopilot's IMU (HIGHRES_IMU as it comes:
                           # the autopilot's boot calibration removed, nothing of its EKF's biases);
                           # defaults for a consumer MEMS board (ICM-20689/BMI088 class, datasheet
                           # noise with vibration margin; turn-on biases as the real logs show)
  gyro_noise_dph_rthz: 30.0   # 0.008 deg/s/rtHz
  gyro_bias_dph: 720.0     # 0.2 deg/s: a PX4 bench board's log shows 0.08-0.16 deg/s
  accel_noise_mps2_rthz: 2.0e-3
  accel_bias_mps2: 0.1
filter:
  fusion_horizon_s: 0.5    # how late a camera fix may arrive and still be fused at its capture time
  gate_probability: 0.999  # chi-square NIS gate
  measurements: 6          # 6: x, y, z, roll, pitch, yaw; 5: the paper's (no height)
  r_scale_max: 16.0        # the largest factor the consistency monitor puts on the fixes' covariance
                           # (variance: 4x in sigma) when they scatter more than it says
  reset_after_s: 5.0       # fixes refused this long while the last reset_fixes of them agree among
  reset_fixes: 10          # themselves: the filter is reset to the camera (reset_counter + 1)
  transfer_alignment: true  # while the autopilot's GNSS solution is trusted, fuse it (position, velocity,
                           # attitude at 2 Hz) so that our IMU's biases are learnt before the camera
                           # takes over; false: restart the SINS from it every second while idle
  baro_aiding: true        # SCALED_PRESSURE aids the SINS's vertical channel (5 s loop): with
                           # measurements 6 once the fixes end, referred to the last fix's height;
                           # with 5 from alignment on, referred to the height there
output:
  rate_hz: 30              # output instants per second of the autopilot's IMU time, while fusing
  mode: fused              # fused: the SINS+filter solution at rate_hz | camera: each accepted fix
                           # alone, stamped at its capture (no VISION_SPEED_ESTIMATE)
  messages: [VISION_POSITION_ESTIMATE, VISION_SPEED_ESTIMATE]   # at each instant; also ODOMETRY,
                           # ATT_POS_MOCAP, GPS_INPUT, LANDING_TARGET (docs/service.md: who reads which)
  frame: ekf_origin        # NED about the autopilot's EKF origin (GPS_GLOBAL_ORIGIN) | touchdown
  local_frame: auto        # ekf_origin's arithmetic: auto = the autopilot's own, from its HEARTBEAT
                           # (PX4: its map projection, 6371 km sphere; ArduPilot: its Location
                           # arithmetic, 6378.1 km; any other stack: tangent) | px4 | ardupilot |
                           # tangent (the WGS-84 tangent plane) - docs/autopilot-setup.md
  set_origin: false        # true: an autopilot without an EKF origin gets the touchdown point
                           # (SET_GPS_GLOBAL_ORIGIN, MSL through its GPS undulation, every 5 s)
  shadow: false            # true: compute and log, send no vision (first flights)
  pos_sd_limit_m: 10.0     # no output while the position sigma is larger
  pos_sd_floor_m: 0.2      # added in quadrature to the sent position sigma: calibration, mount and
                           # survey errors and the correlated part of the fixes' errors, which the
                           # filter cannot see (ArduPilot floors at VISO_POS_M_NSE = 0.2 m anyway)
  min_fixes: 5             # accepted fixes before the first output
  max_rejected_streak: 5   # no output after this many fixes in a row the filter (or P3P's prior check)
                           # refused; frames without a fix (landmarks out of view) do not count
  coast_limit_s: null      # no output this long after the last accepted fix; null: the output coasts
                           # on the SINS (said in STATUSTEXT) as long as its position sigma is within
                           # pos_sd_limit_m (the landmarks leave the view near touchdown)
  decision_height_m: 30.0  # an output stop below this height above the touchdown point is said to
                           # be final: the landing continues without vision
  go_around: false         # true: that stop asks the autopilot for MAV_CMD_DO_GO_AROUND (once)
service:
  state_dir: /var/lib/companion   # the persisted reset_counter (relative: to this file's folder)
  log_interval_s: 10.0     # counters to the log
  status_socket: /run/companion/status.sock  # Unix socket `companion status` reads (relative: to
                                             # this file's folder; systemd: RuntimeDirectory=companion)
recording:                 # every session: calls into the core, events, a tlog (companion replay/analyze)
  dir: /var/log/companion  # null: off (relative: to this file's folder; systemd: LogsDirectory=)
  max_part_mb: 64          # parts rotate at this size
  max_total_mb: 2048       # the oldest sessions are deleted beyond this
  frames_every: 0          # keep every Nth camera frame as JPEG in the session (0: none)
