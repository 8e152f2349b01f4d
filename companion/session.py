"""The service's synchronous brain: MAVLink messages and camera detections in, bytes to send out.

Everything the daemon (the asyncio shell) does not do lives here, so that it is deterministic
and testable without sockets: every input comes with its arrival time ``now_ns`` on our
monotonic clock, every output is MAVLink bytes for the autopilot. The daemon calls
:meth:`Session.on_bytes` for each datagram or read, :meth:`Session.on_detections` for each
camera frame's detections (or :meth:`Session.on_frame_detection` for the detector's result on a
frame it processed, after :meth:`Session.frame_prior`) and :meth:`Session.tick_second` once a
second. The vision output is driven by the autopilot's IMU time, not by a clock of ours: the
first IMU sample at or after each output instant (a grid of ``1 / output_rate_hz`` on the IMU
clock) sends it. So the same calls give the same bytes, live or replayed from a recording, at any
simulator speed; and when the IMU stops, so does the output (there is nothing to coast on).
:attr:`Session.events` collects what happened (fix results, phase changes, resets, output
starting and stopping) as JSON-ready records for the recording; whoever reads them clears it.

What it does, in order of the message flow:

* identity: our HEARTBEAT as an onboard controller (component 197) with the autopilot's system id
  once its HEARTBEAT arrives (unless configured); it then asks for the streams it needs with
  MAV_CMD_SET_MESSAGE_INTERVAL and repeats each request every second until that message arrives
  (a COMMAND_ACK does not say which message it acknowledges; the ack results are counted). With
  ``imu_message: auto`` it asks for HIGHRES_IMU and, if none has come after 3 s (ArduPilot builds
  it only with AP_MAVLINK_MSG_HIGHRES_IMU_ENABLED), for RAW_IMU, and uses HIGHRES_IMU whenever
  it comes;
* time: TIMESYNC requests are answered with our clock; our own requests learn the offset (from
  the autopilot's replies to them only: the system and component of its HEARTBEAT, a ts1 we
  sent); the core runs on the autopilot's IMU clock, our outputs are stamped on ours;
* initialisation: the SINS starts from the autopilot's solution while it is trusted (GPS_RAW_INT
  fix type >= 3 and, where EKF_STATUS_REPORT is sent, attitude, velocity and absolute horizontal
  position flagged good), re-aligning every ``realign_s`` until the phase leaves idle; the
  ellipsoidal height comes from GPS_RAW_INT's alt_ellipsoid (MSL + undulation otherwise);
* the autopilot's clock going back by more than a second (a reboot) resets the filter and bumps
  the reset counter;
* detections: the three landmark centroids of a frame, stamped at capture on the autopilot's IMU
  clock, go through P3P with the SINS prediction as prior, then into the filter at their own time
  (the estimator's delayed-fusion horizon absorbs the camera latency);
* barometric aiding: SCALED_PRESSURE's ``press_abs`` gives the ISA pressure altitude; referred to
  the SINS's ellipsoidal height by a stored offset, it closes the strapdown's aided vertical loop
  (``VerticalMode.AIDED``). The loop is outside the filter's error model (which takes the vertical
  channel as free): while it runs, the filter's vertical velocity, height and accelerometer-bias
  correlations describe dynamics the SINS does not have. So with fixes that measure height
  (``xyz_att``, the camera's height being absolute) the loop runs only once they have ended
  (no accepted fix for ``BARO_FIX_HOLD_S``: the landmarks leave the view near touchdown), with
  the offset referred to the height corrected by the last accepted fix; before the first fix
  and while they come, the channel is free, as without a barometer (a loop closed from the
  alignment until the first fix made the SITL landing gate most of its fixes). With ``xy_att``
  fixes (no height) the barometer is the only height aid: the offset is taken at alignment (or
  at the first sample after it) and the loop runs throughout. A pressure that is not finite or
  outside 300-1100 hPa is refused and counted; the loop also opens when no sample has come for
  ``BARO_STALE_S`` of IMU time (counted once per episode);
* outputs: VISION_POSITION_ESTIMATE and VISION_SPEED_ESTIMATE while fusing, only while the output
  is believable: enough accepted fixes, no streak of rejected ones, position sigma within the
  limit, and the last accepted fix no older than the coasting limit. ``output_mode: fused`` sends
  the SINS+filter solution at the output rate; ``camera`` sends each fix the filter accepted,
  alone, stamped at its capture (no VISION_SPEED_ESTIMATE: a fix has no velocity). Starting and
  stopping is said in STATUSTEXT with the reason; a stop below ``decision_height_m`` (height above
  the touchdown point) says that the landing goes on without vision.

:meth:`Session.status` is the state and counters as one JSON-ready dict (``companion status``
reads it from the daemon); :meth:`Session.preflight` judges it for ``companion check``.
"""

import collections
import dataclasses
import logging
import math
import operator

import numpy as np

from companion import earth, eskf, frames, local_frame, mavlink_io, reference, vision
from companion.estimator import Estimator
from companion.phases import AUTOPILOT_PX4, AutopilotState, Phase, PhaseMachine
from companion.photogrammetry.pose import Prior, solve
from companion.reasons import Reason
from companion.strapdown import ImuLimits, NavState, VerticalMode, mechanise_kernel
from companion.timesync import TimeSync
from companion.vision import FixForm

log = logging.getLogger(__name__)

MAV_AUTOPILOT_INVALID = 8
MAV_TYPE_GCS = 6
MAV_MODE_FLAG_SAFETY_ARMED = 0x80
MAV_CMD_DO_GO_AROUND = 191
ORIGIN_RETRY_S = 5  # seconds after the autopilot's first HEARTBEAT, and between, SET_GPS_GLOBAL_ORIGIN
EKF_GOOD = 0x01 | 0x02 | 0x10  # attitude, horizontal velocity, absolute horizontal position
CLOCK_JUMP_US = 1_000_000  # the IMU clock ahead of ours by more: a jump, reset like a reboot
CLOCK_BACKSTEP_US = 50_000  # the IMU clock going back by more (10 samples): a clock fault, not a reorder
# the outcomes that say the camera and the filter disagree: a streak of them stops the output. A
# frame without a fix (landmarks out of view near touchdown, too small far out, a late frame) says
# nothing of the filter, nor does one the camera cannot decide (two candidate triples or P3P
# branches both fit the prior: landmark_ambiguous, ambiguous_solution, near touchdown as the discs
# leave the view): the output coasts through them. (They stopped it 2-6 s before touchdown in 3
# of 4 randomised landings while the coasting solution was 1-3 m off.)
DISAGREEING = frozenset({Reason.GATED, Reason.NO_CONSISTENT_SOLUTION, Reason.NUMERICAL_FAULT})
CAMERA_ALIGN_DT_S = (0.5, 2.0)  # two unique fixes this far apart start the SINS from the camera
FUTURE_FIXES = 20  # frames held while the IMU stream catches up (2 s at 10 Hz)
TIMESYNC_ASKED = 8  # our latest requests a reply may answer (1.6 s of them at 5 Hz, 8 s at 1 Hz)
BARO_RANGE_HPA = (300.0, 1100.0)  # ~9 km above to ~700 m below sea level: anything else is a fault
BARO_STALE_S = 1.0  # IMU time without a pressure sample after which the vertical loop opens
BARO_FIX_HOLD_S = 1.0  # xyz_att: the baro takes over this long after the last accepted fix
REFERENCE_INTERVAL_S = 0.5  # the autopilot's solution into the filter at 2 Hz (its GNSS error is slow)
REFERENCE_AFTER_CAMERA_S = 5.0  # and not within this of a camera fix offered to the filter (the camera leads)
REFERENCE_LAG_S = 0.2  # fused this long after its time: behind the camera's latency
REFERENCE_QUEUE = 16  # of the autopilot's solutions kept for that (1.6 s at 10 Hz)
REFERENCE_REALIGN = 5  # refused in a row: the SINS restarts from the autopilot's solution
COAST_SAY_S = 1.0  # the output goes on this long after the last accepted fix: said as coasting
HIGHRES_ABS_PRESSURE = 0x200  # HIGHRES_IMU.fields_updated bit 9: abs_pressure is filled
# looked up at every IMU sample: an enum member's attribute lookup costs ~70 ns
_ACCEPTED, _IMU_GAP, _IDLE = Reason.ACCEPTED, Reason.IMU_GAP, Phase.IDLE
IMU_STALE_NS = 500_000_000  # no IMU message for this long (our clock): the output has stopped
# an output whose state is older than this on our clock when it would go out (the backlog of a
# stalled loop or link) is not sent: ArduPilot takes a vision message near its arrival (its jitter
# correction, VISO_DELAY_MS), PX4 drops one behind its fusion horizon; a burst of them after a
# 0.3 s stall put positions 3 m off at 10 m/s (test_fault_matrix: the stalled link)
OUTPUT_LATE_US = 100_000
ARM_ATTITUDE_LIMIT_DEG = 10.0  # ArduPilot's pre-arm check of vision attitude against the AHRS
IMU_RATE_READY = 0.8  # companion check: the IMU must arrive at >= 80 % of the requested rate
OUTPUT_MESSAGES = ("VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE", "ODOMETRY", "ATT_POS_MOCAP",
                   "GPS_INPUT", "LANDING_TARGET")
GPS_INPUT_SATELLITES = 10  # what GPS_INPUT claims: ArduPilot's EKF wants >= 6 to use a GNSS
CODEC_PROBLEMS = tuple(name for name in mavlink_io.COUNTERS if name != "received")  # as health counters
_codec_problems = operator.attrgetter(*CODEC_PROBLEMS)
STREAMS = ("ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "EXTENDED_SYS_STATE",
           "SCALED_PRESSURE", "EKF_STATUS_REPORT", "MISSION_CURRENT", "GPS_GLOBAL_ORIGIN")


def largest_eigenvalue_sym3(M):
    """The largest eigenvalue of a symmetric 3 x 3 matrix (nested lists or an array), in closed
    form (the trigonometric solution of the characteristic cubic; Smith 1961). Float math:
    numpy's eigvalsh costs ~5 us a call, and the output checks one at every instant."""
    (a, b, c), (_, d, e), (_, _, f) = M
    off2 = b * b + c * c + e * e
    q = (a + d + f) / 3.0
    p = math.sqrt(((a - q) ** 2 + (d - q) ** 2 + (f - q) ** 2 + 2.0 * off2) / 6.0)
    if p == 0.0:
        return q  # a multiple of the identity
    a, d, f = (a - q) / p, (d - q) / p, (f - q) / p
    b, c, e = b / p, c / p, e / p
    half_det = 0.5 * (a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c))
    return q + 2.0 * p * math.cos(math.acos(min(1.0, max(-1.0, half_det))) / 3.0)


def detections_input(uv_px, settings):
    """on_detections' centroids as the solver takes them: (uv (3, 2) px, sigma (3, 2) px), or
    (None, None) when a landmark is missing."""
    uv = np.array([(math.nan, math.nan) if p is None else p for p in uv_px], dtype=float)
    if uv.shape != (3, 2):
        raise ValueError(f"on_detections: expected 3 [u, v] pairs, got shape {uv.shape}")
    if not np.isfinite(uv).all():
        return None, None
    return uv, np.full((3, 2), settings.detection_sigma_px)


def frame_detection_input(record, settings):
    """on_frame_detection's accepted record as the solver takes it: (uv (3, 2) px, sigma (3, 2) px).
    The detector's sigma is its pixel noise alone; what it cannot see (JPEG, the disc's edge
    sampling, calibration) is floored by the configured centroid sigma."""
    sigma_px = np.maximum(np.array(record["sigma_px"], dtype=float), settings.detection_sigma_px)
    return np.array(record["uv_px"], dtype=float), sigma_px


@dataclasses.dataclass(frozen=True)
class ServiceSettings:
    """The service's settings (loaded and validated by companion.config).

    touchdown_lla: (lat, lon rad, ellipsoidal h m) of the landmark frame's origin; camera, mount,
    landmark_map: photogrammetry objects; filter: FilterConfig; imu_message: "auto",
    "HIGHRES_IMU" or "RAW_IMU"; imu_rate_hz, output_rate_hz; output_frame: "ekf_origin" or "touchdown";
    local_frame: the ekf_origin frame's arithmetic, "auto" (the autopilot's own, from its HEARTBEAT),
    "px4", "ardupilot" or "tangent" (companion.local_frame);
    detection_sigma_px: centroid one-sigma; pos_sd_limit_m: largest position sigma we send;
    pos_sd_floor_m: added (in quadrature) to the sent position sigma for unmodelled errors;
    min_fixes: accepted fixes before the first output; max_rejected_streak (of fixes the filter or
    P3P's prior check refused: DISAGREEING); coast_limit_s: the longest coast after the last
    accepted fix (None: as long as the position sigma stays within pos_sd_limit_m);
    capture_time_sd: a frame's capture-time uncertainty, s (one sigma; its effect at the vehicle's
    speed and body rate is added to each fix's covariance); reset_after_s, reset_fixes: the
    filter is reset to the camera after refusing fixes for reset_after_s while the last
    reset_fixes of them agreed among themselves;
    realign_s: without transfer_alignment, the SINS restarts from the autopilot's trusted solution
    every realign_s while idle; transfer_alignment: instead, that solution is fused as a
    measurement (companion.reference) with reference_noise, so the biases are learnt in flight;
    system_id: ours (None: the autopilot's); shadow: compute but send no vision;
    baro_aiding: SCALED_PRESSURE aids the SINS's vertical channel; output_mode: "fused" or
    "camera"; decision_height_m: below it (above the touchdown point), a stop of the output is
    reported as final for this landing; messages: what goes out at each output instant
    (OUTPUT_MESSAGES); signing_key: the 32-byte MAVLink 2 secret (None: no signing); go_around:
    ask for MAV_CMD_DO_GO_AROUND when the output stops below decision_height_m (once per
    alignment); set_origin: an autopilot without an EKF origin gets the touchdown point as its
    origin (SET_GPS_GLOBAL_ORIGIN, every ORIGIN_RETRY_S until GPS_GLOBAL_ORIGIN comes).
    """

    touchdown_lla: tuple
    camera: object
    mount: object
    landmark_map: object
    filter: object
    imu_message: str = "auto"
    imu_rate_hz: float = 200.0
    output_rate_hz: float = 30.0
    output_frame: str = "ekf_origin"
    local_frame: str = "auto"
    detection_sigma_px: float = 0.5
    pos_sd_limit_m: float = 10.0
    pos_sd_floor_m: float = 0.2
    min_fixes: int = 5
    max_rejected_streak: int = 5
    coast_limit_s: float | None = None
    capture_time_sd: float = 0.005
    reset_after_s: float = 5.0
    reset_fixes: int = 10
    realign_s: float = 1.0
    transfer_alignment: bool = True
    reference_noise: reference.ReferenceNoise = reference.ReferenceNoise()
    system_id: int | None = None
    shadow: bool = False
    baro_aiding: bool = True
    output_mode: str = "fused"
    decision_height_m: float = 30.0
    messages: tuple = ("VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE")
    signing_key: bytes | None = dataclasses.field(default=None, repr=False)  # never in a log line
    go_around: bool = False
    set_origin: bool = False


@dataclasses.dataclass
class _Autopilot:
    system_id: int | None = None
    autopilot: int = 0
    vehicle_type: int = 0
    custom_mode: int = 0
    armed: bool = False
    landed_state: int | None = None
    gps_fix: int = 0
    undulation_m: float | None = None
    ekf_flags: int | None = None
    position: tuple | None = None  # (time_boot_ms, lat, lon, alt_msl_m, vn, ve, vd)
    q_nb: tuple | None = None
    q_time_ms: int | None = None  # ATTITUDE_QUATERNION's time_boot_ms
    origin: tuple | None = None  # (lat rad, lon rad, alt_msl_m)
    mission_seq: int | None = None  # MISSION_CURRENT's item
    mission_command: int | None = None  # that item's MAV_CMD (MISSION_ITEM_INT), None until known
    component_id: int | None = None  # of its HEARTBEAT: the one whose TIMESYNC replies we take


def compile_kernels():
    """The core's scalar kernels (:mod:`companion.kernels`): (the mechanisation, the output's
    pose covariance), compiled now if they were not (1.5 s, 0.3-0.4 s from numba's cache).
    A Session calls it when it is built; a command that times its work calls it before."""
    return mechanise_kernel(), eskf.pose_covariance_kernel()


class Session:
    """One link to one autopilot. Attributes: ``estimator`` (None until aligned), ``phases``,
    ``timesync``, ``reset_counter``, ``counters`` (str -> int)."""

    def __init__(self, settings, reset_counter=0, *, signing_timestamp=0, unix_offset_ns=0, solve=solve):
        """reset_counter: the persisted one; signing_timestamp: the persisted MAVLink 2 signing
        timestamp (10 us since 2015); unix_offset_ns: unix time minus our monotonic clock (the
        only use of a calendar: signing timestamps and GPS time come from now_ns + it, so a
        replay with the recorded offset signs and stamps the same); solve: the photogrammetric
        solver, called as pose.solve (a replay passes one whose prior-free work another process
        did ahead: the same PsFix)."""
        self.settings = settings
        self._solve = solve
        # compiled now, not at the first alignment, in the daemon's loop
        _, self._pose_covariance = compile_kernels()
        self._now_ns = 0  # the arrival time of the call being handled
        self._unix_offset_ns = int(unix_offset_ns)
        self.codec = mavlink_io.Codec(settings.system_id or 1, signing_key=settings.signing_key,
                                      signing_timestamp=signing_timestamp, clock=self._unix_s)
        self.timesync = TimeSync()
        self._timesync_asked = collections.deque(maxlen=TIMESYNC_ASKED)  # ts1 of our requests
        self.phases = PhaseMachine()
        self.estimator = None
        self.reset_counter = reset_counter
        self.counters = {}
        self._autopilot_ids = None  # (system, component) of the first autopilot HEARTBEAT, for good
        self._other_senders = set()  # senders not the autopilot already logged (bounded)
        self._other_autopilots = set()  # second autopilots already said (bounded)
        # set when a message of the autopilot arrives; whoever reads it clears it (the daemon's
        # udpin link answers the address the autopilot's datagrams come from, nobody else's)
        self.autopilot_heard = False
        self._camera_height = settings.filter.fix_form is FixForm.XYZ_ATT  # the fixes measure height
        self._C_we = earth.C_en(*settings.touchdown_lla[:2]).T  # ECEF -> touchdown NED axes
        self._codec_problems = None  # the codec's problem counters last copied into counters
        self.ap = _Autopilot()
        self._seconds = 0
        self._ap_seconds = 0  # tick_seconds since the autopilot's first HEARTBEAT
        self._seen = set()  # message types received since the start or the last autopilot reboot
        self._routes = {}  # message type -> (its rx_ counter, its _on_ handler or None)
        self._raw_requested = False
        self._rerequest = False
        self._future = collections.deque(maxlen=FUTURE_FIXES)  # frames ahead of the IMU stream
        self._last_imu_us = None
        self._last_imu_ns = None  # our clock at the last valid IMU sample
        self._imu_stopped = False
        self._last_align_t = -math.inf
        self._accepted = 0
        self._rejected_streak = 0
        self._last_fix_t = None
        self._sent_vision = False
        self._imu_kind = None  # the IMU message in use
        self._imu_used = 0  # valid samples of it received (for the rate)
        self._imu_window = None  # (samples, time_usec) at the last tick_second
        self.imu_rate_hz = None  # the rate actually received, on the autopilot's clock
        self._baro = None  # (time s on the autopilot's clock, ISA pressure altitude m)
        self._baro_offset_m = None  # ellipsoidal height of the SINS minus the pressure altitude
        self._baro_aiding = False
        self._baro_stale = False
        self._next_output_t = -math.inf  # IMU time of the next fused output
        self._align_source = None  # how the SINS was started: "autopilot_gnss" or "camera"
        self._align_fix = None  # the first unique camera fix of a camera alignment
        self._go_around_sent = False
        self._output_on = False  # whether the last output instant sent (for the STATUSTEXT)
        self._output_late = False  # the last output instant was a backlog's (said once)
        self._coasting = False  # the output is on with no accepted fix for COAST_SAY_S (said once)
        self._fix_bias = None  # the latest accepted fix's calibration and mount covariance (6, 6), PsFix.cov_bias
        self._omega_ib_b = (0.0, 0.0, 0.0)  # the latest IMU sample's body rate, rad/s
        self._takeover_said = False  # the biases' sigmas said at the first accepted fix of an alignment
        self._reference_t = -math.inf  # the autopilot's solution last offered to the filter (its time, s)
        self._camera_offered_t = -math.inf  # the capture time of the last camera fix offered to it
        # the autopilot's latest solutions ((GLOBAL_POSITION_INT fields), q_nb, its time ms), waiting
        # REFERENCE_LAG_S before they are fused
        self._recent_solutions = collections.deque(maxlen=REFERENCE_QUEUE)
        self._reference_refused = 0  # of those in a row the filter refused
        self.events = []  # JSON-ready records of what happened, for the recording

    # -- inputs ------------------------------------------------------------------------------

    def imu_silent(self, now_ns):
        """Whether the IMU stream, once it came, has been silent for IMU_STALE_NS (our clock)."""
        return self._last_imu_ns is not None and now_ns - self._last_imu_ns > IMU_STALE_NS

    @property
    def imu_time_usec(self):
        """The latest IMU sample's time on the autopilot's clock, us (None before one came)."""
        return self._last_imu_us

    def on_bytes(self, data, now_ns):
        """Bytes from the autopilot's link; returns the bytes to send back (a list)."""
        self._now_ns = now_ns
        # the fast path only for the autopilot's frames: the rest goes through on_message's rule
        imu = None if self._autopilot_ids is None else self.codec.highres_imu(data)
        if imu is not None:  # the 200 Hz stream: the same steps as on_message, without its object
            self.autopilot_heard = True
            self._received("HIGHRES_IMU", "rx_highres_imu")
            out = self._highres(*imu, now_ns)
            if self._codec_problems is not None:
                return out  # a frame the codec took whole changes none of its problem counters
        else:
            out = []
            for msg in self.codec.feed(data):
                out += self.on_message(msg, now_ns)
        problems = _codec_problems(self.codec)
        if problems != self._codec_problems:  # rare: compared in one C call, copied when changed
            self._codec_problems = problems
            for name, value in zip(CODEC_PROBLEMS, problems, strict=True):
                if value or name == "bad_data":
                    self.counters[name] = value
        return out

    def _unix_s(self):
        return (self._now_ns + self._unix_offset_ns) * 1e-9

    # The one sender rule (docs/security.md, "Whom we believe"): only the autopilot - the system
    # and component of the first HEARTBEAT that says it is one (mavlink_io.is_autopilot_heartbeat),
    # kept for good (its reboot is the same autopilot) - feeds the Session. Anyone's HEARTBEAT is
    # looked at (to find the autopilot, to report a second one); anyone's TIMESYNC (a request is
    # answered, a reply is checked for its sender by _on_timesync). Everything else from anyone
    # else, and everything before the autopilot's first HEARTBEAT, is counted and ignored.
    _ANY_SENDER = frozenset({"HEARTBEAT", "TIMESYNC"})
    _SENDERS_SAID = 16  # senders not the autopilot that are logged (once each); the rest only counted

    def on_message(self, msg, now_ns):
        kind = msg.get_type()
        if (kind not in self._ANY_SENDER
                and (msg.get_srcSystem(), msg.get_srcComponent()) != self._autopilot_ids):
            return self._not_autopilot(msg)
        route = self._routes.get(kind)
        if route is None:  # the first of its kind: its counter and handler, looked up once
            route = self._routes[kind] = (f"rx_{kind.lower()}", getattr(self, f"_on_{kind.lower()}", None))
        counter, handler = route
        self._received(kind, counter)
        out = handler(msg, now_ns) if handler is not None else []
        if (msg.get_srcSystem(), msg.get_srcComponent()) == self._autopilot_ids:
            self.autopilot_heard = True
        return out

    def _not_autopilot(self, msg):
        """A message the sender rule refuses: counted (one counter each way), its sender said once."""
        if self._autopilot_ids is None:
            self._count("ignored_before_autopilot")
            return []
        self._count("ignored_not_autopilot")
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src not in self._other_senders and len(self._other_senders) < self._SENDERS_SAID:
            self._other_senders.add(src)
            log.warning("messages of system %d component %d ignored: not the autopilot (%d/%d)", *src,
                        *self._autopilot_ids)
        return []

    def _received(self, kind, counter):
        self.counters[counter] = self.counters.get(counter, 0) + 1
        self._seen.add(kind)

    def on_detections(self, time_usec, uv_px, now_ns):
        """The R, G, B centroids of a frame captured at time_usec (autopilot IMU clock): a list
        of three [u, v] px, each None (or NaN) for a landmark the detector did not find (counted
        as ``landmark_missing``), with the configured ``detection_sigma_px``. Returns bytes to
        send (STATUSTEXT of a phase change, the output in ``camera`` mode)."""
        self._now_ns = now_ns
        uv, sigma_px = detections_input(uv_px, self.settings)
        if uv is None:
            return self._frame(time_usec, None, None, Reason.LANDMARK_MISSING, now_ns)
        return self._frame(time_usec, uv, sigma_px, None, now_ns)

    def frame_prior(self):
        """The SINS's pose prediction for the detector's windows on a frame just received (a
        photogrammetry Prior: the latest solution, the frame being at most the fusion horizon
        behind it); None before alignment (the frame cannot be used)."""
        if self.estimator is None:
            return None
        return self._prior()

    def on_frame_detection(self, time_usec, record, now_ns):
        """The detector's result on a frame captured at time_usec (autopilot IMU clock), as the
        JSON-ready record the daemon makes of it: {"reason": Reason value, "uv_px": three [u, v]
        or None, "sigma_px": three [su, sv] or None} (raw image pixels). A rejected frame is
        counted by its reason. Returns bytes to send."""
        self._now_ns = now_ns
        reason = Reason(record["reason"])
        if reason is not Reason.ACCEPTED:
            return self._frame(time_usec, None, None, reason, now_ns)
        return self._frame(time_usec, *frame_detection_input(record, self.settings), None, now_ns)

    def _frame(self, time_usec, uv_px, sigma_px, reason, now_ns):
        """A frame's centroids (3, 2) and their sigmas (3, 2), or the reason it gave none.

        A frame stamped ahead of the latest IMU sample (the IMU stream runs late, the camera is on
        time) is held, up to FUTURE_FIXES of them, and fused when the IMU time reaches it."""
        est = self.estimator
        if est is None:
            if reason is None and self._camera_alignment_possible():
                return self._camera_alignment(time_usec, uv_px, sigma_px)
            self._count("fix_no_sins")
            return []
        if reason is not None:
            return self._fix_outcome(time_usec * 1e-6, reason, None)
        if time_usec * 1e-6 > est.sins.t + est.config.max_fix_age:
            if len(self._future) == self._future.maxlen:
                self._count("fix_dropped_future_full")
            self._future.append((time_usec, uv_px, sigma_px))
            self._count("fix_held_for_imu")
            return []
        return self._fuse_detection(time_usec, uv_px, sigma_px, now_ns)

    def _prior(self):
        est = self.estimator
        nav = est.nav()
        r_bw_w = earth.ned_from_lla(np.array([nav.lat, nav.lon, nav.h]), self.settings.touchdown_lla)
        var = est.P.diagonal().tolist()
        return Prior(r_bw_w, self._C_wn(nav) @ nav.C_nb, sigma_pos=max(math.sqrt(max(var[0:3])), 1.0),
                     sigma_att=max(math.sqrt(max(var[6:9])), math.radians(0.5)))

    def _fuse_detection(self, time_usec, uv_px, sigma_px, now_ns):
        est = self.estimator
        t = time_usec * 1e-6
        s = self.settings
        ps = self._solve(t, uv_px, sigma_px, s.camera, s.mount, s.landmark_map, prior=self._prior())
        if ps.reason is not Reason.ACCEPTED:
            return self._fix_outcome(t, ps.reason, None)
        fix = ps.to_pose_fix(self.settings.touchdown_lla)
        self._camera_offered_t = t
        if s.capture_time_sd > 0.0:
            sol = est.sins.solution
            cov = fix.cov + vision.capture_time_cov(sol[3:6], self._omega_ib_b, frames.rpy_from_q(sol[6:]),
                                                    s.capture_time_sd)
            if ps.jacobian is not None:
                # the same time uncertainty landmark by landmark (a rolling shutter images each at
                # its own row's time, a few ms apart): each centroid moves by the image's speed
                # times it, f (|omega| + |v| / range) px/s: 2 px at 15 deg/s on a 1700 px focal
                # length, where a frame's own noise is ~0.5 px (randomised world 101: 6 m cross-track
                # errors sent with a 1.7 m sigma without it); J is the map frame's, n's to 1e-4 rad
                speed = math.sqrt(sol[3] ** 2 + sol[4] ** 2 + sol[5] ** 2)
                omega = math.sqrt(sum(w * w for w in self._omega_ib_b))
                s_px = s.camera.K[0, 0] * (omega + speed / max(ps.range_m, 1.0)) * s.capture_time_sd
                cov = cov + (s_px * s_px) * (ps.jacobian @ ps.jacobian.T)
            fix = dataclasses.replace(fix, cov=cov)
        result = est.on_pose_fix(fix)
        out = []
        if result.accepted:
            self._last_fix_t = t
            self._fix_bias = ps.cov_bias
            self._coasting = False
            self._rereference_baro()
            out += self._say_takeover()
        out += self._fix_outcome(t, result.reason, result.nis)
        if result.reason is Reason.GATED:
            out += self._reset_to_camera(t)
        if result.accepted and self.settings.output_mode == "camera":
            out += self._send_camera_fix(fix, now_ns)
        return out

    def _say_takeover(self):
        """At the first accepted fix of an alignment: how well the filter knows the IMU's biases
        as the camera takes over (STATUSTEXT and an event)."""
        if self._takeover_said:
            return []
        self._takeover_said = True
        gyro_dph, accel = self._bias_sd()
        self._event("takeover", gyro_bias_sd_dph=gyro_dph, accel_bias_sd_mps2=accel)
        return self.statustext(f"companion: camera takes over: bias sigma gyro {max(gyro_dph):.0f} deg/h, "
                               f"accel {max(accel):.3f} m/s2")

    def _bias_sd(self):
        """The filter's one-sigma gyro (deg/h) and accelerometer (m/s^2) biases, per body axis."""
        var = self.estimator.P.diagonal()
        return ([math.degrees(math.sqrt(v)) * 3600.0 for v in var[eskf.GYRO_BIAS].tolist()],
                [math.sqrt(v) for v in var[eskf.ACCEL_BIAS].tolist()])

    def _reset_to_camera(self, t):
        """After a refused fix at capture time t s: when fixes have been refused for
        reset_after_s while the last reset_fixes of them agree among themselves (the monitor's
        run), the filter is re-initialised from them (Estimator.reset_to_fixes): the reset
        counter goes up, STATUSTEXT says it, and the output waits for min_fixes accepted fixes
        again. A few spurious fixes do not agree with their neighbours and make no run."""
        est, s = self.estimator, self.settings
        since = self._last_fix_t if self._last_fix_t is not None else self._last_align_t
        run = est.monitor.consistent_run + 1
        if run < s.reset_fixes or t - since < s.reset_after_s:
            return []
        d = est.reset_to_fixes(t)
        if d is None:
            return []
        self._accepted = 0
        self._rejected_streak = 0
        self._last_fix_t = t
        if self._sent_vision:
            self.reset_counter = (self.reset_counter + 1) % 256
        moved_m = math.sqrt(float(d[0] ** 2 + d[1] ** 2 + d[2] ** 2))
        self._count("camera_resets")
        self._event("camera_reset", t_s=t, fixes=run, refused_s=t - since, moved_m=moved_m,
                    reset_counter=self.reset_counter)
        text = (f"companion: filter reset to the camera: {run} agreeing fixes refused for "
                f"{t - since:.1f} s, moved {moved_m:.1f} m")
        log.warning(text)
        return self.statustext(text)

    # -- periodic ---------------------------------------------------------------------------

    def tick_second(self, now_ns):
        """Heartbeat, our TIMESYNC request, stream requests not yet acknowledged; and the one
        check our clock makes: the IMU stream stopping (the output, driven by it, has stopped
        with it: that is said in STATUSTEXT)."""
        self._now_ns = now_ns
        self._seconds += 1
        if self.ap.system_id is not None:
            self._ap_seconds += 1
        self._measure_imu_rate()
        out = [self.codec.heartbeat()] + self.timesync_request(now_ns)
        if self.imu_silent(now_ns):
            if not self._imu_stopped:
                self._imu_stopped = True
                self._count("imu_stopped")
                log.warning("no IMU message for %.1f s", (now_ns - self._last_imu_ns) * 1e-9)
                out += self.statustext("companion: IMU messages stopped")
            out += self._output_transition("imu_stopped")
        if self.ap.system_id is not None:
            out += self._stream_requests()
            out += self._origin_request(now_ns)
            if self.ap.mission_seq is not None and self.ap.mission_command is None:  # not answered yet
                out.append(self.codec.mission_request_int(self.ap.system_id, self.ap.mission_seq))
        return out

    def _origin_request(self, now_ns):
        """SET_GPS_GLOBAL_ORIGIN to the touchdown point, when configured and the autopilot has none
        after ORIGIN_RETRY_S (its MSL altitude through the undulation GPS_RAW_INT gave, else 0)."""
        s = self.settings
        if (not s.set_origin or s.output_frame != "ekf_origin" or self.ap.origin is not None
                or self._ap_seconds < ORIGIN_RETRY_S or self._ap_seconds % ORIGIN_RETRY_S):
            return []
        lat, lon, h = s.touchdown_lla
        alt_msl = h - (self.ap.undulation_m or 0.0)
        out = [self.codec.set_gps_global_origin(self.ap.system_id, lat, lon, alt_msl, now_ns // 1000)]
        if not self.counters.get("origin_set_requests"):
            out += self.statustext("companion: no EKF origin: setting it to the touchdown point")
        self._count("origin_set_requests")
        return out

    def timesync_request(self, now_ns):
        """Our TIMESYNC request ([bytes]); tick_second sends one, ``companion check`` more."""
        self._now_ns = now_ns
        self._timesync_asked.append(int(now_ns))
        return [self.codec.timesync(0, now_ns)]

    def _output_instant(self, now_ns):
        """At an output instant: VPE + VSE in ``fused`` mode when fusing and believable (in
        ``camera`` mode only the bookkeeping: the fixes go out as they are accepted); the
        STATUSTEXT when the output starts or stops."""
        why_not = self.output_blocked()
        out = self._output_transition(why_not)
        if why_not:
            self._count(f"output_blocked_{why_not}")
            return out
        if self.settings.output_mode == "camera":
            return out
        est = self.estimator
        usec = self._local_usec(est.sins.t)
        if now_ns // 1000 - usec > OUTPUT_LATE_US:
            # a backlog (the loop or the link stalled): this state is old news to the autopilot
            if not self._output_late:
                log.warning("vision output %.0f ms behind its state (a backlog): not sent until it "
                            "catches up", (now_ns // 1000 - usec) * 1e-3)
            self._output_late = True
            self._count("output_late")
            return out
        self._output_late = False
        out += self._say_coasting()
        solution = est.sins.solution  # (lat, lon, h, v_n, v_e, v_d, q0, q1, q2, q3)
        origin = self._output_origin()
        r_n = self._output_point(*solution[:3], origin)
        rpy = frames.rpy_from_q(solution[6:])
        # attitude: rotation-vector covariance -> roll/pitch/yaw through the inverse Euler Jacobian;
        # what the filter cannot know is added: the errors the same fix after fix (the latest fix's
        # calibration and mount part, which averaging fixes does not remove: a focal length 1 % off
        # is 4 m along the line of sight at 400 m; its position block in the map's NED axes, n's to
        # 1e-4 rad here; its attitude block, in roll/pitch/yaw, as rotation-vector variance: the
        # mount's sigma is the same on each axis) and pos_sd_floor_m (the landmarks' survey, the rest)
        P = est.P
        if self._fix_bias is not None:
            P = P.copy()
            P[:3, :3] += self._fix_bias[:3, :3]
            P[6:9, 6:9] += self._fix_bias[3:, 3:]
        cov21, cov9 = self._pose_covariance(P, rpy[1], rpy[2], self.settings.pos_sd_floor_m**2)
        self._count("tx_vision_position_estimate")
        self._sent_vision = True
        if self.settings.shadow:
            return out
        return out + [self._encode(name, usec, solution, rpy, r_n, cov21, cov9, origin)
                      for name in self.settings.messages]

    def _say_coasting(self):
        """Once per episode: the output goes on COAST_SAY_S after the last accepted fix (the
        landmarks out of view), on the SINS with the biases the filter learnt and a growing sigma."""
        est = self.estimator
        if self._coasting or est.sins.t - self._last_fix_t <= COAST_SAY_S:
            return []
        self._coasting = True
        pos_sd = math.sqrt(largest_eigenvalue_sym3(est.P[0:3, 0:3].tolist()))
        self._count("output_coasting")
        self._event("output", state="coasting", pos_sd_m=pos_sd)
        return self.statustext(f"companion: vision output coasting: no fix for {COAST_SAY_S:.0f} s, "
                               f"position sigma {pos_sd:.1f} m")

    def _encode(self, name, usec, solution, rpy, r_n, cov21, cov9, origin):
        """One output message of the fused solution (Strapdown.solution; rpy: its roll, pitch,
        yaw; r_n about the output origin; the pose covariance's upper triangle cov21 and the
        velocity's cov9, see eskf.pose_covariance; docs/service.md says who reads which)."""
        c, P, rc = self.codec, self.estimator.P, self.reset_counter
        if name == "VISION_POSITION_ESTIMATE":
            return c.vision_position_estimate(usec, r_n, rpy, cov21, rc)
        if name == "VISION_SPEED_ESTIMATE":
            return c.vision_speed_estimate(usec, solution[3:6], cov9, rc)
        nav = self.estimator.nav()
        cov6 = np.array(mavlink_io.covariance_from_upper_triangle(cov21))
        C_bn = nav.C_nb.T
        if name == "ODOMETRY":
            twist = np.full((6, 6), 0.0)
            twist[:3, :3] = C_bn @ P[3:6, 3:6] @ C_bn.T
            twist[3:, 3:] = np.eye(3)  # rates are not sent (NaN): their variance says "unknown", 1 rad^2/s^2
            return c.odometry(usec, r_n, nav.q_nb, C_bn @ nav.v_eb_n, None, cov6, twist, rc)
        if name == "ATT_POS_MOCAP":
            return c.att_pos_mocap(usec, nav.q_nb, r_n, cov6)
        if name == "GPS_INPUT":
            h_sd = math.sqrt(np.linalg.eigvalsh(cov6[:2, :2]).max())
            unix_s = self._unix_s()  # a board without a real-time clock may think it is 1970
            gps_time_s = None
            if unix_s > mavlink_io.GPS_EPOCH_UNIX_S:
                gps_time_s = mavlink_io.gps_time_from_unix(unix_s)
            return c.gps_input(usec, nav.lat, nav.lon, nav.h - (self.ap.undulation_m or 0.0), nav.v_eb_n,
                               h_sd, math.sqrt(cov6[2, 2]), math.sqrt(np.linalg.eigvalsh(P[3:6, 3:6]).max()),
                               gps_time_s=gps_time_s, yaw=rpy[2], satellites_visible=GPS_INPUT_SATELLITES)
        # LANDING_TARGET: the touchdown point from the IMU point; PX4 takes it in local NED
        # (absolute), ArduPilot's precision landing relative, in body FRD
        r_tn = earth.ned_from_lla(np.array(self.settings.touchdown_lla), np.array([nav.lat, nav.lon, nav.h]))
        r_to = np.array(self._output_point(*self.settings.touchdown_lla, origin))
        frame = (mavlink_io.mavlink.MAV_FRAME_LOCAL_NED if self.ap.autopilot == AUTOPILOT_PX4
                 else mavlink_io.mavlink.MAV_FRAME_BODY_FRD)
        return c.landing_target(usec, C_bn @ r_tn, r_to, frame=frame)

    def _send_camera_fix(self, fix, now_ns):
        """``camera`` mode: one accepted fix alone, stamped at its capture, its own covariance
        (plus the floor) — independent of the autopilot's IMU, unlike the fused output."""
        if self.output_blocked():
            return []
        r_n = self._output_point(fix.lat, fix.lon, fix.h, self._output_origin())
        cov6 = np.array(fix.cov, dtype=float)
        cov6[:3, :3] += self.settings.pos_sd_floor_m**2 * np.eye(3)
        self._count("tx_vision_position_estimate")
        self._sent_vision = True
        if self.settings.shadow:
            return []
        usec = self._local_usec(fix.t)
        rpy = frames.rpy_from_q(np.asarray(fix.q_nb))
        return [self.codec.vision_position_estimate(usec, r_n, rpy, mavlink_io.upper_triangle(cov6),
                                                    self.reset_counter)]

    def _local_usec(self, t):
        """IMU time t s as a time on our clock (the one TIMESYNC answers with), us (nothing is sent
        before TIMESYNC converges)."""
        return self.timesync.local_from_remote_us(int(t * 1e6))

    def _output_transition(self, why_not):
        """STATUSTEXT (and an event) when the output starts or stops."""
        on = why_not is None
        if on == self._output_on:
            return []
        self._output_on = on
        est = self.estimator
        if on:
            self._event("output", state="started")
            return self.statustext("companion: vision output started")
        height = None
        if est is not None:
            nav = est.nav()
            height = -earth.ned_from_lla(np.array([nav.lat, nav.lon, nav.h]),
                                         np.array(self.settings.touchdown_lla))[2]
        self._event("output", state="stopped", why=why_not, height_m=height)
        text = f"companion: vision output stopped: {why_not}"
        out = []
        if height is not None and height < self.settings.decision_height_m and why_not != "not_fusing":
            if self.settings.go_around and not self._go_around_sent and self.ap.system_id is not None:
                self._go_around_sent = True
                self._count("go_around_requested")
                text += f" at {height:.0f} m, below decision height: go-around requested"
                out.append(self.codec.command_long(self.ap.system_id, MAV_CMD_DO_GO_AROUND))
            else:
                text += f" at {height:.0f} m, below decision height: landing continues without vision"
        log.warning(text)
        return self.statustext(text) + out

    def output_blocked(self):
        """Why no output may go out now (a short snake_case word), or None."""
        est = self.estimator
        if est is None:
            return "not_aligned"
        if self.phases.phase is not Phase.FUSING:
            return "not_fusing"
        if est.fault:
            return "filter_fault"
        if not self.timesync.converged:
            return "no_timesync"  # usec would be a guess: after a stall, seconds off its state
        if self._accepted < self.settings.min_fixes:
            return "not_converged"
        if self._rejected_streak >= self.settings.max_rejected_streak:
            return "rejected_streak"
        limit = self.settings.coast_limit_s
        if self._last_fix_t is None or (limit is not None and est.sins.t - self._last_fix_t > limit):
            return "coast_limit"
        if largest_eigenvalue_sym3(est.P[0:3, 0:3].tolist()) > self.settings.pos_sd_limit_m**2:
            return "covariance_limit"
        if self.settings.output_frame == "ekf_origin" and self.ap.origin is None:  # _output_origin() is None
            return "no_origin"
        return None

    # -- state, for companion status and companion check ----------------------------------------

    def status(self):
        """The state and counters as a JSON-ready dict (str keys; numbers, strings, None, bools).

        phase; autopilot (found, ids, mode, GNSS fix, EKF flags, trusted for alignment, origin
        known); aligned and how; imu (message in use, rate actually received on the autopilot's
        clock over the last tick_second window, samples); timesync; fixes by reason; output
        (frame, shadow, why blocked now, VPE computed and sent, blocked counts by reason); baro; attitude
        against the autopilot's ATTITUDE_QUATERNION (deg); camera detections received;
        reset_counter; messages received by type; every counter.
        """
        ap, c = self.ap, self.counters
        ts = self.timesync
        est = self.estimator

        def prefixed(prefix):
            return {k[len(prefix):]: v for k, v in sorted(c.items()) if k.startswith(prefix)}

        fixes = prefixed("fix_")
        return {
            "phase": self.phases.phase.value,
            "autopilot": {"found": ap.system_id is not None, "system_id": ap.system_id,
                          "autopilot": ap.autopilot, "vehicle_type": ap.vehicle_type,
                          "custom_mode": ap.custom_mode, "armed": ap.armed, "landed_state": ap.landed_state,
                          "gnss_fix_type": ap.gps_fix, "ekf_flags": ap.ekf_flags,
                          "trusted": self._trusted(), "origin_known": ap.origin is not None},
            "aligned": est is not None,
            "alignment": {"source": self._align_source if est is not None else None,
                          "count": c.get("aligned_autopilot_gnss", 0) + c.get("aligned_camera", 0),
                          "t_s": None if self._last_align_t == -math.inf else self._last_align_t},
            "imu": {"message": self._imu_kind, "rate_hz": self.imu_rate_hz, "samples": self._imu_used,
                    "requested_hz": self.settings.imu_rate_hz},
            "timesync": {"converged": ts.converged, "offset_ns": ts.offset_ns,
                         "skew_ppm": None if ts.skew is None else ts.skew * 1e6,
                         "last_rtt_ns": ts.last_rtt_ns,
                         "resets": ts.resets, "refused_rtt": ts.refused_rtt},
            "fixes": fixes,
            "camera": {"detections": sum(fixes.values()), "accepted": fixes.get("accepted", 0)},
            "output": {"frame": self.settings.output_frame, "origin_known": self._output_origin() is not None,
                       "shadow": self.settings.shadow, "blocked": self.output_blocked(),
                       "computed": c.get("tx_vision_position_estimate", 0),
                       "sent": 0 if self.settings.shadow else c.get("tx_vision_position_estimate", 0),
                       "blocked_counts": prefixed("output_blocked_")},
            "baro": {"enabled": self.settings.baro_aiding, "aiding": self._baro_aiding,
                     "samples": c.get("baro_samples", 0),
                     "refused": c.get("baro_non_finite", 0) + c.get("baro_out_of_range", 0),
                     "offset_m": self._baro_offset_m,
                     "pressure_altitude_m": None if self._baro is None else self._baro[1]},
            "filter": self._filter_status(),
            "attitude_vs_autopilot_deg": self.attitude_difference_deg(),
            "reset_counter": self.reset_counter,
            "resets": c.get("resets", 0),
            "messages": prefixed("rx_"),
            "bad_data": c.get("bad_data", 0),
            "counters": dict(sorted(c.items())),
        }

    def _filter_status(self):
        """The filter's health: its scale on the fixes' covariance (the adaptation), the windows'
        NIS and fix-to-fix scatter per row, the run of agreeing refused fixes, resets to the
        camera, and the biases it estimates with their sigmas; None before alignment."""
        est = self.estimator
        if est is None:
            return None
        m = est.monitor

        def finite(x):
            return None if math.isnan(x) else x

        gyro_sd, accel_sd = self._bias_sd()
        return {"r_scale": m.r_scale, "nis_mean": finite(m.nis_mean), "scatter_median": finite(m.scatter_median),
                "consistent_run": m.consistent_run, "camera_resets": self.counters.get("camera_resets", 0),
                "gyro_bias_dph": [math.degrees(b) * 3600.0 for b in est.sins.gyro_bias_b],
                "gyro_bias_sd_dph": gyro_sd,
                "accel_bias_mps2": list(est.sins.accel_bias_b), "accel_bias_sd_mps2": accel_sd}

    def attitude_difference_deg(self):
        """Our attitude against the autopilot's last ATTITUDE_QUATERNION: {"roll_pitch": tilt
        between the two down axes, "yaw": heading difference}, deg; None before both exist.
        (The quaternion is up to one stream period older than our solution.)"""
        if self.estimator is None or self.ap.q_nb is None:
            return None
        nav = self.estimator.nav()
        C_ap = frames.C_from_q(np.array(self.ap.q_nb))
        down = float(np.clip(nav.C_nb[:, 2] @ C_ap[:, 2], -1.0, 1.0))
        yaw = nav.rpy[2] - frames.rpy_from_q(np.array(self.ap.q_nb))[2]
        yaw = (yaw + math.pi) % (2.0 * math.pi) - math.pi
        return {"roll_pitch": math.degrees(math.acos(down)), "yaw": abs(math.degrees(yaw))}

    def preflight(self, status=None):
        """``companion check``'s verdict on a :meth:`status`: (ready, reasons, warnings), the
        reasons and warnings as short snake_case words."""
        st = self.status() if status is None else status
        reasons, warnings = [], []
        if not st["autopilot"]["found"]:
            reasons.append("no_autopilot")
        rate = st["imu"]["rate_hz"]
        if st["imu"]["samples"] == 0:
            reasons.append("no_imu")
        elif rate is None or rate < IMU_RATE_READY * self.settings.imu_rate_hz:
            reasons.append("imu_rate_low")
        if not st["timesync"]["converged"]:
            reasons.append("timesync_not_converged")
        if not st["autopilot"]["trusted"]:
            reasons.append("gnss_or_ekf_not_trusted")
        if not st["aligned"]:
            reasons.append("not_aligned")
        att = st["attitude_vs_autopilot_deg"]
        if att is not None and max(att.values()) > ARM_ATTITUDE_LIMIT_DEG:
            reasons.append("attitude_mismatch")
        if not st["output"]["origin_known"]:
            reasons.append("no_origin")
        if st["camera"]["detections"] == 0:
            warnings.append("no_detections")
        if self.settings.baro_aiding and st["baro"]["samples"] == 0:
            warnings.append("no_baro")
        return not reasons, reasons, warnings

    def _measure_imu_rate(self):
        """The IMU rate over the window since the last call, on the autopilot's clock."""
        now = (self._imu_used, self._last_imu_us)
        last, self._imu_window = self._imu_window, now
        if last is None or now[1] is None or last[1] is None:
            return
        samples, span_us = now[0] - last[0], now[1] - last[1]
        if samples == 0:
            self.imu_rate_hz = 0.0
        elif span_us > 0:
            self.imu_rate_hz = samples / (span_us * 1e-6)

    # -- message handlers ---------------------------------------------------------------------

    def _on_heartbeat(self, msg, now_ns):
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        is_autopilot = mavlink_io.is_autopilot_heartbeat(msg)
        first = self._autopilot_ids is None and is_autopilot
        if src != self._autopilot_ids and not first:
            return self._other_heartbeat(src, is_autopilot)
        if not is_autopilot:
            return []  # the autopilot's own, saying it is none (a bad frame that passed the CRC)
        ap = self.ap
        if first:
            self._autopilot_ids = self.codec.highres_sender = src
        ap.system_id, ap.component_id = src
        ap.autopilot, ap.vehicle_type, ap.custom_mode = msg.autopilot, msg.type, msg.custom_mode
        ap.armed = bool(msg.base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        out = []
        if first:
            if self.settings.system_id is None:
                self.codec.set_source_system(ap.system_id)
            out += self.statustext(f"companion: autopilot {ap.autopilot} type {ap.vehicle_type} "
                                    f"on system {ap.system_id}")
            out += self._stream_requests()
        return out + self._update_phase()

    def _other_heartbeat(self, src, is_autopilot):
        """A HEARTBEAT from another sender: a ground station or a peripheral is counted; a second
        autopilot is also said (once each, bounded): it is not followed."""
        if not is_autopilot or self._autopilot_ids is None:
            self._count("ignored_not_autopilot" if self._autopilot_ids else "ignored_before_autopilot")
            return []
        self._count("second_autopilot_heartbeat")
        if src in self._other_autopilots or len(self._other_autopilots) >= self._SENDERS_SAID:
            return []
        self._other_autopilots.add(src)
        log.warning("a second autopilot on system %d component %d: ignored (the autopilot is %d/%d)",
                    *src, *self._autopilot_ids)
        return self.statustext(f"companion: second autopilot {src[0]}/{src[1]} ignored")

    def _on_command_ack(self, msg, now_ns):
        # only the commands we send get a counter each: a flood of others is one counter, not
        # one per (command, result) pair
        known = msg.command in (mavlink_io.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, MAV_CMD_DO_GO_AROUND)
        self._count(f"ack_{msg.command}_{msg.result}" if known else "ack_unsolicited")
        return []

    def _on_timesync(self, msg, now_ns):
        reply = TimeSync.answer(msg.tc1, msg.ts1, now_ns)
        if reply is not None:
            return [self.codec.timesync(*reply)]  # anyone may ask (PX4 maps our usec so)
        # a reply: only the autopilot's, to one of our requests, is an offset of its clock from
        # ours (a router carries others: mavros or MAVSDK answering our requests on their clocks,
        # the autopilot answering theirs, with their ts1)
        if msg.ts1 not in self._timesync_asked:
            self._count("timesync_reply_not_ours")
        elif (msg.get_srcSystem(), msg.get_srcComponent()) != (self.ap.system_id, self.ap.component_id):
            self._count("timesync_reply_foreign")
        else:
            self._timesync_asked.remove(msg.ts1)
            self.timesync.on_reply(msg.tc1, msg.ts1, now_ns)
        return []

    def _on_gps_raw_int(self, msg, now_ns):
        self.ap.gps_fix = msg.fix_type
        alt_ellipsoid = getattr(msg, "alt_ellipsoid", 0)
        if alt_ellipsoid:
            self.ap.undulation_m = (alt_ellipsoid - msg.alt) * 1e-3
        return []

    def _on_ekf_status_report(self, msg, now_ns):
        self.ap.ekf_flags = msg.flags
        return []

    def _on_global_position_int(self, msg, now_ns):
        self.ap.position = (msg.time_boot_ms, math.radians(msg.lat * 1e-7), math.radians(msg.lon * 1e-7),
                            msg.alt * 1e-3, msg.vx * 1e-2, msg.vy * 1e-2, msg.vz * 1e-2)
        # for the transfer alignment, with the attitude of its instant (the quaternion comes first
        # or just after: matched at the next one, or now)
        self._recent_solutions.append((self.ap.position, self.ap.q_nb, self.ap.q_time_ms))
        return []

    def _on_attitude_quaternion(self, msg, now_ns):
        self.ap.q_nb = (msg.q1, msg.q2, msg.q3, msg.q4)
        self.ap.q_time_ms = msg.time_boot_ms
        recent = self._recent_solutions
        if recent and recent[-1][0][0] == msg.time_boot_ms:  # the position of this instant came first
            recent[-1] = (recent[-1][0], self.ap.q_nb, msg.time_boot_ms)
        return []

    def _on_gps_global_origin(self, msg, now_ns):
        self.ap.origin = (math.radians(msg.latitude * 1e-7), math.radians(msg.longitude * 1e-7),
                          msg.altitude * 1e-3)
        return []

    def _on_mission_current(self, msg, now_ns):
        """The current mission item: its command (is it a NAV_LAND?) is asked for when it changes."""
        if msg.seq == self.ap.mission_seq:
            return []
        self.ap.mission_seq, self.ap.mission_command = msg.seq, None
        return [self.codec.mission_request_int(self.ap.system_id or msg.get_srcSystem(), msg.seq)]

    def _on_mission_item_int(self, msg, now_ns):
        if msg.seq != self.ap.mission_seq or msg.mission_type != 0:
            return []
        self.ap.mission_command = msg.command
        return self._update_phase()

    def _on_extended_sys_state(self, msg, now_ns):
        self.ap.landed_state = msg.landed_state
        return self._update_phase()

    def _on_raw_imu(self, msg, now_ns):
        return self._imu("RAW_IMU", mavlink_io.imu_sample(msg), now_ns)

    def _on_scaled_imu(self, msg, now_ns):
        return self._imu("SCALED_IMU", mavlink_io.imu_sample(msg), now_ns)

    def _on_highres_imu(self, msg, now_ns):
        return self._highres(mavlink_io.imu_sample(msg), msg.fields_updated, msg.abs_pressure, msg.time_usec,
                             now_ns)

    def _highres(self, sample, fields_updated, abs_pressure_hpa, time_usec, now_ns):
        """A HIGHRES_IMU: its sample (an ImuSample or the Reason it is none) and its static pressure
        (hPa) at time_usec, the barometer where SCALED_PRESSURE is not streamed."""
        out = self._imu("HIGHRES_IMU", sample, now_ns)
        if fields_updated & HIGHRES_ABS_PRESSURE and not self.counters.get("rx_scaled_pressure"):
            self._baro_sample(abs_pressure_hpa, time_usec * 1e-6)
        return out

    def _imu(self, kind, sample, now_ns):
        """An IMU message of type kind: its ImuSample, or the Reason it has none."""
        wanted = self.settings.imu_message
        if wanted == "auto":
            wanted = "HIGHRES_IMU" if self.counters.get("rx_highres_imu") else "RAW_IMU"
        if kind != wanted:
            return []
        if kind != self._imu_kind:
            self._imu_kind, self._imu_used, self._imu_window = kind, 0, None
            if kind == "SCALED_IMU":
                # its time is time_boot_ms: 1 ms steps on a 5 ms interval, 20 % jitter of dt
                log.warning("IMU from SCALED_IMU: millisecond time stamps (a 200 Hz stream's intervals "
                            "jitter by 1 ms); prefer HIGHRES_IMU or RAW_IMU")
                self._count("imu_scaled_imu_warning")
        if isinstance(sample, Reason):
            self._count(f"imu_{sample.value}")
            return []
        out = []
        if self._last_imu_us is not None and sample.time_usec < self._last_imu_us - CLOCK_BACKSTEP_US:
            out += self._reset("the autopilot's clock went back (reboot?)")
        elif self._last_imu_us is not None and (sample.time_usec - self._last_imu_us) - (
                now_ns - self._last_imu_ns) // 1000 > CLOCK_JUMP_US:
            # ahead of our own clock by more than a second: not a gap (that takes as long on ours)
            out += self._reset("the autopilot's clock jumped ahead")
        if self._last_imu_us is None or sample.time_usec > self._last_imu_us:
            # the stream lives while its time moves: a stuck clock is a stopped stream
            self._last_imu_ns = now_ns
            self._imu_stopped = False
        self._last_imu_us = sample.time_usec
        t = sample.time_usec * 1e-6
        est = self.estimator
        # without transfer alignment the SINS restarts from the autopilot every realign_s while
        # idle; with it, only when the autopilot's solution is refused REFERENCE_REALIGN times
        due = (self._reference_refused >= REFERENCE_REALIGN if self.settings.transfer_alignment
               else self.phases.phase is _IDLE and t - self._last_align_t >= self.settings.realign_s)
        # align only on a stream at its rate: a pre-request trickle (2 Hz) would be all gaps
        if (est is None or due) and self._trusted() and self._imu_at_rate():
            out += self._align(t)
            est = self.estimator
        if est is not None:
            self._update_baro_aid(t)
            self._omega_ib_b = sample.omega_ib_b
            reason = est.on_imu(t, *sample.omega_ib_b, *sample.f_ib_b)
            if reason is not _ACCEPTED:
                self._count(f"imu_{reason.value}")
            while self._future and self._future[0][0] * 1e-6 <= t + est.config.max_fix_age:
                out += self._fuse_detection(*self._future.popleft(), now_ns)
            if self.settings.transfer_alignment:
                self._fuse_reference(t)
            integrated = reason is _ACCEPTED or reason is _IMU_GAP  # the SINS is at t
            if integrated and t >= self._next_output_t and self.estimator is not None:
                out += self._output_instant(now_ns)
                rate = self.settings.output_rate_hz
                # 1e-6: t * rate just below a whole number (6.4 * 30) must not give t itself
                self._next_output_t = (math.floor(t * rate + 1e-6) + 1) / rate
        self._imu_used += 1
        return out

    def _on_scaled_pressure(self, msg, now_ns):
        self._baro_sample(msg.press_abs, msg.time_boot_ms * 1e-3)
        return []

    def _baro_sample(self, pressure_hpa, t):
        """A static pressure (hPa) at autopilot time t (s): checked, then the aiding height."""
        if not math.isfinite(pressure_hpa):
            self._count("baro_non_finite")
            return
        if not BARO_RANGE_HPA[0] <= pressure_hpa <= BARO_RANGE_HPA[1]:
            self._count("baro_out_of_range")
            return
        self._count("baro_samples")
        self._baro = (t, mavlink_io.pressure_altitude_m(pressure_hpa))
        est = self.estimator
        if est is not None and self.settings.baro_aiding:
            if self._baro_offset_m is None:
                self._baro_offset_m = est.sins.h - self._baro[1]
            self._update_baro_aid(est.sins.t)

    def _rereference_baro(self):
        """After an accepted fix that measures height: refer the pressure altitude to the
        corrected SINS height, so that when the fixes end the barometer carries the camera's
        height on (not the alignment's, which may be metres off)."""
        if (not self.settings.baro_aiding or self._baro is None
                or self.settings.filter.fix_form is not FixForm.XYZ_ATT):
            return
        est = self.estimator
        self._baro_offset_m = est.sins.h - self._baro[1]
        # the loop's height is then as good as the height it was referred to: the filter's after
        # this fix, and the fix's calibration part, which P does not have (a fix 500 m out is
        # metres off in height; a fixed 2 m sigma sent 6 m errors with d2 58-69 once the fixes
        # ended: randomised world 101)
        bias_var = 0.0 if self._fix_bias is None else float(self._fix_bias[2, 2])
        est.aided_h_sd = math.sqrt(est.config.aided_h_sd**2 + float(est.P[2, 2]) + bias_var)
        self._update_baro_aid(est.sins.t)

    def _update_baro_aid(self, t):
        """Set (or clear) the SINS's aiding height for IMU time t: the referred pressure
        altitude, unless it is stale or the camera holds the height (before, or within
        BARO_FIX_HOLD_S of, an accepted xyz_att fix; see the module docstring)."""
        referred = self._baro is not None and self._baro_offset_m is not None
        stale = referred and t - self._baro[0] > BARO_STALE_S
        held = self._camera_height and (self._last_fix_t is None or t - self._last_fix_t <= BARO_FIX_HOLD_S)
        aid = referred and not stale and not held
        if stale and not self._baro_stale:
            self._count("baro_stale")
            log.warning("barometric aiding stopped: no SCALED_PRESSURE for %.1f s", BARO_STALE_S)
        self._baro_stale = stale
        self.estimator.sins.h_aid = self._baro[1] + self._baro_offset_m if aid else None
        self._baro_aiding = aid

    # -- helpers -------------------------------------------------------------------------------

    def _fuse_reference(self, t):
        """Transfer alignment (companion.reference): the autopilot's latest solution into the
        filter REFERENCE_LAG_S after its time (a camera frame captured before it and arriving
        after it would be older than a fused fix: stale), every REFERENCE_INTERVAL_S, while it is
        trusted and no camera fix has been offered to the filter for REFERENCE_AFTER_CAMERA_S. The attitude rows
        count only when ATTITUDE_QUATERNION is of the position's instant (within 20 ms: at 9 deg/s
        a 0.1 s older attitude is 0.9 deg off)."""
        ap, est, recent = self.ap, self.estimator, self._recent_solutions
        if not recent or not self._trusted() or t - self._camera_offered_t < REFERENCE_AFTER_CAMERA_S:
            return
        due = None
        while recent and recent[0][0][0] * 1e-3 <= t - REFERENCE_LAG_S:
            due = recent.popleft()
        if due is None or due[0][0] * 1e-3 - self._reference_t < REFERENCE_INTERVAL_S:
            return
        (time_ms, lat, lon, alt_msl, vn, ve, vd), q_nb, q_time_ms = due
        self._reference_t = time_ms * 1e-3
        cov = self.settings.reference_noise.cov()
        if q_nb is None or abs(q_time_ms - time_ms) > 20:
            cov[6:, 6:] = np.eye(3)  # 1 rad: the attitude says nothing
            q_nb = q_nb or (1.0, 0.0, 0.0, 0.0)
        fix = reference.ReferenceFix(time_ms * 1e-3, lat, lon, alt_msl + (ap.undulation_m or 0.0),
                                     np.array([vn, ve, vd]), np.array(q_nb), cov)
        result = est.on_reference_fix(fix)
        self._count(f"reference_{result.reason.value}")
        self._reference_refused = 0 if result.accepted else self._reference_refused + 1

    def _imu_at_rate(self):
        return self.imu_rate_hz is not None and self.imu_rate_hz >= IMU_RATE_READY * self.settings.imu_rate_hz

    def _camera_alignment_possible(self):
        """The camera may start the SINS: the autopilot is there, its IMU at rate, and its own
        solution not trusted (trusted, it starts the SINS itself)."""
        return self.ap.system_id is not None and self._imu_at_rate() and not self._trusted()

    def _trusted(self):
        ap = self.ap
        ekf_ok = ap.ekf_flags is None or ap.ekf_flags & EKF_GOOD == EKF_GOOD
        return ap.gps_fix >= 3 and ekf_ok and ap.position is not None and ap.q_nb is not None

    def _align(self, t):
        """(Re)start the SINS from the autopilot's solution at IMU time t."""
        ap = self.ap
        _, lat, lon, alt_msl, vn, ve, vd = ap.position
        h = alt_msl + (ap.undulation_m or 0.0)
        nav = NavState(t, lat, lon, h, np.array([vn, ve, vd]), np.array(ap.q_nb))
        return self._start(nav, self.settings.filter, "autopilot_gnss", "autopilot GNSS")

    def _camera_alignment(self, time_usec, uv_px, sigma_px):
        """No SINS, the autopilot's solution not trusted: start from the camera. A fix without a
        prior must be unique after the physical checks; two of them CAMERA_ALIGN_DT_S apart give
        the velocity (their difference: sigma of each fix's position, times sqrt 2, over the
        interval) and the SINS starts at the latest IMU time from the later one, extrapolated
        over the camera latency, with the fixes' own sigmas as its initial covariance."""
        s = self.settings
        t = time_usec * 1e-6
        ps = self._solve(t, uv_px, sigma_px, s.camera, s.mount, s.landmark_map, prior=None)
        self._count(f"camera_alignment_{ps.reason.value}")
        if ps.reason is not Reason.ACCEPTED:
            return []
        prev = self._align_fix
        if prev is None or not prev.t < t <= prev.t + CAMERA_ALIGN_DT_S[1]:
            self._align_fix = ps  # the first of a pair (or a fresh start after a long silence)
            return []
        if t - prev.t < CAMERA_ALIGN_DT_S[0]:
            return []  # too close for a velocity: wait for a later one
        dt = t - prev.t
        v_w = (ps.r_bw_w - prev.r_bw_w) / dt
        sd_pos = math.sqrt(max(ps.cov[0, 0], ps.cov[1, 1], ps.cov[2, 2]))
        sd_vel = math.sqrt(max(np.diag(ps.cov[:3, :3]) + np.diag(prev.cov[:3, :3]))) / dt
        t_imu = self._last_imu_us * 1e-6
        td = np.array(s.touchdown_lla)
        lla = earth.lla_from_ned(ps.r_bw_w + v_w * (t_imu - t), td)
        C_nw = earth.C_en(lla[0], lla[1]).T @ earth.C_en(td[0], td[1])
        nav = NavState(t_imu, float(lla[0]), float(lla[1]), float(lla[2]), C_nw @ v_w,
                       frames.q_from_C(C_nw @ ps.C_wb))
        config = dataclasses.replace(
            s.filter, pos_sd=sd_pos + sd_vel * max(t_imu - t, 0.0),
            vel_sd=max(sd_vel, 0.5),
            level_sd=max(math.sqrt(max(ps.cov[3, 3], ps.cov[4, 4])), math.radians(0.5)),
            heading_sd=max(math.sqrt(ps.cov[5, 5]), math.radians(0.5)))
        return self._start(nav, config, "camera", "camera fixes")

    def _start(self, nav, filter_config, source, source_text):
        """(Re)start the SINS and the filter from nav (a NavState at IMU time nav.t)."""
        t, h = nav.t, nav.h
        first = self.estimator is None
        vertical = VerticalMode.AIDED if self.settings.baro_aiding else VerticalMode.FREE
        # an interval longer than 10 nominal samples is a gap, not integrated (the covariance grows
        # over it): a stream still at its pre-request trickle does not feed the SINS
        limits = ImuLimits(max_gap=10.0 / self.settings.imu_rate_hz)
        self.estimator = Estimator(nav, filter_config, vertical=vertical, limits=limits)
        self._align_source = source
        self._align_fix = None
        self._go_around_sent = False
        self._coasting = False
        self._takeover_said = False
        self._fix_bias = None
        self._reference_t = -math.inf
        self._reference_refused = 0
        self._camera_offered_t = -math.inf
        # the pressure altitude referred to the ellipsoidal height we start from; a sample older
        # than BARO_STALE_S is not used, and the first one after alignment sets it instead
        baro_fresh = self._baro is not None and t - self._baro[0] <= BARO_STALE_S
        self._baro_offset_m = h - self._baro[1] if baro_fresh and self.settings.baro_aiding else None
        self._baro_aiding = False
        self._last_align_t = t
        self._accepted = 0
        self._rejected_streak = 0
        self._last_fix_t = None
        self._future.clear()
        self._next_output_t = -math.inf
        self._count(f"aligned_{source}")
        self._event("aligned", source=source)
        if first:
            return self.statustext(f"companion: SINS aligned from {source_text}")
        return []

    def _reset(self, why):
        """The autopilot rebooted (its clock went back): a new clock, new streams, a new filter,
        and a new flight (the phases from idle: a landing done before the reboot is over)."""
        if self.phases.phase.value != "idle":
            self._event("phase", old=self.phases.phase.value, new="idle", why=why)
        self.phases = PhaseMachine()
        self.estimator = None
        # what the autopilot said of its solution and origin belongs to the old boot: its EKF
        # starts again (a new origin, perhaps): nothing is sent until it says them again
        ap = self.ap
        self.ap = _Autopilot(ap.system_id, ap.autopilot, ap.vehicle_type, ap.custom_mode, ap.armed,
                             undulation_m=ap.undulation_m, component_id=ap.component_id)
        self.timesync = TimeSync()  # its offset is that of the old boot
        self.imu_rate_hz, self._imu_window, self._imu_used = None, None, 0
        self._seen.clear()
        self._rerequest = True
        self._future.clear()
        self._recent_solutions.clear()  # the old boot's times
        self._baro = self._baro_offset_m = None
        self._baro_aiding = False
        self._last_align_t = -math.inf
        if self._sent_vision:
            self.reset_counter = (self.reset_counter + 1) % 256
        self._count("resets")
        self._event("reset", why=why, reset_counter=self.reset_counter)
        log.warning("filter reset: %s", why)
        return self.statustext(f"companion: filter reset: {why}")

    def _fix_outcome(self, t, reason, nis):
        """Count a frame's outcome (its capture time t s, the filter's NIS if it got that far)."""
        self._count(f"fix_{reason.value}")
        self._event("fix", t_s=t, reason=reason.value, nis=None if nis is None or math.isnan(nis) else nis)
        if reason is Reason.ACCEPTED:
            self._accepted += 1
            self._rejected_streak = 0
        elif reason in DISAGREEING:
            self._rejected_streak += 1
        return self._update_phase()

    def _update_phase(self):
        ap = self.ap
        state = None
        if ap.system_id is not None:
            state = AutopilotState(ap.autopilot, ap.vehicle_type, ap.custom_mode, ap.armed, ap.landed_state,
                                   ap.mission_command)
        recent = self._last_fix_t is not None and self._rejected_streak < self.settings.max_rejected_streak
        converged = self.estimator is not None and self._accepted >= self.settings.min_fixes
        transition = self.phases.update(state, landmarks_acquired=recent, converged=converged)
        if transition is None:
            return []
        log.info("phase %s -> %s: %s", transition.old, transition.new, transition.why)
        self._event("phase", old=transition.old.value, new=transition.new.value, why=transition.why)
        return self.statustext(f"companion: {transition.old} -> {transition.new}: {transition.why}")

    def _stream_requests(self):
        """SET_MESSAGE_INTERVAL for every stream that has not arrived yet (the IMU: at its rate)."""
        imu_interval = int(1e6 / self.settings.imu_rate_hz)
        imu = self.settings.imu_message
        out = []
        if imu == "auto":
            no_highres = self._ap_seconds >= 3 and "HIGHRES_IMU" not in self._seen
            imu = "RAW_IMU" if no_highres else "HIGHRES_IMU"
            if imu == "HIGHRES_IMU" and self._raw_requested:
                # HIGHRES_IMU came after all: stop the RAW_IMU stream asked for meanwhile (-1: off)
                self._raw_requested = False
                out.append(self.codec.set_message_interval(self.ap.system_id,
                                                           mavlink_io.mavlink.MAVLINK_MSG_ID_RAW_IMU, -1))
            elif imu == "RAW_IMU":
                self._raw_requested = True
        # the IMU until it comes at 80 % of the rate asked for (an autopilot may send a trickle
        # of it before the request, e.g. ArduPilot's SRx_RAW_SENS default); the others until they come
        imu_short = self.imu_rate_hz is None or self.imu_rate_hz < 0.8 * self.settings.imu_rate_hz
        every = self._rerequest  # after an autopilot reboot: its streams are back at their defaults
        self._rerequest = False
        # GPS_GLOBAL_ORIGIN once a second: it changes only when the EKF sets a new origin
        streams = [(name, 1_000_000 if name == "GPS_GLOBAL_ORIGIN" else 100_000) for name in STREAMS]
        for name, interval in [(imu, imu_interval)] + streams:
            if every or (name == imu and imu_short) or name not in self._seen:
                msg_id = getattr(mavlink_io.mavlink, f"MAVLINK_MSG_ID_{name}")
                out.append(self.codec.set_message_interval(self.ap.system_id, msg_id, interval))
        return out

    def _output_origin(self):
        """The output frame's origin (lat, lon rad, ellipsoidal h m; floats), None while unknown."""
        if self.settings.output_frame == "touchdown":
            return tuple(map(float, self.settings.touchdown_lla))
        if self.ap.origin is None:
            return None
        lat, lon, alt_msl = self.ap.origin
        return (float(lat), float(lon), float(alt_msl + (self.ap.undulation_m or 0.0)))

    def _output_point(self, lat, lon, h, origin):
        """The point (lat, lon rad, h m) as NED m about origin in the output frame: the touchdown
        frame's tangent plane, or the EKF origin's in the autopilot's own arithmetic (PX4's map
        projection, ArduPilot's Location: companion.local_frame), which is how it reads our numbers
        and where it puts its mission's landing point."""
        if self.settings.output_frame == "touchdown":
            return earth.ned_point(lat, lon, h, origin)
        frame = local_frame.frame_for_autopilot(self.ap.autopilot, self.settings.local_frame)
        return local_frame.ned_from_lla(frame, lat, lon, h, origin)

    def _C_wn(self, nav):
        """Local NED at the vehicle -> touchdown NED axes (a 1 km baseline turns them 0.009 deg)."""
        return self._C_we @ earth.C_en(nav.lat, nav.lon)

    def statustext(self, text):
        """A STATUSTEXT (INFO) for the autopilot and its ground station ([bytes])."""
        return self.codec.statustext(6, text)  # MAV_SEVERITY_INFO

    def _event(self, kind, **fields):
        t = None if self.estimator is None else self.estimator.sins.t
        self.events.append({"event": kind, "imu_t_s": t, **fields})

    def _count(self, key):
        self.counters[key] = self.counters.get(key, 0) + 1
