"""Fault-injection rows on real `companion run` processes (docs/reliability.md): the daemon killed
with SIGKILL mid-approach and restarted by the test (as systemd's Restart= does on a board), and
the config changed while running (SIGHUP refused). The scripted autopilot and camera are paced
in real time over loopback UDP (tests/scripted.LoopbackAutopilot)."""

import signal
import time

import numpy as np
import pytest

from companion import config
from sitl.landing import free_port
from tests.scripted import (
    LoopbackAutopilot,
    approach_events,
    fly_while,
    is_wrong,
    logged_counters,
    loopback_config,
    start_daemon,
    statustexts,
    truth_ned,
    wait_bound,
)

FLIGHT_S = 30.0  # the most the approach may take; the restart scenario ends as soon as it is done
SENT_BEFORE_KILL = 30  # VPE a daemon must have sent (1 s of output: it is fusing) before it is killed
COAST_AFTER_S = 3.0  # the last daemon is watched this long for anything it should not send
SERVICE = "service: {state_dir: state, log_interval_s: 1.0, status_socket: status.sock}"


def vpe_of(received, start_ns):
    """[(arrival s, state time s, message)] of the VPE received, on the flight's timeline."""
    out = []
    for t_ns, m in received:
        if m.get_type() == "VISION_POSITION_ESTIMATE":
            # usec is on the daemon's monotonic clock, which is ours: the state's time
            out.append(((t_ns - start_ns) * 1e-9, (m.usec * 1000 - start_ns) * 1e-9, m))
    return out


@pytest.fixture(scope="module")
def restarts(tmp_path_factory):
    """Daemon 1 fuses and sends, is killed and restarted at once (same config, ports and state
    folder: what systemd's Restart=on-failure does); daemon 2 re-initialises from the autopilot's
    GNSS solution and sends; the GNSS is lost (as in a GNSS-denied landing), daemon 2 is killed
    and restarted; daemon 3 has no GNSS to align on (only the camera: it may start from two
    unique fixes). The steps wait for what the daemons do, not
    for fixed times, so a loaded machine makes the test slower, not wrong."""
    tmp = tmp_path_factory.mktemp("restart")
    mav_port, det_port = free_port(), free_port()
    cfg = loopback_config(tmp, f"udpin:127.0.0.1:{mav_port}", det_port,
                          "output: {rate_hz: 30, frame: ekf_origin}\n" + SERVICE)
    settings = config.load_service(cfg).settings
    logs = [tmp / f"daemon-{k}.log" for k in range(3)]
    procs = [start_daemon(cfg, logs[0])]
    link = LoopbackAutopilot(mav_port, det_port)
    events = approach_events(np.random.default_rng(17), settings.camera, settings.mount,
                             settings.landmark_map, duration_s=FLIGHT_S, gnss_lost_s=FLIGHT_S)
    times = {}

    def now_s():
        return (time.monotonic_ns() - link.start_ns) * 1e-9

    counted = {"read": 0}

    def sent_with(counter):
        for _, m in link.received[counted["read"]:]:
            if m.get_type() == "VISION_POSITION_ESTIMATE":
                counted[m.reset_counter] = counted.get(m.reset_counter, 0) + 1
        counted["read"] = len(link.received)
        return counted.get(counter, 0)

    def kill_and_restart(k):
        procs[-1].send_signal(signal.SIGKILL)
        procs[-1].wait(5)
        times[f"kill_{k}"] = now_s()
        procs.append(start_daemon(cfg, logs[k]))

    def send(kind, payload):
        if kind == "mavlink" and payload.get_type() == "GPS_RAW_INT" and "gnss_lost" in times:
            payload.fix_type = 0  # no fix: the autopilot's solution is no longer trusted
        link.send(kind, payload)

    def step(t):
        if "kill_1" not in times and sent_with(0) >= SENT_BEFORE_KILL:
            kill_and_restart(1)
        elif "kill_1" in times and "gnss_lost" not in times and sent_with(1) >= SENT_BEFORE_KILL:
            times["gnss_lost"] = now_s()
        elif "gnss_lost" in times and "kill_2" not in times and now_s() > times["gnss_lost"] + 1.0:
            kill_and_restart(2)
        return "kill_2" not in times or now_s() < times["kill_2"] + COAST_AFTER_S

    wait_bound(mav_port)  # the first daemon's start-up
    wall = time.monotonic()
    fly_while(link, events, step, send)
    alive = procs[-1].poll() is None
    procs[-1].send_signal(signal.SIGTERM)
    procs[-1].wait(20)
    link.close()
    return {"received": link.received, "start": link.start_ns, "times": times, "alive": alive,
            "rcs": [p.returncode for p in procs], "logs": [p.read_text() for p in logs],
            "state": tmp / "state", "wall_s": time.monotonic() - wall}


def test_a_killed_daemon_restarts_cleanly_and_bumps_the_persisted_reset_counter(restarts):
    logs = restarts["logs"]
    assert restarts["rcs"][:2] == [-signal.SIGKILL, -signal.SIGKILL]
    assert restarts["alive"] and restarts["rcs"][2] == 0, logs[2][-2000:]
    assert not any("Traceback" in log for log in logs), [log[-2000:] for log in logs]
    # each start read the persisted counter and bumped it: 0, 1, 2 (a stale status socket left
    # by the killed process is replaced, not fatal)
    for k, log in enumerate(logs):
        assert f"reset_counter {k}" in log, log[:2000]
    assert (restarts["state"] / "reset_counter").read_text().strip() == "2"
    assert "no status socket" not in logs[1] + logs[2]


def test_after_a_restart_nothing_stale_is_sent(restarts):
    assert set(restarts["times"]) == {"kill_1", "gnss_lost", "kill_2"}, restarts["times"]
    vpe = vpe_of(restarts["received"], restarts["start"])
    kill_1 = restarts["times"]["kill_1"]
    by_counter = {}
    for arrival, t_state, m in vpe:
        by_counter.setdefault(m.reset_counter, []).append((arrival, t_state))
    # the counter says which daemon sent: 0 the first, 1 the second, 2 the third — which had no
    # GNSS solution to start from: if it sent, it started from the camera's own fixes, after its
    # kill, and never a state from before it
    assert {0, 1} <= set(by_counter) <= {0, 1, 2}, sorted(by_counter)
    assert max(t for _, t in by_counter[0]) < kill_1
    if 2 in by_counter:
        assert min(t for _, t in by_counter[2]) > restarts["times"]["kill_2"]
    # the second re-initialised from the autopilot: every state it sends is one of its own (none
    # from before the kill), with the counter bumped so the autopilot's EKF re-anchors on it
    assert min(t for _, t in by_counter[1]) > kill_1
    assert min(a for a, _ in by_counter[1]) > kill_1 + 1.0  # start-up, alignment and 5 fixes first
    # fresh: each state arrives within 0.3 s of its time (10 output periods: loopback takes
    # < 1 ms, the rest is scheduling on a loaded 2-core machine; a stale state is seconds old)
    assert all(a - t < 0.3 for a, t, _ in vpe), max(a - t for a, t, _ in vpe)
    wrong = [(a, t) for a, t, m in vpe if is_wrong(m, truth_ned(t)[0])]
    assert not wrong, wrong[:5]
    texts = statustexts(restarts["received"])
    after_1 = [text for t_ns, text in texts if (t_ns - restarts["start"]) * 1e-9 > kill_1]
    assert "companion: vision output started" in after_1, after_1
    assert any(text.startswith("companion: SINS aligned") for text in after_1), after_1


@pytest.fixture(scope="module")
def sighup(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sighup")
    mav_port, det_port = free_port(), free_port()
    cfg = loopback_config(tmp, f"udpin:127.0.0.1:{mav_port}", det_port,
                          "output: {rate_hz: 30, frame: ekf_origin}\n" + SERVICE)
    settings = config.load_service(cfg).settings
    proc = start_daemon(cfg, tmp / "daemon.log")
    link = LoopbackAutopilot(mav_port, det_port)
    hup = {"read": 0, "vpe": 0}

    def step(t):
        hup["vpe"] += sum(m.get_type() == "VISION_POSITION_ESTIMATE" for _, m in link.received[hup["read"]:])
        hup["read"] = len(link.received)
        if "t" not in hup and hup["vpe"] >= 30:
            # fusing and sending: the operator edits the config (a 10 Hz output) and sends SIGHUP
            cfg.write_text(cfg.read_text().replace("rate_hz: 30", "rate_hz: 10"))
            hup["t"] = (time.monotonic_ns() - link.start_ns) * 1e-9
            proc.send_signal(signal.SIGHUP)
        return "t" not in hup or t < hup["t"] + 5.0

    wait_bound(mav_port)
    wall = time.monotonic()
    # the GNSS is kept: alignment must not depend on how fast a loaded machine starts the daemon
    events = approach_events(np.random.default_rng(19), settings.camera, settings.mount,
                             settings.landmark_map, duration_s=25.0, gnss_lost_s=25.0)
    fly_while(link, events, step)
    alive = proc.poll() is None
    proc.send_signal(signal.SIGTERM)
    proc.wait(20)
    link.close()
    return {"received": link.received, "start": link.start_ns, "t_hup": hup["t"], "alive": alive,
            "rc": proc.returncode, "log": (tmp / "daemon.log").read_text(), "wall_s": time.monotonic() - wall}


def test_sighup_is_refused_said_and_counted_and_the_config_is_kept(sighup):
    log = sighup["log"]
    assert sighup["alive"] and sighup["rc"] == 0 and "Traceback" not in log, log[-2000:]
    assert logged_counters(log).get("sighup_refused") == 1
    assert "the config is not reloaded while running" in log
    texts = [(t_ns - sighup["start"]) * 1e-9 for t_ns, text in statustexts(sighup["received"])
             if text == "companion: config reload refused; restart to apply"]
    # said at once (the signal is handled on the loop's next turn; 2 s for a loaded machine)
    assert len(texts) == 1 and sighup["t_hup"] <= texts[0] < sighup["t_hup"] + 2.0, texts
    vpe = vpe_of(sighup["received"], sighup["start"])
    after = np.array([a for a, _, _ in vpe if a > sighup["t_hup"] + 2.0])
    # the output goes on at the rate it started with (30 Hz +- 10 %), not the edited 10 Hz
    rate = (after.size - 1) / (after[-1] - after[0])
    assert after[-1] - after[0] > 2.5 and 27.0 <= rate <= 33.0, rate
    assert not [a for a, t, m in vpe if is_wrong(m, truth_ned(t)[0])]


def test_an_unwritable_state_dir_is_logged_and_counted_and_the_daemon_starts(tmp_path, caplog):
    # Given service.state_dir under a regular file (issue 14 item 4: the reset counter's error
    # path ran before the daemon's counters existed: AttributeError, exit 1, a restart loop)
    from companion.daemon import Daemon

    (tmp_path / "afile").write_text("")
    cfg = loopback_config(tmp_path, "udpin:127.0.0.1:14550", 14551,
                          "service: {state_dir: afile/state, status_socket: status.sock}")
    daemon = Daemon(config.load_service(cfg))
    # Then it starts at reset_counter 0 (not kept across a restart), the error counted and logged
    assert daemon.session.reset_counter == 0 and daemon.counters["state_write_errors"] == 1
    assert "cannot persist reset_counter" in caplog.text


def test_the_state_files_are_ours_alone(tmp_path):
    from companion.daemon import Daemon

    cfg = loopback_config(tmp_path, "udpin:127.0.0.1:14550", 14551,
                          "service: {state_dir: state, status_socket: status.sock}")
    Daemon(config.load_service(cfg))
    assert (tmp_path / "state").stat().st_mode & 0o777 == 0o700
    assert (tmp_path / "state" / "reset_counter").stat().st_mode & 0o777 == 0o600


def test_a_tcp_link_reset_or_closed_by_the_peer_is_reconnected(tmp_path):
    # Given `companion run` on a TCP link (issue 14 item 5: a reset killed it, exit 1; a clean
    # close exited 0, which Restart=on-failure does not restart); When the autopilot's end resets
    # the connection, then closes it cleanly; Then the daemon reconnects each time (its HEARTBEAT
    # comes on the new connection), says and counts it, and stops with exit 0 on SIGTERM
    import socket
    import struct

    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.settimeout(30)
    port = server.getsockname()[1]
    cfg = loopback_config(tmp_path, f"tcp:127.0.0.1:{port}", free_port(),
                          "service: {state_dir: state, log_interval_s: 1.0, status_socket: status.sock}")
    proc = start_daemon(cfg, tmp_path / "daemon.log")
    ground = mavlink.MAVLink(None)
    ground.robust_parsing = True

    def heartbeat_on(conn):
        conn.settimeout(30)
        while True:
            data = conn.recv(4096)
            assert data, "the daemon closed the link"
            if any(m.get_type() == "HEARTBEAT" for m in ground.parse_buffer(data) or []):
                return

    try:
        conn, _ = server.accept()
        heartbeat_on(conn)
        conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        conn.close()  # a reset (RST)
        conn, _ = server.accept()
        heartbeat_on(conn)
        conn.close()  # a clean close (FIN)
        conn, _ = server.accept()
        heartbeat_on(conn)
        assert proc.poll() is None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        server.close()
    log_text = (tmp_path / "daemon.log").read_text()
    assert "Traceback" not in log_text, log_text[-3000:]
    assert "recording off (no recording.dir)" in log_text  # item 17: said at start-up
    assert log_text.count("reconnecting every 1 s") == 2 and log_text.count("reconnected") >= 2
    counters = logged_counters(log_text)
    assert counters["link_errors"] == 2 and counters["link_reconnects"] == 2


def test_a_foreign_system_on_the_udp_link_neither_moves_nor_takes_the_output(tmp_path):
    # Given `companion run` on udpin, the scripted autopilot, and from another address a system 42
    # sending 50 times a second an origin 100 km off, ON_GROUND, a second autopilot's HEARTBEAT
    # and a GCS's (issue 14 items 1, 2; and udpin answered whoever sent last, so each foreign
    # datagram took our output away from the autopilot); Then the autopilot gets the output at
    # 30 Hz, none of it wrong, the foreign sender gets no navigation output, it is counted
    import socket

    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    mav_port, det_port = free_port(), free_port()
    cfg = loopback_config(tmp_path, f"udpin:127.0.0.1:{mav_port}", det_port,
                          "output: {rate_hz: 30, frame: ekf_origin}\n" + SERVICE)
    settings = config.load_service(cfg).settings
    proc = start_daemon(cfg, tmp_path / "daemon.log")
    link = LoopbackAutopilot(mav_port, det_port)
    foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    foreign.bind(("127.0.0.1", 0))
    foreign.setblocking(False)
    other = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    bad = [other.heartbeat_encode(1, 3, 0x81, 10, 4), other.gps_global_origin_encode(560000000, 380000000, 0),
           other.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_ON_GROUND)]
    sent = []

    def send_foreign():
        for m in bad:
            foreign.sendto(m.pack(other), link.mav)
        sent.append(len(bad))

    try:
        wait_bound(mav_port)
        events = approach_events(np.random.default_rng(5), settings.camera, settings.mount,
                                 settings.landmark_map, duration_s=9.0)
        link.fly(events, hooks=[(1.0 + 0.02 * k, send_foreign) for k in range(400)])
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    got_foreign = []
    while True:
        try:
            got_foreign.append(foreign.recv(65536))
        except BlockingIOError:
            break
    foreign.close()
    link.close()
    reader = mavlink.MAVLink(None)
    reader.robust_parsing = True
    foreign_kinds = {m.get_type() for d in got_foreign for m in reader.parse_buffer(d) or []}
    assert not foreign_kinds & {"VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE"}, foreign_kinds
    vpe = vpe_of(link.received, link.start_ns)
    arrivals = np.array([a for a, _, _ in vpe])
    late = arrivals[arrivals > 5.5]
    assert late.size > 0.9 * 30 * (9.0 - 5.5), late.size  # every output instant reached the autopilot
    assert not [(a, t) for a, t, m in vpe if is_wrong(m, truth_ned(t)[0])]
    counters = logged_counters((tmp_path / "daemon.log").read_text())
    assert counters["second_autopilot_heartbeat"] >= 0.9 * len(sent)
    assert counters["ignored_not_autopilot"] >= 0.9 * 2 * len(sent)


def test_companion_check_warns_of_a_second_autopilot_and_other_systems(tmp_path):
    # the sender rule follows the first autopilot HEARTBEAT: before a flight, `companion check`
    # says when another one (or any other system) is on the link
    import asyncio
    import socket
    import threading

    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from companion import daemon

    port = free_port()
    cfg = loopback_config(tmp_path, f"udpin:127.0.0.1:{port}", free_port())
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    other = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
    done = threading.Event()

    def send():
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        wait_bound(port)
        while not done.wait(0.1):
            sock.sendto(ap.heartbeat_encode(1, 3, 0x81, 10, 4).pack(ap), ("127.0.0.1", port))
            sock.sendto(other.heartbeat_encode(2, 3, 0x81, 10, 4).pack(other), ("127.0.0.1", port))
            sock.sendto(other.gps_global_origin_encode(0, 0, 0).pack(other), ("127.0.0.1", port))
        sock.close()

    thread = threading.Thread(target=send)
    thread.start()
    try:
        ready, reasons, warnings, status = asyncio.run(daemon.check(config.load_service(cfg), 1.5))
    finally:
        done.set()
        thread.join()
    assert status["autopilot"]["system_id"] == 1
    assert "second_autopilot" in warnings and "messages_from_other_systems" in warnings
