"""A test world we did not tune to: everything the product meets on a real airfield, drawn from a seed.

:func:`draw_world` (``--world random --seed S``) draws one :class:`World`; :func:`nominal_world`
is today's world (the shipped camera, mount and landmarks, the plain ground, no timing errors) in
the same form, for comparison. What a world holds, and the ranges it is drawn from (uniform
unless said; "+-a" is uniform on [-a, a], "a-b with a random sign" is a magnitude uniform on
[a, b]):

=========================== ===========================================================================
camera calibration error    focal length 1-2 % with a random sign (fx, fy together; aspect +-0.2 %),
                            principal point +-6 px per axis, against the calibration file the daemon
                            is given (the shipped ``camera.yaml``, the nominal)
distortion mismatch         k1 +-0.03, k2 +-0.02, p1, p2 +-5e-4 on top of the nominal coefficients
optics and sensor           blur sigma 0.3-1.2 px, read noise 1-4 DN, exposure gain 0.65-1.3
link                        JPEG quality 50-95 (an integer), chroma 4:2:0 or 4:4:4 (even odds)
timing                      capture-time jitter: Gaussian, sigma 1-4 ms (cut at 3 sigma), per frame;
                            a constant camera time offset +-10 ms; both in the stamp, not the image
rolling shutter             3 worlds in 4: a readout of 10-30 ms, top row first; each painted patch
                            at the pose of the row its centre lies on (:mod:`sitl.camera_model`)
trajectory                  profile paper (10 m/s, 100 s) or fixed-wing (22 m/s, 45 s); runway
                            heading 0-360 deg; wind 0-2 m/s from any direction (a crab of up to
                            11 deg at 10 m/s: the layout stays in the 40 deg field); on top of the
                            standing turbulence, roll 1-3 deg and pitch 0.5-1.5 deg at 0.5-2 Hz each
                            (amplitudes capped at 15 deg/s of peak rate), yaw 0.2-1 deg at 0.3-1 Hz
mount                       nominal pitch -4 to -1 deg (what the daemon is told, as surveyed); the
                            true mount off it by N(0, 0.2 deg) per axis
landmarks                   in the runway frame: R and G 60-160 m beyond the touchdown point,
                            20-45 m left and right, B 170-320 m beyond, +-20 m across; diameters
                            8-16 m each; the colours red, green, blue in a random order, each paint
                            within +-4 hue units (OpenCV's 0-179) of its class centre, saturation
                            150-235, value 130-220; the daemon's landmarks file is this layout as a
                            user would survey it (named colours)
ground                      grass and soil (hue, saturation and value drawn per world) mixed by a
                            field of waves of 150, 70, 35 and 15 m; texture waves of ~60, 25, 9, 3.5
                            and 1.5 m (amplitudes 4-10 DN); a grey runway strip 20-45 m wide from
                            300-600 m before the touchdown point to 600-1200 m beyond it
distractors                 3-6 of: a car (4.5 x 1.8 m), a roof (6-12 x 5-10 m), a painted patch (a
                            disc of 3-8 m), a crop field (20-60 x 15-40 m), each in a colour near one
                            of the landmarks' (hue +-6: cars and patches any, roofs red or blue,
                            fields green); anywhere 200 m before to 450 m beyond the
                            touchdown point, 15-150 m off the centre line, at least 15 m clear of
                            every landmark
IMU                         :data:`REAL_BOARD`: turn-on biases 0.1 deg/s and 0.05 m/s^2 (1 sigma per
                            axis), ICM-42688-P datasheet noise; NOT the filter's belief (the daemon
                            keeps the shipped ``imu:`` section)
GNSS                        lost 5-15 s into the approach
=========================== ===========================================================================

Every random stream comes from ``numpy.random.SeedSequence(seed)``: child 0 draws the world's
parameters, 1 the IMU, 2 the sensor noise of the frames, 3 the capture-time jitter, so a seed is
one world and one flight (:meth:`World.rng`).

Truth side: the world imports companion's frames, earth, photogrammetry objects and config (to
write the daemon's files as a user would), never the estimator.
"""

import dataclasses
import math
import pathlib

import cv2
import numpy as np
import yaml

from companion import config, earth
from companion.photogrammetry.camera import Camera, Mount, camera_pose_from_body
from companion.photogrammetry.landmarks import NAMED_COLORS, Landmark, LandmarkMap
from sitl.camera_model import PAINT_BGR, Effects, Ground, Patch, Renderer, red_car
from sitl.imu_model import ImuErrorModel, SensorErrors
from sitl.trajectory import PROFILES, landing_approach

TOUCHDOWN = (math.radians(55.0), math.radians(37.0), 150.0)  # as sitl.landing's
DEG_PER_H = math.radians(1.0) / 3600.0
WORLDS = ("nominal", "random")
STREAMS = ("params", "imu", "noise", "jitter")
JITTER_CUT = 3.0  # capture-time jitter cut at this many sigma

# The board at turn-on (see the module docstring and docs/simulator.md "Randomised world"): the
# noise of the TDK InvenSense ICM-42688-P datasheet (DS-000347: 2.8 mdps/sqrt(Hz), 70 ug/sqrt(Hz),
# 16 bit at +-2000 dps / +-16 g); the turn-on biases the real logs in ../shared/data/real-logs show
# (a PX4 bench board drifts at 0.08-0.16 deg/s free-inertially) and the accelerometer's offset
# class after a board calibration (~5 mg); scale factor 0.3 %, cross-axis 2 mrad, in-run
# instability 10 deg/h and 1 mg over 300 s (assumed for this class).
REAL_BOARD = ImuErrorModel(
    SensorErrors(bias_sd=math.radians(0.1), noise_psd=math.radians(2.8e-3), instability_sd=10.0 * DEG_PER_H,
                 instability_tau=300.0, scale_factor_sd=3e-3, misalignment_sd=2e-3,
                 quantum=math.radians(0.061)),
    SensorErrors(bias_sd=0.05, noise_psd=70e-6 * 9.80665, instability_sd=1e-3 * 9.80665, instability_tau=300.0,
                 scale_factor_sd=3e-3, misalignment_sd=2e-3, quantum=4.79e-3))

_HUE_CENTRE = {"red": 0.0, "green": 60.0, "blue": 115.0}  # OpenCV hue, inside NAMED_COLORS' boxes
DISTRACTOR_COLORS = {"car": ("red", "green", "blue"), "patch": ("red", "green", "blue"),
                     "roof": ("red", "blue"), "field": ("green",)}


@dataclasses.dataclass(frozen=True, eq=False)
class WorldLandmark:
    """One landmark as painted and as surveyed: name (R, G, B), position_w (3,) m (touchdown
    NED), diameter_m, color (the named colour the survey writes), paint_bgr (3,) 0-255."""

    name: str
    position_w: tuple
    diameter_m: float
    color: str
    paint_bgr: tuple


@dataclasses.dataclass(frozen=True, eq=False)
class World:
    """One test world (see the module docstring for what each field is drawn from).

    Angles in degrees where the name says so; K_true (3, 3) px and dist_true (5,) the camera the
    frames are rendered with; mount_*_rpy_deg (3,); r_cb_b (3,) m; oscillation: sines for
    :func:`sitl.trajectory.landing_approach` (rad, Hz, rad); wind_ne_mps (2,) the wind's north
    and east velocity; jitter_sd_s, time_offset_s, readout_s in s; imu: an ImuErrorModel.
    """

    name: str
    seed: int
    profile: str
    heading_deg: float
    wind_ne_mps: tuple
    oscillation: dict
    gnss_lost_s: float
    K_true: np.ndarray
    dist_true: np.ndarray
    width_px: int
    height_px: int
    mount_nominal_rpy_deg: tuple
    mount_true_rpy_deg: tuple
    r_cb_b: tuple
    effects: Effects
    jitter_sd_s: float
    time_offset_s: float
    readout_s: float
    landmarks: tuple
    ground: Ground | None
    distractors: tuple
    imu: ImuErrorModel
    imu_name: str = "real-board"

    # -- what the daemon is given -----------------------------------------------------------------

    @staticmethod
    def camera_nominal():
        """The calibration file the daemon is given (the shipped one) as a Camera."""
        return config.load_calibration(isolated=False)

    def camera_true(self):
        """The camera the frames are taken with: a Camera."""
        return Camera(np.array(self.K_true, dtype=float), np.array(self.dist_true, dtype=float),
                      self.width_px, self.height_px)

    def mount_nominal(self):
        return Mount(tuple(self.mount_nominal_rpy_deg), np.array(self.r_cb_b, dtype=float))

    def mount_true(self):
        return Mount(tuple(self.mount_true_rpy_deg), np.array(self.r_cb_b, dtype=float))

    def landmark_map(self):
        """The surveyed layout as the product's LandmarkMap (named colours)."""
        return LandmarkMap(tuple(Landmark(lm.name, np.array(lm.position_w, dtype=float), lm.diameter_m,
                                          NAMED_COLORS[lm.color]) for lm in self.landmarks))

    def landmarks_yaml(self):
        """The landmarks file of this layout (text), as a user writes it after a survey."""
        body = {lm.name: {"position_m": [round(float(c), 3) for c in lm.position_w],
                          "diameter_m": round(float(lm.diameter_m), 3), "color": lm.color}
                for lm in self.landmarks}
        return (f"# world {self.name} seed {self.seed}: the surveyed layout (touchdown-frame NED, m)\n"
                + yaml.safe_dump({"landmarks": body}, sort_keys=False))

    def daemon_config(self, folder, connection, *, camera_source=None, detections="udpin:127.0.0.1:14600",
                      record_dir=None, log_interval_s=None):
        """Write the daemon's companion.yaml (and landmarks.yaml) into folder; returns its path.

        The shipped companion.yaml with only what a user configures for this airfield and
        board: the connection, the camera source and detections endpoint, the landmarks file
        of this layout, the calibration file (the nominal one), the mount as nominally surveyed,
        the touchdown point, the service's folders, the recording. Everything else (the
        ``imu:`` belief above all) stays the shipped default."""
        folder = pathlib.Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "landmarks.yaml").write_text(self.landmarks_yaml())
        data = yaml.safe_load(config.DEFAULT_SERVICE.read_text())
        data["mavlink"]["connection"] = connection
        cam = data["camera"]
        cam["source"] = camera_source
        cam["detections"] = detections
        cam["landmarks"] = "landmarks.yaml"
        cam["calibration"] = str(config.DEFAULT_CALIBRATION)
        cam["mount"] = {"rpy_deg": [float(a) for a in self.mount_nominal_rpy_deg],
                        "r_cb_b_m": [float(c) for c in self.r_cb_b]}
        lat, lon, h = TOUCHDOWN
        data["touchdown"] = {"lat_deg": math.degrees(lat), "lon_deg": math.degrees(lon), "h_m": h}
        data["service"]["state_dir"] = "state"
        data["service"]["status_socket"] = "status.sock"
        if log_interval_s is not None:
            data["service"]["log_interval_s"] = log_interval_s
        data["recording"]["dir"] = None if record_dir is None else str(pathlib.Path(record_dir).resolve())
        path = folder / "companion.yaml"
        path.write_text(f"# world {self.name} seed {self.seed}: the shipped defaults but for what a user "
                        "configures\n" + yaml.safe_dump(data, sort_keys=False))
        return path

    # -- the truth ------------------------------------------------------------------------------

    def rng(self, stream):
        """The Generator of one of STREAMS (fresh: the same numbers each call)."""
        return np.random.default_rng(np.random.SeedSequence(self.seed).spawn(len(STREAMS))[STREAMS.index(stream)])

    def approach(self):
        """(Motion, t_td) of this world's approach."""
        return landing_approach(np.array(TOUCHDOWN), PROFILES[self.profile], heading_deg=self.heading_deg,
                                wind_ned_mps=tuple(self.wind_ne_mps), oscillation=self.oscillation)

    def renderer(self):
        """A Renderer of the true camera over this world's ground (~0.3 s to build)."""
        return Renderer.for_camera(self.camera_true(), ground=self.ground)

    def patches(self):
        """The painted ground: distractors first, then the landmark discs (Patch list)."""
        discs = [Patch((float(lm.position_w[0]), float(lm.position_w[1])), (float(lm.diameter_m),),
                       tuple(lm.paint_bgr)) for lm in self.landmarks]
        return list(self.distractors) + discs

    def frame_times(self, frame_rate_hz, t_end, t_start=0.0):
        """(t_capture (n,), t_stamp (n,)) s: true mid-exposure times on the frame grid
        (1 / frame_rate_hz from t_start, up to t_end) and the times the camera stamps them with
        (offset + jitter)."""
        t = t_start + np.arange(1, int((t_end - t_start) * frame_rate_hz) + 1) / frame_rate_hz
        jitter = np.clip(self.rng("jitter").normal(0.0, 1.0, t.size), -JITTER_CUT, JITTER_CUT) * self.jitter_sd_s
        return t, t + self.time_offset_s + jitter

    def camera_poses(self, motion, t):
        """[(r_cw_w (3,), C_wc (3, 3))] of the true camera at approach times t (n,) s."""
        lla, _, _, C = motion.truth(np.atleast_1d(np.asarray(t, dtype=float)))
        td = np.asarray(TOUCHDOWN)
        C_wn0 = earth.C_en(td[0], td[1]).T
        mount = self.mount_true()
        return [camera_pose_from_body(earth.ned_from_lla(lla[k], td), C_wn0 @ earth.C_en(lla[k, 0], lla[k, 1]) @ C[k],
                                      mount) for k in range(len(lla))]

    def render(self, renderer, motion, t, rng, patches=None, effects=None):
        """The frame exposed at approach time t (mid-readout): BGR (H, W, 3) uint8, the patches
        (default :meth:`patches`) at the poses of their rows when the shutter rolls; effects:
        instead of the world's (e.g. without JPEG when the link encodes)."""
        patches = self.patches() if patches is None else patches
        (r_cw_w, C_wc), = self.camera_poses(motion, [t])
        poses = None
        if self.readout_s > 0.0 and patches:
            centres = np.array([[p.centre_ne[0], p.centre_ne[1], 0.0] for p in patches])
            uv = renderer_project(renderer, (centres - r_cw_w) @ C_wc)
            row = np.where(np.isfinite(uv[:, 1]), np.clip(uv[:, 1], 0.0, self.height_px - 1.0), 0.5 * self.height_px)
            poses = self.camera_poses(motion, t + (row / (self.height_px - 1.0) - 0.5) * self.readout_s)
        return renderer.render(r_cw_w, C_wc, patches, self.effects if effects is None else effects, rng,
                               patch_poses=poses)

    def landmarks_in_view(self, motion, t, margin_px=2.0):
        """(n, 3) bool: whether each landmark's centre is in the true camera's image at times t."""
        cam = self.camera_true()
        P = np.array([lm.position_w for lm in self.landmarks], dtype=float)
        out = []
        for r_cw_w, C_wc in self.camera_poses(motion, t):
            uv = cam.project((P - r_cw_w) @ C_wc)
            out.append(cam.in_image(uv, margin_px))
        return np.array(out, dtype=bool).reshape(-1, 3)

    def summary(self):
        """The world's parameters, JSON-ready (what a run's report says it flew in)."""
        K0 = self.camera_nominal().K
        return {"world": self.name, "seed": self.seed, "profile": self.profile,
                "heading_deg": round(self.heading_deg, 2),
                "wind_ne_mps": [round(float(w), 2) for w in self.wind_ne_mps],
                "oscillation": {k: [[round(math.degrees(a), 3), round(f, 3)] for a, f, _ in v]
                                for k, v in self.oscillation.items()},
                "gnss_lost_s": round(self.gnss_lost_s, 2),
                "focal_error_pct": round(100.0 * (self.K_true[0, 0] / K0[0, 0] - 1.0), 3),
                "principal_offset_px": [round(float(self.K_true[0, 2] - K0[0, 2]), 2),
                                        round(float(self.K_true[1, 2] - K0[1, 2]), 2)],
                "dist_true": [round(float(d), 5) for d in self.dist_true],
                "mount_nominal_rpy_deg": [round(float(a), 3) for a in self.mount_nominal_rpy_deg],
                "mount_true_rpy_deg": [round(float(a), 3) for a in self.mount_true_rpy_deg],
                "effects": dataclasses.asdict(self.effects),
                "jitter_sd_ms": round(1e3 * self.jitter_sd_s, 3),
                "time_offset_ms": round(1e3 * self.time_offset_s, 3),
                "readout_ms": round(1e3 * self.readout_s, 3),
                "landmarks": [{"name": lm.name, "position_m": [round(float(c), 2) for c in lm.position_w],
                               "diameter_m": round(lm.diameter_m, 2), "color": lm.color} for lm in self.landmarks],
                "ground": "textured" if self.ground is not None else "plain",
                "distractors": len(self.distractors), "imu": self.imu_name}


def renderer_project(renderer, r_c):
    """Pixels (n, 2) of camera-frame points (n, 3) through a renderer's K and distortion (NaN
    behind the camera)."""
    r_c = np.atleast_2d(r_c)
    out = np.full((len(r_c), 2), np.nan)
    ok = r_c[:, 2] > 1e-6
    if ok.any():
        uv, _ = cv2.projectPoints(r_c[ok].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), renderer.K, renderer.dist)
        out[ok] = uv.reshape(-1, 2)
    return out


def _bgr_from_hsv(h, s, v):
    """(3,) BGR floats of one OpenCV HSV colour (H 0-179, S and V 0-255)."""
    px = np.array([[[int(round(h)) % 180, int(round(s)), int(round(v))]]], np.uint8)
    return tuple(float(c) for c in cv2.cvtColor(px, cv2.COLOR_HSV2BGR)[0, 0])


def _runway_to_ned(along, across, heading_deg):
    """(north, east) of a point along/across (m) the runway of heading_deg, about the touchdown."""
    c, s = math.cos(math.radians(heading_deg)), math.sin(math.radians(heading_deg))
    return along * c - across * s, along * s + across * c


def _paint(rng, color, hue_sd=4.0):
    return _bgr_from_hsv(_HUE_CENTRE[color] + rng.uniform(-hue_sd, hue_sd), rng.uniform(150, 235),
                         rng.uniform(130, 220))


def draw_world(seed, profile=None):
    """The random world of seed (an int >= 0); profile: a key of PROFILES, or None to draw it.
    See the module docstring for every range."""
    seed = int(seed)
    if seed < 0:
        raise ValueError(f"seed: expected an integer >= 0, got {seed}")
    if profile is not None and profile not in PROFILES:
        raise ValueError(f"profile: expected one of {', '.join(PROFILES)}, got {profile!r}")
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(len(STREAMS))[0])
    u = rng.uniform
    nominal = World.camera_nominal()
    # -- camera
    focal = (1.0 + rng.choice((-1.0, 1.0)) * u(0.01, 0.02))
    K = np.array(nominal.K, dtype=float)
    K[0, 0] *= focal
    K[1, 1] *= focal * (1.0 + u(-0.002, 0.002))
    K[0, 2] += u(-6.0, 6.0)
    K[1, 2] += u(-6.0, 6.0)
    dist = np.zeros(5)
    dist[:len(nominal.dist)] = np.asarray(nominal.dist, dtype=float)[:5]
    dist[0] += u(-0.03, 0.03)
    dist[1] += u(-0.02, 0.02)
    dist[2] += u(-5e-4, 5e-4)
    dist[3] += u(-5e-4, 5e-4)
    effects = Effects(exposure=u(0.65, 1.3), noise_sd=u(1.0, 4.0), blur_sd_px=u(0.3, 1.2),
                      jpeg_quality=int(rng.integers(50, 96)), jpeg_chroma=int(rng.choice((420, 444))))
    jitter_sd = u(1e-3, 4e-3)
    offset = u(-0.010, 0.010)
    readout = u(0.010, 0.030) if u() < 0.75 else 0.0
    # -- trajectory
    profile = profile or str(rng.choice(sorted(PROFILES)))
    heading = u(0.0, 360.0)
    wind_speed, wind_dir = u(0.0, 2.0), u(0.0, 2.0 * math.pi)
    wind = (wind_speed * math.cos(wind_dir), wind_speed * math.sin(wind_dir))
    oscillation = {}
    for axis, (lo, hi), (flo, fhi), cap in (("roll", (1.0, 3.0), (0.5, 2.0), 15.0),
                                            ("pitch", (0.5, 1.5), (0.5, 2.0), 15.0),
                                            ("yaw", (0.2, 1.0), (0.3, 1.0), 15.0)):
        f = u(flo, fhi)
        amp_deg = min(u(lo, hi), cap / (2.0 * math.pi * f))
        oscillation[axis] = ((math.radians(amp_deg), f, u(0.0, 2.0 * math.pi)),)
    gnss_lost = u(5.0, 15.0)
    # -- mount
    shipped_mount = config.load_mount()
    mount_nominal = (0.0, u(-4.0, -1.0), 0.0)
    mount_true = tuple(a + rng.normal(0.0, 0.2) for a in mount_nominal)
    # -- landmarks
    colors = list(rng.permutation(["red", "green", "blue"]))
    spots = ((u(60, 160), -u(20, 45)), (u(60, 160), u(20, 45)), (u(170, 320), u(-20, 20)))
    landmarks = []
    for name, (along, across), color in zip(("R", "G", "B"), spots, colors, strict=True):
        n, e = _runway_to_ned(along, across, heading)
        landmarks.append(WorldLandmark(name, (n, e, 0.0), u(8.0, 16.0), str(color), _paint(rng, str(color))))
    # -- ground
    grass = _bgr_from_hsv(u(30, 45), u(60, 120), u(85, 125))
    soil = _bgr_from_hsv(u(10, 20), u(50, 110), u(80, 120))
    texture = tuple((lam * u(0.8, 1.25), u(0.0, 180.0), u(4.0, 10.0),
                     (u(0.8, 1.2), 1.0, u(0.8, 1.2))) for lam in (60.0, 25.0, 9.0, 3.5, 1.5))
    mix = tuple((lam * u(0.8, 1.25), u(0.0, 180.0), amp, u(0.0, 2.0 * math.pi))
                for lam, amp in ((150.0, 1.0), (70.0, 0.7), (35.0, 0.5), (15.0, 0.3)))
    grey = u(100.0, 150.0)
    runway = (heading, u(20.0, 45.0), -u(300.0, 600.0), u(600.0, 1200.0), (grey + 4.0, grey, grey - 3.0))
    ground = Ground(texture=texture, base_bgr=grass, soil_bgr=soil, mix_waves=mix,
                    mix_softness=u(0.2, 0.5), runway=runway)
    # -- distractors
    distractors = []
    for _ in range(int(rng.integers(3, 7))):
        kind = str(rng.choice(("car", "roof", "patch", "field")))
        # cars and painted patches come in every colour, roofs in tile red or metal blue,
        # crops in green
        like = str(rng.choice(DISTRACTOR_COLORS[kind]))
        bgr = _paint(rng, like, hue_sd=6.0)
        for _attempt in range(20):
            along, across = u(-200.0, 450.0), rng.choice((-1.0, 1.0)) * u(15.0, 150.0)
            n, e = _runway_to_ned(along, across, heading)
            size = {"car": (4.5, 1.8), "roof": (u(6, 12), u(5, 10)), "patch": (u(3, 8),),
                    "field": (u(20, 60), u(15, 40))}[kind]
            clear = all(math.hypot(n - lm.position_w[0], e - lm.position_w[1])
                        > 0.5 * lm.diameter_m + 0.5 * max(size) + 15.0 for lm in landmarks)
            if clear:
                break
        else:
            continue  # no clear place found (never seen in practice): this one is left out
        yaw = u(0.0, 180.0)
        if kind == "car":
            distractors.append(dataclasses.replace(red_car((n, e), yaw), bgr=bgr))
        elif kind == "patch":
            distractors.append(Patch((n, e), size, bgr))
        else:
            distractors.append(Patch((n, e), size, bgr, "rect", yaw))
    return World("random", seed, profile, heading, wind, oscillation, gnss_lost, K, dist,
                 nominal.width_px, nominal.height_px, mount_nominal, mount_true,
                 tuple(float(c) for c in shipped_mount.r_cb_b), effects, jitter_sd, offset, readout,
                 tuple(landmarks), ground, tuple(distractors), REAL_BOARD)


def nominal_world(profile="fixed-wing", seed=1):
    """Today's world in World form: the shipped camera, mount and landmarks (red, green, blue
    paint of the camera stream), the plain ground, no distractors, no timing errors, the
    standing turbulence only, heading north, no wind, the camera stream's effects (read noise
    1.5 DN, blur 0.6 px, JPEG 90 at 4:4:4), the consumer-mems scenario's IMU, GNSS lost at 5 s."""
    from sitl import scenario as scenarios

    cam = World.camera_nominal()
    mount = config.load_mount()
    colors = {"R": "red", "G": "green", "B": "blue"}
    landmarks = tuple(WorldLandmark(lm.name, tuple(float(c) for c in lm.position_w), float(lm.diameter_m),
                                    colors[lm.name], PAINT_BGR[colors[lm.name]])
                      for lm in config.load_landmarks().landmarks)
    return World("nominal", int(seed), profile, 0.0, (0.0, 0.0), {}, 5.0, np.array(cam.K, dtype=float),
                 np.array(cam.dist, dtype=float), cam.width_px, cam.height_px, tuple(mount.rpy_deg),
                 tuple(mount.rpy_deg), tuple(float(c) for c in mount.r_cb_b),
                 Effects(noise_sd=1.5, blur_sd_px=0.6, jpeg_quality=90, jpeg_chroma=444), 0.0, 0.0, 0.0,
                 landmarks, None, (), scenarios.load_scenario("consumer-mems").imu, "consumer-mems")


def make_world(name, seed, profile=None):
    """The world ``--world name --seed seed`` names (a key of WORLDS)."""
    if name == "random":
        return draw_world(seed, profile)
    if name == "nominal":
        return nominal_world(profile or "fixed-wing", seed)
    raise ValueError(f"world: expected one of {', '.join(WORLDS)}, got {name!r}")
