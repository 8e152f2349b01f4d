"""The verdict at the top of every ``companion analyze`` report: "can I land on this IMU" for an
autopilot log, "did this flight's vision work" for a session.

A verdict is a list of :class:`Check` (name, result, value, why): result ``pass``, ``attention``
or ``fail``, the number behind it as text, and one sentence of why, with a suggested setting
where one applies. The report's verdict is the worst result. The checks on an IMU are the four
of docs/logs.md ("How to judge an IMU before trusting it to land": rate and gaps, the sensor at
rest, drift over the horizon that matters, modes and GNSS), then the measured noise and biases
against the ``imu:`` settings the filter will assume (companion.yaml, or ``--config``).
"""

import dataclasses
import math

from companion.logs import imu_stats

PASS, ATTENTION, FAIL = "pass", "attention", "fail"
_ORDER = {PASS: 0, ATTENTION: 1, FAIL: 2}
RATE_FAIL_HZ = 50.0  # below this the SINS cannot follow a landing's motion at all
GAP_ATTENTION_S = 0.1  # a longer gap in the IMU costs what a camera dropout that long costs
DRIFT_2S_PASS_M = 0.5  # horizontal free-inertial drift after 2 s; a landing's tolerance is ~1 m
DRIFT_2S_FAIL_M = 2.0
REST_NORM_PASS = 0.05  # | |f| - g | at rest, m/s^2: normal gravity spans 9.78-9.83 with latitude
REST_NORM_FAIL = 0.2
MIN_BIAS_WINDOWS = 3  # a bias against the autopilot's attitude from fewer windows fails no verdict
EARTH_RATE_DPH = 15.04  # a gyro bias below this is not told from the earth's rate at rest
# the imu: settings and their defaults (companion/config.py)
IMU_KEYS = {"gyro_noise_dph_rthz": 10.0, "gyro_bias_dph": 10.0, "accel_noise_mps2_rthz": 7e-4,
            "accel_bias_mps2": 0.05}


@dataclasses.dataclass(frozen=True, slots=True)
class Check:
    """One line of a verdict: name, result (pass / attention / fail), value (the number, text),
    why (a sentence: what it means, what to do)."""

    name: str
    result: str
    value: str
    why: str


def overall(checks):
    """The worst result of checks (``pass`` for none)."""
    return max((c.result for c in checks), key=_ORDER.__getitem__, default=PASS)


def as_json(checks):
    return {"verdict": overall(checks), "checks": [dataclasses.asdict(c) for c in checks]}


def markdown(checks, question):
    """The verdict block: a heading with the overall result, then a table of the checks."""
    mark = {PASS: "pass", ATTENTION: "**attention**", FAIL: "**FAIL**"}
    out = [f"## Verdict: {mark[overall(checks)]}", "", question, "",
           "| check | result | value | why |", "|---|---|---|---|"]
    out += [f"| {c.name} | {mark[c.result]} | {c.value} | {c.why} |" for c in checks]
    return out + [""]


def imu_settings(path=None):
    """The ``imu:`` section the filter will assume: dict of IMU_KEYS (defaults filled in) from
    the service config at path (default: the shipped companion.yaml), with ``file``."""
    from companion import config

    path = config.DEFAULT_SERVICE if path is None else path
    section = config.read_yaml(path).get("imu") or {}
    out = {k: config.number(section.get(k, d), path, f"imu.{k}") for k, d in IMU_KEYS.items()}
    out["file"] = str(path)
    return out


def imu_settings_of(noise, file):
    """The same dict from an :class:`companion.eskf.ImuNoise` (a recorded session's config)."""
    return {"gyro_noise_dph_rthz": noise.gyro_noise_psd / imu_stats.DEG_H,
            "gyro_bias_dph": noise.gyro_bias_sd / imu_stats.DEG_H,
            "accel_noise_mps2_rthz": noise.accel_noise_psd, "accel_bias_mps2": noise.accel_bias_sd,
            "file": file}


def _nice_up(x):
    """x rounded up to 1, 2 or 5 times a power of ten (a setting to suggest)."""
    if not math.isfinite(x) or x <= 0:
        return x
    p = 10.0 ** math.floor(math.log10(x))
    return next(m * p for m in (1, 2, 5, 10) if m * p >= x * (1 - 1e-12))


def _against(name, measured, configured, key, unit, how, digits=0):
    """A measured bias or noise against its imu: setting: pass when inside it, attention up to
    twice, fail beyond (the filter would be over-confident in its prediction and gate the fixes
    or track the bias slowly); suggests a setting 1.5 x the measured one."""
    ratio = measured / configured if configured > 0 else math.inf
    result = PASS if ratio <= 1.0 else ATTENTION if ratio <= 2.0 else FAIL
    value = f"{measured:.{digits}f} {unit} ({how}) vs `imu.{key}: {configured:g}`"
    if result == PASS:
        why = "inside the filter's assumption"
    else:
        why = (f"{ratio:.1f} x what the filter assumes: it would trust its prediction too much; "
               f"suggest `{key}: {_nice_up(1.5 * measured):g}`")
    return Check(name, result, value, why)


def imu_checks(log, timing, run, why_not, st, settings, max_gap):
    """The checks of an autopilot log's IMU (st: the dict of imu statistics analyze computed)."""
    checks = []
    rate = timing.rate_hz
    requested = 200.0
    if rate < RATE_FAIL_HZ or timing.median_s > max_gap:
        checks.append(Check("IMU rate", FAIL, f"{rate:.1f} Hz", "a telemetry-rate stream: it cannot "
                            f"be integrated (the service asks for {requested:g} Hz); nothing below "
                            "about the sensor can be judged from it"))
        return checks + _reference_checks(log)
    checks.append(Check("IMU rate", PASS if rate >= 0.9 * requested else ATTENTION, f"{rate:.1f} Hz",
                        f"the service asks for {requested:g} Hz (mavlink.imu_rate_hz)"
                        + ("" if rate >= 0.9 * requested else "; a slower IMU coarsens the SINS's steps")))
    longest = timing.gaps[0][1] if timing.gaps else 0.0
    result = FAIL if longest > max_gap else ATTENTION if longest > GAP_ATTENTION_S else PASS
    checks.append(Check("IMU gaps", result, f"{len(timing.gaps)} gaps, longest {longest * 1e3:.0f} ms"
                        + (f" at t = {timing.gaps[0][0]:.1f} s" if timing.gaps else ""),
                        "a gap costs what a camera dropout that long costs, without the IMU"
                        if result != PASS else "no gap longer than 0.1 s"))
    rest = st.get("rest")
    if rest is not None:
        d = abs(rest["accel_norm_minus_g"])
        result = PASS if d <= REST_NORM_PASS else ATTENTION if d <= REST_NORM_FAIL else FAIL
        checks.append(Check("sensor at rest", result, f"norm of f {rest['accel_norm']:.3f} m/s^2 "
                            f"over {st['still'][1] - st['still'][0]:.0f} s still",
                            "normal gravity is 9.78-9.83 m/s^2 with latitude" + (
                                "" if result == PASS else ": a scale or bias error of the accelerometer")))
    else:
        checks.append(Check("sensor at rest", ATTENTION, "no stationary segment of 10 s",
                            "the noise density and the biases at rest cannot be measured (a log "
                            "starting on the ground before arming has one)"))
    vib = st.get("vibration_max")
    if vib is not None:
        result = PASS if vib < imu_stats.VIBRATION_ATTENTION else ATTENTION \
            if vib < imu_stats.VIBRATION_FAIL else FAIL
        checks.append(Check("vibration", result, f"{vib:.1f} m/s^2 ({st['vibration_source']})",
                            "ArduPilot's guidance: below 30 m/s^2 fine, above 60 always a problem; "
                            "vibration rectifies into accelerometer bias"))
    clip = st.get("clipping")
    if clip is not None:
        checks.append(Check("clipping", PASS if clip == 0 else ATTENTION if clip < 100 else FAIL,
                            f"{clip} samples ({st['clipping_source']})",
                            "a clipped accelerometer loses the velocity of the peaks it cut"
                            if clip else "none"))
    checks += sensor_checks(st, settings)
    if run is not None:
        from companion import ins

        rows = {round(r[0], 3): r for r in ins.drift_table(run.drift)}
        row = rows.get(2.0) or ins.drift_table(run.drift)[0]
        h = row[1]
        result = PASS if h <= DRIFT_2S_PASS_M else ATTENTION if h <= DRIFT_2S_FAIL_M else FAIL
        checks.append(Check("free-inertial drift", result, f"{h:.2f} m horizontal after {row[0]:.0f} s "
                            f"from t = {run.init.t:.1f} s",
                            "how far a camera dropout of 2 s takes the solution; compare with the "
                            "landing's tolerance"))
    else:
        checks.append(Check("free-inertial drift", ATTENTION, "not computed", str(why_not)))
    return checks + _reference_checks(log)


def sensor_checks(st, settings):
    """The measured biases and noise densities (st: imu_stats.characterise) against the imu:
    settings."""
    checks = []
    bias = st.get("gyro_bias_dph")
    if bias is not None:
        c = _against("gyro bias", bias[0], settings["gyro_bias_dph"], "gyro_bias_dph", "deg/h", bias[1])
        if bias[0] <= EARTH_RATE_DPH and c.result == PASS:
            c = dataclasses.replace(c, why="inside the filter's assumption (at rest, not told from the "
                                           "earth's rate, up to 15 deg/h)")
        windows = st.get("bias_windows")
        if c.result == FAIL and windows is not None and windows < MIN_BIAS_WINDOWS:
            c = dataclasses.replace(c, result=ATTENTION, why=f"from {windows} window(s) only: " + c.why)
        checks.append(c)
    abias = st.get("accel_bias_mps2")
    if abias is not None:
        checks.append(_against("accel bias", abias[0], settings["accel_bias_mps2"], "accel_bias_mps2",
                               "m/s^2", abias[1].replace("|", ""), 3))
    if st.get("gyro_allan") is not None:
        nd = float(max(st["gyro_allan"].noise_density)) / imu_stats.DEG_H
        checks.append(_against("gyro noise density", nd, settings["gyro_noise_dph_rthz"],
                               "gyro_noise_dph_rthz", "deg/h/rtHz", "Allan, at rest; more in flight", 1))
        nd = float(max(st["accel_allan"].noise_density))
        checks.append(_against("accel noise density", nd, settings["accel_noise_mps2_rthz"],
                               "accel_noise_mps2_rthz", "m/s^2/rtHz", "Allan, at rest; more in flight", 5))
    return checks


def _reference_checks(log):
    out = []
    glitches = [(t, text) for t, _, text in log.messages if "gps glitch" in text.lower()
                and "cleared" not in text.lower()]
    if glitches:
        out.append(Check("GNSS", ATTENTION, f"{len(glitches)} \"GPS Glitch\" messages, the first at "
                         f"t = {glitches[0][0]:.1f} s", "the autopilot's own solution jumped there: a drift "
                         "measured across one is against a wrong reference"))
    if log.info.get("sitl"):
        out.append(Check("real sensor", ATTENTION, f"SITL ({log.info.get('hardware')})",
                         "a simulated IMU: says nothing about the aircraft's sensor"))
    if log.format == "ansfl":
        out.append(Check("reference", PASS, "RTK ground truth", "the drift is against RTK truth, "
                         "not an autopilot's estimate"))
    elif log.gps is not None and len(log.gps.t) and float(max(log.gps.values[:, 0])) < 3:
        out.append(Check("reference", ATTENTION, "no 3D GNSS fix in the log", "the autopilot's "
                         "solution drifts too: the drift is measured against a drifting reference"))
    return out


def vision_checks(vision):
    """The autopilot's use of our vision (an :mod:`companion.logs.autopilot_vision` summary)."""
    if not vision or not vision.get("received"):
        return []
    checks = []
    rate = vision.get("rate_hz")
    checks.append(Check("vision received by the autopilot", PASS if rate and rate >= 5 else ATTENTION,
                        f"{vision['received']} ({vision['source']}), {rate:.1f} Hz" if rate else
                        f"{vision['received']} ({vision['source']})",
                        "the autopilot logged our messages"))
    tr = vision.get("test_ratio")
    if tr is not None:
        frac = tr["above_1"]
        result = PASS if frac <= 0.05 else ATTENTION if frac <= 0.3 else FAIL
        checks.append(Check("autopilot's innovation test", result, f"{100 * frac:.0f} % above 1 "
                            f"(median {tr['median']:.2f}, {tr['source']})",
                            "a test ratio above 1 is a rejected vision sample"))
    fused = vision.get("fused_fraction")
    if fused is not None:
        checks.append(Check("autopilot fused vision", PASS if fused >= 0.8 else ATTENTION if fused > 0
                            else FAIL, f"{100 * fused:.0f} % of the time vision was received",
                            vision.get("fused_source", "")))
    return checks


def session_checks(s):
    """The checks of a session report from its summary dict (session_analysis.analyze_session)."""
    checks = []
    imu = s["imu"]
    if "rate_hz" in imu:
        # the gaps that mattered: from the SINS's first alignment on (a stream's start does not)
        since = s.get("aligned_at_s")
        gaps = [g for g in imu["gaps"] if since is not None and g[0] >= since]
        longest = max((g[1] for g in gaps), default=0.0)
        early = len(imu["gaps"]) - len(gaps)
        checks.append(Check("IMU rate and gaps", PASS if imu["rate_hz"] >= 150 and longest <= GAP_ATTENTION_S
                            else ATTENTION, f"{imu['rate_hz']:.1f} Hz, {len(gaps)} gaps after the alignment, "
                            f"longest {longest * 1e3:.0f} ms" + (f" ({early} before it)" if early else ""),
                            "the SINS coasts over a gap"))
    else:
        checks.append(Check("IMU rate and gaps", FAIL, f"{imu['samples']} {imu['message']}",
                            "no IMU stream in the tlog"))
    ts = s["timesync"]
    if "converged_at_s" in ts:
        checks.append(Check("TIMESYNC", PASS if ts["rtt_max_ms"] < 50 else ATTENTION,
                            f"converged at {ts['converged_at_s']:.1f} s, round trip max "
                            f"{ts['rtt_max_ms']:.1f} ms", "the outputs' usec are on the autopilot's clock"))
    else:
        checks.append(Check("TIMESYNC", ATTENTION, "never converged", "the outputs are stamped with "
                            "their arrival time: late by the link's delay"))
    nis = s["nis"]
    fixes = s["fixes"]
    total = sum(fixes.values())
    if total:
        acc = fixes.get("accepted", 0)
        checks.append(Check("fixes accepted", PASS if acc >= 0.8 * total else ATTENTION if acc else FAIL,
                            f"{acc} of {total}", ", ".join(f"{k} {v}" for k, v in sorted(fixes.items())
                                                            if k != "accepted") or "none rejected"))
    else:
        checks.append(Check("fixes accepted", FAIL, "no fixes", "the camera gave nothing the filter used"))
    if "mean_accepted" in nis:
        lo, hi = nis["mean_band_95"]
        m = nis["mean_accepted"]
        checks.append(Check("NIS", PASS if lo <= m <= hi else ATTENTION,
                            f"mean {m:.2f} of {nis['accepted']} (95 % band {lo:.2f}-{hi:.2f})",
                            "inside: the fixes are as good as their covariance says" if lo <= m <= hi
                            else "below: R too large (fixes better than said); above: worse, or the "
                                 "filter over-confident"))
    vpe = s["vpe"]
    if s["vs_truth"] is None:
        checks.append(Check("wrong positions", ATTENTION, "n/a", "no truth.csv: cannot be computed"))
    else:
        n = len(s["wrong_positions"])
        checks.append(Check("wrong positions", PASS if n == 0 else FAIL,
                            f"{n} of {s['vs_truth']['compared']}",
                            "d^2 above chi2_3(1 - 1e-9) under the covariance we sent"))
    if vpe["count"]:
        checks.append(Check("output stamps", PASS if vpe["stamp_off"] == 0 else ATTENTION,
                            f"{vpe['stamp_off']} of {vpe['count']} more than 20 ms off",
                            "usec against the state's own time"))
    else:
        checks.append(Check("output", FAIL, "nothing sent", "no VISION_POSITION_ESTIMATE in the tlog"))
    if not s["events_identical"]:
        checks.append(Check("replay", ATTENTION, "events differ", "the code changed since the "
                            "recording: the figures are today's code on the recorded inputs"))
    return checks
