"""MAVLink 2 signing end to end: `companion run` with a key file against a scripted autopilot that
signs with pymavlink's own signing. Unsigned messages injected from the autopilot's system are
dropped and counted; everything the daemon sends verifies under the key; vision still flows."""

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from companion import config
from companion.mavlink_io import signing_timestamp_from_unix
from sitl.landing import free_port
from tests.scripted import (LoopbackAutopilot, approach_events, autopilot_packer, is_wrong, loopback_config,
                            truth_ned)

FLIGHT_S = 12.0
PASSPHRASE = "companion-test-key"


def sign(mav, key, link_id):
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = signing_timestamp_from_unix(time.time())


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("signed")
    key_file = tmp / "signing.key"
    key_file.write_text(PASSPHRASE + "\n")
    key_file.chmod(0o600)
    mav_port, det_port = free_port(), free_port()
    cfg = loopback_config(tmp, f"udpin:127.0.0.1:{mav_port}", det_port,
                          "output: {rate_hz: 30, frame: ekf_origin}\n"
                          "service: {state_dir: state, log_interval_s: 1.0, status_socket: status.sock}")
    cfg.write_text(cfg.read_text().replace('mavlink: {connection:',
                                           'mavlink: {signing_key: signing.key, connection:'))
    service = config.load_service(cfg)
    key = service.settings.signing_key
    proc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg)],
                            stderr=subprocess.PIPE, text=True)
    link = LoopbackAutopilot(mav_port, det_port)
    sign(link.ap, key, link_id=1)
    link.ground.signing.secret_key = key  # our received messages are verified under the key
    unsigned = autopilot_packer()  # the autopilot's system id, no key: an intruder or a misconfig
    time.sleep(1.0)

    def inject_unsigned():
        for _ in range(5):
            link.sock.sendto(unsigned.heartbeat_encode(1, 3, 0, 0, 4).pack(unsigned), link.mav)

    events = approach_events(np.random.default_rng(5), service.settings.camera, service.settings.mount,
                             service.settings.landmark_map, duration_s=FLIGHT_S)
    link.fly(events, hooks=[(6.0, inject_unsigned)])
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=20)
    link.close()
    counters = json.loads([line for line in stderr.splitlines() if "counters: " in line][-1]
                          .split("counters: ", 1)[1])
    return {"received": link.received, "start": link.start_ns, "rc": proc.returncode, "stderr": stderr,
            "counters": counters}


def test_the_signed_link_carries_vision_and_every_message_verifies(flight):
    assert flight["rc"] == 0, flight["stderr"][-2000:]
    ours = [m for _, m in flight["received"] if m.get_srcComponent() == 197]
    assert ours and all(m.get_signed() for m in ours), "an unsigned or unverified message of ours"
    vpe = [m for m in ours if m.get_type() == "VISION_POSITION_ESTIMATE"]
    assert len(vpe) > 100, flight["stderr"][-2000:]
    for m in vpe:
        t_state = (m.usec * 1000 - flight["start"]) * 1e-9
        assert not is_wrong(m, truth_ned(t_state)[0])


def test_unsigned_messages_from_the_autopilot_system_are_dropped_and_counted(flight):
    c = flight["counters"]
    assert c["unsigned_dropped"] == 5, c
    assert c.get("bad_signature_dropped", 0) == 0 and c.get("replay_dropped", 0) == 0, c
