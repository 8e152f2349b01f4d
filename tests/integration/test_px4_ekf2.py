"""PX4's EKF2 in the loop: a SITL landing's VPEs through PX4-ECL (PX4 v1.12's EKF2), the
estimator that lands a PX4 aircraft, asserted on EKF2's own solution.

The fixed-wing landing (45 s, GNSS lost at 15 s) is flown with the daemon writing PX4's local
frame (output.local_frame: px4) and recorded (sitl.px4.record); the EKF2 consumer is built from
../shared/tools/px4-ekf2 into the user's cache (never into ../shared) and fed the recording the
way PX4 takes each message (sitl.px4, the tool's from_session.py), for the set-ups
docs/autopilot-setup.md documents. Every PX4 statement of that guide is one of these asserts.

Skipped, saying why, where ../shared's tool or sources, cmake or a C++ compiler is absent.
Wall time ~80 s on 2 cores (the landing ~65 s, each EKF2 run ~2-3 s).
"""

import pytest

from sitl import px4

WHY_NOT = px4.missing()
pytestmark = pytest.mark.skipif(WHY_NOT is not None, reason=f"PX4 EKF2 tool unavailable: {WHY_NOT}")

SWITCH_DELAY_175 = ("switch_ev_delay_175", "switch", ("--ev-delay-ms", "175"))  # PX4's default EKF2_EV_DELAY


@pytest.fixture(scope="module")
def px4_landing(tmp_path_factory):
    binary = px4.build()
    record_dir = tmp_path_factory.mktemp("px4-landing")
    report = px4.record(record_dir, vehicle="plane", gnss_lost_s=15.0)
    result = px4.analyse(record_dir, binary=binary, variants=[SWITCH_DELAY_175])
    px4.print_result(result)  # shown with -s, and in the failure report
    return report, result


def test_the_session_is_what_a_px4_receives(px4_landing):
    report, result = px4_landing
    assert report["vpe_usec_off"] == 0
    assert result["facts"]["sent_frame"] == "px4"
    v = result["vpe"]  # read in PX4's frame (the emulated ArduPilot's own count reads them in its own)
    assert v["wrong_positions"] == 0 and v["last_m"] < 0.3
    # the same numbers on the tangent plane (what we sent before) name a point 0.35 m off at
    # touchdown, 300 m north of the EKF origin, and more along the approach
    assert 0.3 < v["read_as_offset_last_m"] < 0.4 and v["read_as_offset_max_m"] > 0.6


def test_switched_to_ev_only_at_the_gnss_loss_ekf2_holds(px4_landing):
    """EKF2_AID_MASK 25 (GPS + EV pos + EV yaw) switched to 24 at the loss, baro height,
    EKF2_EV_DELAY 0: the set-up the guide recommends."""
    s = px4_landing[1]["modes"]["switch"]
    assert s["ev_pos_rejected"] == 0 and s["ev_pos_rejected_whole_run"] == 0
    assert s["resets_pos_ne_after_loss"] == 0  # the switch's own reset is at the loss; none from our data
    # measured 0.41-0.88 m at touchdown, 0.82-1.07 m RMS (the sent sigma 0.3 -> 1.1 m near
    # touchdown since the calibration-and-mount floor, 5ce21ae: EKF2 weighs us less)
    assert s["at_touchdown_m"] <= 1.2 and s["rms_m"] <= 1.5


def test_with_gps_left_in_the_mask_ekf2_drifts(px4_landing):
    """The guide's reason for the switch: with GPS in the mask this EKF2 fuses EV position only
    as increments once GNSS is gone, and drifts metres by touchdown, with no rejection to say so."""
    modes = px4_landing[1]["modes"]
    gps, switch = modes["gps"], modes["switch"]
    assert gps["ev_pos_rejected"] == 0
    assert gps["at_touchdown_m"] > 2.0 and gps["at_touchdown_m"] > 3 * switch["at_touchdown_m"]


def test_ev_only_from_the_start_settles_and_holds(px4_landing):
    """EV only (24) from the start, vision height: EKF2 starts in the air from the VPEs alone,
    without a velocity (PX4 ignores VISION_SPEED_ESTIMATE): metres off while it learns the
    velocity from the positions, then no EV sample rejected to touchdown."""
    s = px4_landing[1]["modes"]["ev"]
    assert s["ev_pos_rejected_settled"] == 0 and s["resets_pos_ne_after_loss"] <= 2
    assert s["at_touchdown_m"] <= 2.0  # measured 0.09-1.54 m
    assert s["rms_m"] > s["steady_rms_m"]  # the start-up transient the guide warns of


def test_px4s_default_ev_delay_shifts_ekf2_along_track_silently(px4_landing):
    """EKF2_EV_DELAY must be ~0 with our TIMESYNC-mapped usec: PX4's default 175 ms puts EKF2
    metres off along track (north, on this approach), with no EV sample rejected."""
    modes = px4_landing[1]["modes"]
    late, right = modes["switch_ev_delay_175"], modes["switch"]
    assert late["ev_pos_rejected"] == 0
    assert late["at_touchdown_m"] > 2.5 and late["at_touchdown_m"] > 3 * right["at_touchdown_m"]
    assert late["mean_n_e_d_m"][0] > 2.0  # along track
