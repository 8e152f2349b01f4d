"""The simulated camera: what the landmark detector would report for each frame of the approach.

Detections mode (this module): for every frame at ``frame_rate_hz`` on the simulated clock, the
true camera pose (truth pose through the mount), the centroids of the landmark discs' images (the
projected centre plus the perspective centroid offset, which is what a detector measures and what
the daemon's P3P corrects for: up to half a metre of along-track bias at 200 m if left out) with
pixel noise, stamped with the capture time on the autopilot's IMU clock and
delivered ``latency_s`` later over UDP as one JSON object:
``{"time_usec": capture time, "uv_px": [[u, v] of R, G, B]}``. Frames where a landmark is out of
the image are not sent (the detector would reject them). The images mode (rendered frames through
the real detector) is the renderer's, :mod:`sitl.camera_model`.

This is the experiment side: it projects with companion's camera model, the one the daemon
inverts; the independent check of that model is the renderer + detector path.
"""

import json
import socket

import numpy as np

from companion import earth
from companion.photogrammetry.camera import camera_pose_from_body
from companion.photogrammetry.pose import centroid_bias_px


def detections(motion, t_frames, camera, mount, landmark_map, touchdown_lla, rng, sigma_px=0.3):
    """[(t_s, uv (3, 2) px or None)] for frames at times t_frames (s) along motion."""
    lla, _, _, C = motion.truth(np.asarray(t_frames, dtype=float))
    td = np.asarray(touchdown_lla, dtype=float)
    C_wn0 = earth.C_en(td[0], td[1]).T
    out = []
    for k, t in enumerate(t_frames):
        r_bw_w = earth.ned_from_lla(lla[k], td)
        C_wb = C_wn0 @ earth.C_en(lla[k, 0], lla[k, 1]) @ C[k]
        r_cw_w, C_wc = camera_pose_from_body(r_bw_w, C_wb, mount)
        uv = camera.project((landmark_map.positions_w - r_cw_w) @ C_wc) + rng.normal(0, sigma_px, (3, 2))
        ok = np.isfinite(uv).all() and camera.in_image(uv, 2.0).all()
        if ok:
            uv += np.array([centroid_bias_px(camera, r_cw_w, C_wc, lm) for lm in landmark_map.landmarks])
        out.append((float(t), uv if ok else None))
    return out


def run(clock, frames, destination, boot_us, latency_s=0.05):
    """Send each frame's detections at capture + latency on the simulated clock. Returns the
    number of frames sent. destination: (host, port); boot_us: the autopilot's IMU clock at t = 0."""
    sent = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for t, uv in frames:
            if uv is None:
                continue
            clock.wait_until(t + latency_s)
            record = {"time_usec": boot_us + int(round(t * 1e6)), "uv_px": uv.tolist()}
            sock.sendto(json.dumps(record).encode(), destination)
            sent += 1
    return sent
