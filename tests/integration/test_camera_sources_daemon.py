"""The daemon's frame sources end to end: `companion run` with `camera.source` a frames folder
(rendered frames + frames.csv on the autopilot's clock) and an OpenCV VideoCapture (a video file
of the same frames), against the scripted autopilot over real UDP. The folder gives fixes, vision
and no wrong position; a video file read as fast as it decodes (its frames stamped at arrival,
not at capture) may give no usable fix, but never a wrong position nor a crash."""

import json
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest

from companion import config
from sitl.camera_model import Effects, Renderer, landmark_patches
from sitl.camera_stream import camera_poses
from sitl.landing import free_port
from sitl.trajectory import PROFILES, landing_approach
from tests.scripted import (BOOT_US, TOUCHDOWN, LoopbackAutopilot, approach_events, is_wrong, loopback_config,
                            truth_ned)

FLIGHT_S = 12.0
FRAME_HZ = 10


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Frames of the scripted (paper-profile) approach at 10 Hz, with frames.csv, and the same as
    an MJPG video."""
    folder = tmp_path_factory.mktemp("frames")
    cam, lm, mount = config.load_calibration(isolated=False), config.load_landmarks(), config.load_mount()
    patches = landmark_patches(lm.positions_w, [x.diameter_m for x in lm.landmarks], ("red", "green", "blue"))
    renderer = Renderer.for_camera(cam)
    motion, _ = landing_approach(np.array(TOUCHDOWN), PROFILES["paper"])
    t = np.arange(1, int(FLIGHT_S * FRAME_HZ)) / FRAME_HZ
    rng = np.random.default_rng(4)
    rows = ["time_usec,file"]
    video = cv2.VideoWriter(str(folder / "approach.avi"), cv2.VideoWriter_fourcc(*"MJPG"), FRAME_HZ,
                            (cam.width_px, cam.height_px))
    for k, (r_cw_w, C_wc) in enumerate(camera_poses(motion, t, mount, TOUCHDOWN)):
        image = renderer.render(r_cw_w, C_wc, patches, Effects(noise_sd=1.5), rng)
        name = f"{k:04d}.png"
        cv2.imwrite(str(folder / name), image)
        rows.append(f"{BOOT_US + int(round(t[k] * 1e6))},{name}")
        video.write(image)
    video.release()
    (folder / "frames.csv").write_text("\n".join(rows) + "\n")
    return folder


def fly(tmp_path, source, gnss_lost_s=5.0):
    mav_port, det_port = free_port(), free_port()
    cfg = loopback_config(tmp_path, f"udpin:127.0.0.1:{mav_port}", det_port,
                          "output: {rate_hz: 30, frame: ekf_origin}\n"
                          "service: {state_dir: state, log_interval_s: 1.0, status_socket: status.sock}")
    cfg.write_text(cfg.read_text().replace("camera: {", f"camera: {{source: '{source}', "))
    settings = config.load_service(cfg).settings
    proc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg)],
                            stderr=subprocess.PIPE, text=True)
    link = LoopbackAutopilot(mav_port, det_port)
    time.sleep(1.0)
    events = [e for e in approach_events(np.random.default_rng(2), settings.camera, settings.mount,
                                         settings.landmark_map, duration_s=FLIGHT_S, gnss_lost_s=gnss_lost_s)
              if e[1] == "mavlink"]  # the camera is the frame source: no detections stream
    link.fly(events)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=30)
    link.close()
    counters = json.loads([line for line in stderr.splitlines() if "counters: " in line][-1]
                          .split("counters: ", 1)[1])
    vpe = [(t, m) for t, m in link.received if m.get_type() == "VISION_POSITION_ESTIMATE"]
    wrong = sum(is_wrong(m, truth_ned((m.usec * 1000 - link.start_ns) * 1e-9)[0]) for _, m in vpe)
    return proc.returncode, stderr, counters, vpe, wrong


def test_a_frames_folder_is_fused_at_its_own_times(tmp_path, frames):
    rc, stderr, c, vpe, wrong = fly(tmp_path, f"frames:{frames}")
    assert rc == 0 and "Traceback" not in stderr, stderr[-3000:]
    # every frame handed over once the IMU time reached it; those before alignment (~2-3 s in)
    # are counted as such; the rest detected in the windows of the prediction and fused
    assert c["camera_frames"] == int(FLIGHT_S * FRAME_HZ) - 1, c
    assert c["fix_accepted"] >= 0.7 * FRAME_HZ * (FLIGHT_S - 4.0), c
    assert len(vpe) > 30 * 3 and wrong == 0, (len(vpe), wrong)


def test_without_gnss_the_frames_themselves_align_the_sins(tmp_path, frames):
    # no trusted GNSS at all: no prediction for the detector's windows, so the whole frame is
    # searched, the fixes without a prior start the SINS (two unique ones 0.5-2 s apart)
    rc, stderr, c, vpe, wrong = fly(tmp_path, f"frames:{frames}", gnss_lost_s=-1.0)
    assert rc == 0 and "Traceback" not in stderr, stderr[-3000:]
    assert c.get("aligned_camera") == 1 and c["camera_frames_acquisition"] >= 5, c
    assert len(vpe) > 30 * 3 and wrong == 0, (len(vpe), wrong)


def test_a_video_file_stamped_at_arrival_never_sends_a_wrong_position(tmp_path, frames):
    rc, stderr, c, vpe, wrong = fly(tmp_path, str(frames / "approach.avi"))
    assert rc == 0 and "Traceback" not in stderr, stderr[-3000:]
    assert c["camera_frames"] > 0, c  # VideoCapture read it (and reopens it at its end)
    assert wrong == 0 and c.get("frame_errors", 0) == 0 and c.get("handler_errors", 0) == 0, c
