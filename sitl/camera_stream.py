"""The simulated camera: what it sees on each frame of the flown segment, on the simulated clock.

Both modes stamp each frame with its capture time on the autopilot's IMU clock (the boot clock
of :mod:`sitl.clock`, so an autopilot reboot restarts it as the autopilot's) and deliver it
``latency_s`` after capture. The camera's faults (``camera-stop``, ``occlude=L``,
``spurious=L``) are applied per frame; ``reboot`` moves the stamps with the autopilot.

**Detections mode** (UDP, one JSON object per frame):
``{"time_usec": capture time, "uv_px": [R, G, B]}``, each entry ``[u, v]`` or ``null`` (not
detected: out of the image, behind the camera, or occluded). The centroids are those of the
landmark discs' images (the projected centre plus the perspective centroid offset, which is what
a detector measures and what the daemon's P3P corrects for: up to half a metre of along-track bias
at 200 m if left out) with pixel noise. Every frame is sent, with its nulls.

**Images mode** (TCP; :class:`FrameServer`): each frame rendered by
:class:`sitl.camera_model.Renderer` (the landmark discs, a low sensor noise and blur), encoded
JPEG (quality 90) or raw, sent as a 24-byte header
``struct.pack("<4sqIHHB3x", b"CMF1", time_usec, payload_len, width, height, encoding)``
(encoding 0: raw BGR8 rows, 1: JPEG) followed by the payload. The camera listens; the daemon
connects (again after a disconnect; a new connection replaces the old one). Nothing here waits
for the reader: a frame offered while the previous one is still being written replaces it
(newest wins) and frames while nobody is connected are dropped, both counted. When rendering
is slower than the frame rate, the frames whose delivery time would pass before they are
rendered are skipped (counted), so that what is sent is on time.

This is the experiment side: the detections project with companion's camera model, the one the
daemon inverts; the independent check of that model is the renderer + detector path.
"""

import json
import socket
import threading
import time

import cv2
import numpy as np

from companion import earth
from companion.camera_sources import HEADER, JPEG, MAGIC, StreamParser, decode
from companion.camera_sources import RAW_BGR8 as RAW
from companion.photogrammetry.camera import camera_pose_from_body
from companion.photogrammetry.pose import centroid_bias_px
from sitl.clock import LANDMARKS, SPURIOUS_OFFSET_M, active

SNDBUF_BYTES = 1 << 20  # the kernel holds at most ~1 MB (a few JPEG frames) behind a slow reader
SEND_TIMEOUT_S = 2.0  # a reader that takes nothing for this long is dropped (it may reconnect)


def camera_poses(motion, t_approach, mount, touchdown_lla):
    """[(r_cw_w (3,), C_wc (3, 3))] of the camera at approach times t_approach (s)."""
    lla, _, _, C = motion.truth(np.asarray(t_approach, dtype=float))
    td = np.asarray(touchdown_lla, dtype=float)
    C_wn0 = earth.C_en(td[0], td[1]).T
    out = []
    for k in range(len(lla)):
        r_bw_w = earth.ned_from_lla(lla[k], td)
        C_wb = C_wn0 @ earth.C_en(lla[k, 0], lla[k, 1]) @ C[k]
        out.append(camera_pose_from_body(r_bw_w, C_wb, mount))
    return out


def spurious_position_w(landmark_map, index):
    """Where the distractor taken for landmark index lies (3,) m: SPURIOUS_OFFSET_M from it."""
    return landmark_map.positions_w[index] + np.array([*SPURIOUS_OFFSET_M, 0.0])


def detections(motion, t_frames, camera, mount, landmark_map, touchdown_lla, rng, sigma_px=0.3,
               start_s=0.0, faults=()):
    """[(t_s, [uv (2,) px or None] * 3)] for frames at simulated times t_frames (s), the
    approach time being start_s + t."""
    out = []
    poses = camera_poses(motion, start_s + np.asarray(t_frames, dtype=float), mount, touchdown_lla)
    for t, (r_cw_w, C_wc) in zip(t_frames, poses, strict=True):
        positions = landmark_map.positions_w.copy()
        for j, name in enumerate(LANDMARKS):
            if active(faults, "spurious", t, name):
                positions[j] = spurious_position_w(landmark_map, j)
        uv = camera.project((positions - r_cw_w) @ C_wc) + rng.normal(0, sigma_px, (3, 2))
        row = []
        for j, lm in enumerate(landmark_map.landmarks):
            seen = np.isfinite(uv[j]).all() and camera.in_image(uv[j:j + 1], 2.0).all()
            if not seen or active(faults, "occlude", t, LANDMARKS[j]):
                row.append(None)
                continue
            if not active(faults, "spurious", t, LANDMARKS[j]):  # a disc: its centroid's offset
                uv[j] += centroid_bias_px(camera, r_cw_w, C_wc, lm)
            row.append(uv[j].copy())
        out.append((float(t), row))
    return out


def run(clock, frames, destination, boot, latency_s=0.05, faults=()):
    """Send each frame's detections at capture + latency on the simulated clock. Returns the
    counts {"sent", "stopped", "with_null"}. destination: (host, port); boot: the autopilot's
    :class:`sitl.clock.BootClock`."""
    counts = {"sent": 0, "stopped": 0, "with_null": 0}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        for t, row in frames:
            if active(faults, "camera-stop", t):
                counts["stopped"] += 1
                continue
            clock.wait_until(t + latency_s)
            record = {"time_usec": boot.us(t),
                      "uv_px": [None if uv is None else [float(uv[0]), float(uv[1])] for uv in row]}
            sock.sendto(json.dumps(record).encode(), destination)
            counts["sent"] += 1
            counts["with_null"] += any(uv is None for uv in row)
    return counts


# -- images mode ------------------------------------------------------------------------------------


def encode_frame(time_usec, image, encoding=JPEG, quality=90, chroma=444):
    """Header + payload (bytes) of one BGR8 frame (H, W, 3) uint8; chroma: 444 or 420 (JPEG)."""
    from sitl.camera_model import JPEG_CHROMA

    h, w = image.shape[:2]
    if encoding == JPEG:
        # full-resolution colour (4:4:4) by default: OpenCV's default 4:2:0 costs the centroids
        # 0.4-1.1 px (docs/photogrammetry.md, the JPEG study), 4:4:4 0.09 px at quality 90
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality),
                                               cv2.IMWRITE_JPEG_SAMPLING_FACTOR, JPEG_CHROMA[chroma]])
        if not ok:
            raise ValueError("image: JPEG encoding failed")
        payload = buf.tobytes()
    elif encoding == RAW:
        payload = np.ascontiguousarray(image, dtype=np.uint8).tobytes()
    else:
        raise ValueError(f"encoding: expected {RAW} (raw) or {JPEG} (JPEG), got {encoding!r}")
    return HEADER.pack(MAGIC, int(time_usec), len(payload), w, h, encoding) + payload


def read_frame(sock_file):
    """(time_usec, image (H, W, 3) uint8, encoding) of the next frame from a binary file-like
    stream, or None at the end of the stream, through the daemon's own parser and decoder (for
    tests and tools). Raises ValueError on a bad header."""
    head = sock_file.read(HEADER.size)
    if len(head) < HEADER.size:
        return None
    n = HEADER.unpack(head)[2]
    payload = sock_file.read(n)
    if len(payload) < n:
        return None
    (time_usec, w, h, encoding, payload), = StreamParser().feed(head + payload)
    return time_usec, decode(w, h, encoding, payload), encoding


class FrameServer:
    """Serves frames on a listening TCP socket to one reader at a time, without ever blocking the
    caller: :meth:`offer` leaves the frame in a one-slot mailbox that a sender thread writes out;
    a frame still waiting there when the next comes is dropped (newest wins)."""

    def __init__(self, host, port):
        self.listener = socket.create_server((host, port), reuse_port=False)
        self.listener.settimeout(0.2)
        self.port = self.listener.getsockname()[1]
        self.counts = {"connections": 0, "sent": 0, "dropped_no_reader": 0, "dropped_busy": 0,
                       "send_timeouts": 0, "disconnects": 0, "bytes": 0}
        self._client = None
        self._slot = None
        self._cv = threading.Condition()
        self._stop = False
        self._threads = [threading.Thread(target=self._accept, daemon=True),
                         threading.Thread(target=self._send, daemon=True)]
        for th in self._threads:
            th.start()

    def offer(self, data):
        with self._cv:
            if self._client is None:
                self.counts["dropped_no_reader"] += 1
                return
            if self._slot is not None:
                self.counts["dropped_busy"] += 1
            self._slot = data
            self._cv.notify_all()

    def close(self, drain_s=1.0):
        """Let the last frame go out (up to drain_s), then stop and close everything."""
        deadline = time.monotonic() + drain_s
        with self._cv:
            while self._slot is not None and self._client is not None and time.monotonic() < deadline:
                self._cv.wait(0.05)
            self._stop = True
            self._cv.notify_all()
        for th in self._threads:
            th.join(timeout=SEND_TIMEOUT_S + 1.0)
        with self._cv:
            self._drop_client()
        self.listener.close()

    def _drop_client(self):
        if self._client is not None:
            try:
                self._client.close()
            except OSError:
                pass
            self._client = None
            self._slot = None

    def _accept(self):
        while not self._stop:
            try:
                conn, _ = self.listener.accept()
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SNDBUF_BYTES)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(SEND_TIMEOUT_S)
            with self._cv:
                self._drop_client()  # a reconnecting reader replaces the old connection
                self._client = conn
                self.counts["connections"] += 1
                self._cv.notify_all()

    def _send(self):
        while True:
            with self._cv:
                while not self._stop and (self._slot is None or self._client is None):
                    self._cv.wait(0.2)
                if self._stop:
                    return
                data, conn, self._slot = self._slot, self._client, None
                self._cv.notify_all()
            try:
                conn.sendall(data)
            except (TimeoutError, socket.timeout):
                with self._cv:
                    self.counts["send_timeouts"] += 1
                    if self._client is conn:
                        self._drop_client()
                continue
            except OSError:
                with self._cv:
                    self.counts["disconnects"] += 1
                    if self._client is conn:
                        self._drop_client()
                continue
            with self._cv:
                self.counts["sent"] += 1
                self.counts["bytes"] += len(data)


def image_patches(landmark_map, t, faults=()):
    """The painted discs of the landmarks at simulated time t, with the camera's faults: an
    occluded landmark is not painted, a spurious one is painted at the distractor's place."""
    from sitl.camera_model import PAINT_BGR, Patch

    colors = {"R": "red", "G": "green", "B": "blue"}
    patches = []
    for j, (name, lm) in enumerate(zip(LANDMARKS, landmark_map.landmarks, strict=True)):
        if active(faults, "occlude", t, name):
            continue
        p = spurious_position_w(landmark_map, j) if active(faults, "spurious", t, name) else lm.position_w
        patches.append(Patch((float(p[0]), float(p[1])), (float(lm.diameter_m),), PAINT_BGR[colors[name]]))
    return patches


def run_images(clock, t_frames, poses, renderer, landmark_map, server, boot, *, latency_s=0.05,
               encoding=JPEG, quality=90, faults=(), rng=None, effects=None):
    """Render, stamp and offer each frame at capture + latency on the simulated clock.

    t_frames (n,) simulated capture times s; poses: [(r_cw_w, C_wc)] per frame. Returns counts
    and the render times: {"rendered", "skipped_slow", "stopped", "render_ms": [...]}.
    """
    from sitl.camera_model import Effects

    effects = effects or Effects(noise_sd=1.5, blur_sd_px=0.6)
    rng = rng if rng is not None else np.random.default_rng(0)

    def frame_bytes(i):
        t, (r_cw_w, C_wc) = t_frames[i], poses[i]
        image = renderer.render(r_cw_w, C_wc, image_patches(landmark_map, t, faults), effects, rng)
        return encode_frame(boot.us(t), image, encoding, quality)

    return offer_rendered(clock, server, t_frames, frame_bytes, latency_s, faults)


def offer_rendered(clock, server, t_frames, frame_bytes, latency_s, faults):
    """Offer frame i's bytes (frame_bytes(i): rendered and encoded now) at its capture time
    t_frames[i] + latency_s on the simulated clock; a frame that could not be ready on time is
    skipped, as a camera does. Returns {"rendered", "skipped_slow", "stopped", "late_offers",
    "render_ms": [...]}."""
    out = {"rendered": 0, "skipped_slow": 0, "stopped": 0, "late_offers": 0, "render_ms": []}
    render_s = None  # running estimate of one render + encode, wall s
    for i, t in enumerate(t_frames):
        if active(faults, "camera-stop", t):
            out["stopped"] += 1
            continue
        due = t + latency_s
        if render_s is not None and clock.now() + render_s * clock.speed > due:
            out["skipped_slow"] += 1  # it could not be ready on time: the camera skips it
            continue
        w0 = time.perf_counter()
        data = frame_bytes(i)
        spent = time.perf_counter() - w0
        render_s = spent if render_s is None else 0.7 * render_s + 0.3 * spent
        out["render_ms"].append(round(spent * 1e3, 2))
        out["rendered"] += 1
        if clock.now() > due:
            out["late_offers"] += 1
        clock.wait_until(due)
        server.offer(data)
    return out


# -- the randomised world (sitl.world) ----------------------------------------------------------------


def world_patches(world, t, faults=()):
    """The world's painted ground at simulated time t with the camera's faults: an occluded
    landmark's disc is not painted, a spurious one is painted at the distractor's place."""
    from sitl.camera_model import Patch

    patches = list(world.distractors)
    lmap = world.landmark_map()
    for j, (name, lm) in enumerate(zip(LANDMARKS, world.landmarks, strict=True)):
        if active(faults, "occlude", t, name):
            continue
        p = spurious_position_w(lmap, j) if active(faults, "spurious", t, name) else lm.position_w
        patches.append(Patch((float(p[0]), float(p[1])), (float(lm.diameter_m),), tuple(lm.paint_bgr)))
    return patches


def world_detections(world, motion, t_cap, t_stamp, start_s=0.0, faults=(), sigma_px=0.3):
    """Detections mode in a world: [(t_stamp_s, [uv or None] * 3)], each frame's centroids through
    the true camera and mount at its true capture time (start_s + t_cap), stamped at t_stamp
    (simulated s; the stamps carry the world's offset and jitter) and delivered in that order."""
    cam, lmap = world.camera_true(), world.landmark_map()
    rng = world.rng("noise")
    out = []
    for t, ts, (r_cw_w, C_wc) in zip(t_cap, t_stamp, world.camera_poses(motion, start_s + np.asarray(t_cap)),
                                     strict=True):
        positions = lmap.positions_w.copy()
        for j, name in enumerate(LANDMARKS):
            if active(faults, "spurious", t, name):
                positions[j] = spurious_position_w(lmap, j)
        uv = cam.project((positions - r_cw_w) @ C_wc) + rng.normal(0, sigma_px, (3, 2))
        row = []
        for j, lm in enumerate(lmap.landmarks):
            if not (np.isfinite(uv[j]).all() and cam.in_image(uv[j:j + 1], 2.0).all()) or \
                    active(faults, "occlude", t, LANDMARKS[j]):
                row.append(None)
                continue
            if not active(faults, "spurious", t, LANDMARKS[j]):
                uv[j] += centroid_bias_px(cam, r_cw_w, C_wc, lm)
            row.append(uv[j].copy())
        out.append((float(ts), row))
    return out


def run_world_images(clock, world, motion, t_cap, t_stamp, start_s, server, boot, *, latency_s=0.05,
                     encoding=JPEG, faults=()):
    """Images mode in a world: each frame rendered by the world (:meth:`sitl.world.World.render`:
    true camera and mount, textured ground, distractors, rolling shutter, blur, noise, exposure)
    at its true capture time start_s + t_cap, encoded at the world's JPEG quality and chroma,
    stamped at t_stamp (the world's offset and jitter) and offered at capture + latency on the
    simulated clock (t_cap, t_stamp simulated s). Returns the counts as :func:`run_images`."""
    import dataclasses

    renderer = world.renderer()
    effects = dataclasses.replace(world.effects, jpeg_quality=None)  # the link encodes it once
    rng = world.rng("noise")

    def frame_bytes(i):
        t = t_cap[i]
        image = world.render(renderer, motion, start_s + float(t), rng, world_patches(world, t, faults), effects)
        return encode_frame(boot.us(float(t_stamp[i])), image, encoding, world.effects.jpeg_quality or 90,
                            world.effects.jpeg_chroma)

    return offer_rendered(clock, server, t_cap, frame_bytes, latency_s, faults)
