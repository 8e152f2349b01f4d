"""``companion pose`` end to end through the console script: a rendered frame in, one JSON
object out, exit 0 / 1 / 2."""

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from companion import config, frames
from companion.photogrammetry.camera import camera_pose_from_body
from sitl.camera_model import Renderer, landmark_patches

DATA = config.DATA_DIR
CALIB, LANDMARKS, MOUNT = DATA / "camera.yaml", DATA / "landmarks.yaml", DATA / "mount.yaml"


def _script():
    exe = Path(sys.executable).parent / "companion"
    if exe.exists():
        return [str(exe)]
    found = shutil.which("companion")
    return [found] if found else [sys.executable, "-m", "companion"]


def run(*args):
    res = subprocess.run([*_script(), "pose", *map(str, args)], capture_output=True, text=True,
                         timeout=120)
    assert "Traceback" not in res.stderr
    return res.returncode, json.loads(res.stdout), res.stderr


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    cam, lm, mount = config.load_calibration(isolated=False), config.load_landmarks(), config.load_mount()
    ren = Renderer.for_camera(cam)
    patches = landmark_patches(lm.positions_w, [x.diameter_m for x in lm.landmarks],
                               ("red", "green", "blue"))
    r_b = np.array([-600.0, 3.0, -600.0 * math.tan(math.radians(5.0))])
    C_wb = frames.C_nb_from_euler(*np.radians([1.5, -3.5, 0.7]))
    r_c, C_wc = camera_pose_from_body(r_b, C_wb, mount)
    cv2.imwrite(str(d / "ok.png"), ren.render(r_c, C_wc, patches))
    cv2.imwrite(str(d / "no_b.png"), ren.render(r_c, C_wc, patches[:2]))
    (d / "prior.yaml").write_text("x_m: -590\ny_m: 0\nz_m: -50\nroll_deg: 0\npitch_deg: -3\n"
                                  "yaw_deg: 0\nsigma_pos_m: 20\nsigma_att_deg: 3\n")
    return d, r_b


def test_fix(frames_dir):
    d, r_b = frames_dir
    code, out, _ = run("--image", d / "ok.png", "--calib", CALIB, "--landmarks", LANDMARKS,
                       "--mount", MOUNT, "--prior", d / "prior.yaml")
    assert code == 0 and out["status"] == "ok"
    assert set(out["detections"]) == {"R", "G", "B"}
    pos = np.array([out["pose"][k] for k in ("x_m", "y_m", "z_m")])
    cov = np.array(out["covariance"])
    assert cov.shape == (6, 6) and np.allclose(cov, cov.T)
    # 5 sigma of the fix's own covariance plus 5 cm (see test_photogrammetry_detect)
    assert np.all(np.abs(pos - r_b) <= 5.0 * np.sqrt(np.diag(cov)[:3]) + 0.05)
    assert out["pose"]["pitch_deg"] == pytest.approx(-3.5, abs=0.05)
    assert 700.0 < out["range_m"] < 760.0


def test_table1_and_mount_default(frames_dir):
    d, _ = frames_dir
    code, out, _ = run("--image", d / "ok.png", "--calib", CALIB, "--landmarks", LANDMARKS,
                       "--covariance", "table1")
    assert code == 0
    # without --mount the camera is taken along body x: the 2 deg tilt shows up in pitch
    assert out["pose"]["pitch_deg"] == pytest.approx(-5.5, abs=0.05)
    assert math.sqrt(out["covariance"][0][0]) == pytest.approx(2.0 + 0.058 * out["range_m"])


def test_rejection_is_exit_1_with_the_reason(frames_dir):
    d, _ = frames_dir
    code, out, _ = run("--image", d / "no_b.png", "--calib", CALIB, "--landmarks", LANDMARKS)
    assert code == 1 and out["status"] == "landmark_missing"
    assert set(out["detections"]) == {"R", "G"} and out["pose"] is None and out["range_m"] is None


def test_bad_input_is_exit_2_with_json(frames_dir, tmp_path):
    d, _ = frames_dir
    bad_calib = tmp_path / "cam.yaml"
    bad_calib.write_text(CALIB.read_text().replace("camera_matrix", "camera_matrx"))
    code, out, err = run("--image", d / "ok.png", "--calib", bad_calib, "--landmarks", LANDMARKS)
    assert code == 2 and out["status"] == "error" and "camera_matrix" in out["error"]
    assert "camera_matrix" in err
    code, out, _ = run("--image", tmp_path / "none.png", "--calib", CALIB, "--landmarks", LANDMARKS)
    assert code == 2 and out["pose"] is None and "none.png" in out["error"]
