"""Bounded resources (docs/reliability.md): a real `companion run` under a UDP flood at 10x the
normal rate (every MAVLink and detections datagram sent ten times), a burst faster than it can
read (the kernel's receive buffer is the bound and drops), oversized detections datagrams and a
burst of camera frames; and the recorder's queue stalled in process. The daemon must stay
alive, keep its memory, count what it refused, and never send a wrong position."""

import json
import os
import threading
import time

import cv2
import numpy as np
import pytest

from companion import config, daemon
from companion.logs import recording
from companion.session import Session
from sitl.landing import free_port
from tests.scripted import (
    BOOT_US,
    LoopbackAutopilot,
    approach_events,
    autopilot_packer,
    fly_while,
    is_wrong,
    logged_counters,
    loopback_config,
    session_settings,
    start_daemon,
    truth_ned,
    udp_drops,
    vm_rss_kb,
    wait_bound,
)

COPIES = 10  # the flood: each datagram this many times (10x the normal rate)
FLOOD_S = 6.0
BURST = 20_000  # datagrams sent back to back: more than the kernel's receive buffer holds
FRAMES = 200  # camera frames handed over at once (a frames folder all stamped alike)
FRAMES_AT_S = 5.0  # their capture time on the approach (the daemon is aligned by then)
FLOOD_AT_S = 6.0  # the flood starts once the daemon is fusing and sending, not before this
AFTER_S = 4.0  # normal traffic after the burst: the daemon must be back to normal
BIG = 5  # 60 kB detections datagrams
RSS_GROWTH_KB = 5_000  # see test_memory_stays_bounded


def udp_queued(port):
    """Bytes waiting in the receive buffer of the IPv4 UDP socket bound to port (/proc/net/udp)."""
    with open("/proc/net/udp") as f:
        next(f)
        for line in f:
            fields = line.split()
            if int(fields[1].split(":")[1], 16) == port:
                return int(fields[4].split(":")[1], 16)
    return 0


def cpu_s(pid):
    """User + system CPU time of a process so far (s), from /proc/PID/stat."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def softnet_drops():
    """Packets the kernel dropped before any socket (the per-CPU input backlog of the loopback
    device was full: net.core.netdev_max_backlog), over all CPUs, from /proc/net/softnet_stat."""
    with open("/proc/net/softnet_stat") as f:
        return sum(int(line.split()[1], 16) for line in f)


@pytest.fixture(scope="module")
def flood(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("flood")
    mav_port, det_port = free_port(), free_port()
    frames = tmp / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "black.png"), np.zeros((720, 1280, 3), np.uint8))
    stamp = BOOT_US + int(FRAMES_AT_S * 1e6)
    (frames / "frames.csv").write_text("time_usec,file\n" + f"{stamp},black.png\n" * FRAMES)
    cfg = loopback_config(tmp, f"udpin:127.0.0.1:{mav_port}", det_port,
                          "output: {rate_hz: 30, frame: ekf_origin}\n"
                          "service: {state_dir: state, log_interval_s: 1.0, status_socket: status.sock}")
    cfg.write_text(cfg.read_text().replace("camera: {", 'camera: {source: "frames:frames", ', 1))
    settings = config.load_service(cfg).settings
    proc = start_daemon(cfg, tmp / "daemon.log")
    link = LoopbackAutopilot(mav_port, det_port)
    st = {"read": 0, "vpe": 0, "sent": 0, "copies_sent": 0}

    def now_s():
        return (time.monotonic_ns() - link.start_ns) * 1e-9

    def flooding():
        return "flood_start" in st and now_s() < st["flood_start"] + FLOOD_S

    def send(kind, payload):
        copies = COPIES if flooding() else 1
        data = payload.pack(link.ap) if kind == "mavlink" else json.dumps(
            {"time_usec": payload[0], "uv_px": payload[1].tolist()}).encode()
        for _ in range(copies):
            if kind == "mavlink":
                link.sock.sendto(data, link.mav)
                st["sent"] += 1
            else:
                link.det.sendto(data, link.det_addr)
        st["copies_sent"] += copies - 1

    def step(t):
        st["vpe"] += sum(m.get_type() == "VISION_POSITION_ESTIMATE" for _, m in link.received[st["read"]:])
        st["read"] = len(link.received)
        # fusing and sending, and past the frames (their first detection warms OpenCV up: ~7 MB)
        if "flood_start" not in st and st["vpe"] >= 30 and t >= FLOOD_AT_S:
            st["rss_before_kb"] = vm_rss_kb(proc.pid)
            st["cpu_before_s"] = cpu_s(proc.pid)
            st["drops_before"] = (udp_drops(mav_port), udp_drops(det_port))
            st["flood_start"] = now_s()
        if "flood_start" in st and not flooding() and "flood_end" not in st:
            st["rss_flood_kb"] = vm_rss_kb(proc.pid)
            st["cpu_flood_s"] = cpu_s(proc.pid)
            st["flood_end"] = now_s()
            # then a burst back to back, and detections datagrams of 60 kB that are not
            # detections (a UDP datagram is at most 64 kB: the largest thing one read can hold)
            st["softnet_before"] = softnet_drops()
            data = link.ap.heartbeat_encode(1, 3, 0x81, 10, 4).pack(link.ap)
            for _ in range(BURST):
                link.sock.sendto(data, link.mav)
            st["sent"] += BURST
            big = b'{"time_usec": 1, "uv_px": [' + b"[1, 2], " * 7500 + b"[1, 2]]}"
            for _ in range(BIG):
                link.det.sendto(big, link.det_addr)
            st["burst_end"] = now_s()
        return "burst_end" not in st or now_s() < st["burst_end"] + AFTER_S

    wait_bound(mav_port)
    wall = time.monotonic()
    events = approach_events(np.random.default_rng(23), settings.camera, settings.mount,
                             settings.landmark_map, duration_s=30.0, gnss_lost_s=30.0)
    fly_while(link, events, step, send)
    st["rss_after_kb"] = vm_rss_kb(proc.pid)
    st["cpu_s"] = cpu_s(proc.pid)
    # our TIMESYNC replies went to the daemon too
    st["sent"] += sum(m.get_type() == "TIMESYNC" and m.tc1 == 0 for _, m in link.received)
    # the traffic ends; once the daemon has read what its buffer holds, its counters and the
    # kernel's account for every datagram
    deadline = time.monotonic() + 5.0
    while udp_queued(mav_port) and time.monotonic() < deadline:
        time.sleep(0.05)
    st["drops_after"] = (udp_drops(mav_port), udp_drops(det_port))
    st["softnet_after"] = softnet_drops()
    st["status"] = json.loads(daemon.read_status(tmp / "status.sock"))
    alive = proc.poll() is None
    proc.terminate()
    proc.wait(20)
    link.close()
    log = (tmp / "daemon.log").read_text()
    st.update(received=link.received, start=link.start_ns, alive=alive, rc=proc.returncode, log=log,
              counters=logged_counters(log), wall_s=time.monotonic() - wall)
    return st


def test_the_daemon_survives_the_flood(flood):
    assert flood["alive"] and flood["rc"] == 0, flood["log"][-2000:]
    assert "Traceback" not in flood["log"]
    c = flood["counters"]
    assert c.get("handler_errors", 0) == 0 and c.get("tick_errors", 0) == 0


def test_every_mavlink_datagram_is_read_and_counted_or_dropped_by_the_kernel(flood):
    # the link's only input queue is the kernel's receive buffer (asyncio reads one datagram per
    # callback and hands it to the Session at once): what it cannot hold, it drops, and counts
    c = flood["status"]["counters"]
    read = sum(v for k, v in c.items() if k.startswith("rx_")) + c.get("bad_data", 0)
    drops = flood["drops_after"][0]  # the socket's counter, from its creation: the whole run
    backlog = flood["softnet_after"] - flood["softnet_before"]
    assert drops - flood["drops_before"][0] > 0  # the burst overflowed it: the bound was reached
    # every datagram carried one message: read (and counted by type), or dropped by the kernel at
    # the socket or, in a burst, before it (the loopback's input backlog, machine-wide)
    missing = flood["sent"] - (read + drops)
    assert 0 <= missing <= backlog, (flood["sent"], read, drops, backlog)
    # and the daemon says so itself (once a second, from the same kernel counter)
    said = flood["status"]["daemon"]["counters"].get("link_kernel_drops", 0)
    assert 0 < said <= drops, (said, drops)


def test_duplicates_and_oversized_datagrams_are_refused_and_counted(flood):
    c = flood["counters"]
    # 6 s of 200 Hz IMU sent 10 times: ~10800 copies; each one is refused (its time does not
    # increase) and counted (the flood alone stays within what the daemon reads: the kernel
    # drops come from the burst after it)
    assert c["imu_time_not_increasing"] > 0.9 * 9 * 200 * FLOOD_S, c
    assert c["fix_stale"] > 0.9 * 9 * 10 * FLOOD_S, c  # a copy of a fused frame is older than it
    # the 60 kB datagrams: read and refused, or dropped by the kernel (its buffer holds ~3)
    det_drops = flood["drops_after"][1] - flood["drops_before"][1]
    assert c["detections_malformed"] >= 1 and c["detections_malformed"] + det_drops >= BIG, (c, det_drops)
    # the frames folder handed 200 frames at once: one processed, one waiting, 198 dropped
    assert c["camera_frames"] == FRAMES and c["frames_dropped_busy"] == FRAMES - 2, c


def test_memory_stays_bounded(flood):
    # every queue of the daemon is bounded (docs/reliability.md): ~10x the traffic for 6 s and a
    # burst leave its resident set where it was (+1.3 MB measured: the allocator's arenas, the
    # counters' new keys; the soak's criterion is 5 MB). An unbounded queue of the flood (~60k
    # datagrams of 60-200 bytes with their Python objects, or 200 frames of 2.7 MB) would be tens
    # to hundreds of MB
    growth = flood["rss_after_kb"] - flood["rss_before_kb"]
    c = flood["counters"]
    print(f"flood figures: VmRSS {flood['rss_before_kb']} kB before, {flood['rss_flood_kb']} kB after the "
          f"flood, {flood['rss_after_kb']} kB at the end; kernel drops link "
          f"{flood['drops_after'][0] - flood['drops_before'][0]}, detections "
          f"{flood['drops_after'][1] - flood['drops_before'][1]}, backlog "
          f"{flood['softnet_after'] - flood['softnet_before']}; imu_time_not_increasing "
          f"{c.get('imu_time_not_increasing')}, fix_stale {c.get('fix_stale')}, frames_dropped_busy "
          f"{c.get('frames_dropped_busy')}, sent {flood['sent']} (kernel drops before the flood "
          f"{flood['drops_before'][0]}); daemon CPU "
          f"{flood['cpu_flood_s'] - flood['cpu_before_s']:.2f} s in the {FLOOD_S:g} s flood, "
          f"{flood['cpu_s'] - flood['cpu_flood_s']:.2f} s in the burst and the {AFTER_S:g} s after; "
          f"wall {flood['wall_s']:.1f} s")
    assert growth < RSS_GROWTH_KB, (flood["rss_before_kb"], flood["rss_flood_kb"], flood["rss_after_kb"])


def vpe_of(flood):
    return [((t_ns - flood["start"]) * 1e-9, (m.usec * 1000 - flood["start"]) * 1e-9, m)
            for t_ns, m in flood["received"] if m.get_type() == "VISION_POSITION_ESTIMATE"]


def test_no_wrong_position(flood):
    vpe = vpe_of(flood)
    assert len(vpe) >= 30
    assert not [(a, t) for a, t, m in vpe if is_wrong(m, truth_ned(t)[0])]


def test_the_output_goes_on_through_a_flood_of_duplicates(flood):
    during = [a for a, _, _ in vpe_of(flood) if flood["flood_start"] < a < flood["flood_end"]]
    assert len(during) > 0.8 * 30 * FLOOD_S, len(during)


def test_the_output_is_back_after_the_burst(flood):
    after = np.array([a for a, _, _ in vpe_of(flood) if a > flood["burst_end"] + 1.0])
    assert after.size > 30, (after.size, flood["status"]["output"], flood["counters"])


def test_the_recorders_queue_is_bounded_and_counts_what_it_drops(tmp_path, monkeypatch):
    # a card that stalls: the writer thread blocks on its first write; the live side must not
    # wait nor grow: QUEUE_RECORDS records are held, the rest dropped and counted
    cfg = loopback_config(tmp_path, "udpin:127.0.0.1:14550", 14551)
    service = config.load_service(cfg)
    stalled, release = threading.Event(), threading.Event()
    write = recording._Part.write

    def stalling_write(part, data):
        stalled.set()
        release.wait(30)
        write(part, data)

    monkeypatch.setattr(recording._Part, "write", stalling_write)
    rec = recording.Recorder(tmp_path / "rec", service, 0)
    assert stalled.wait(10)  # the header is taken, the writer is stuck on it
    extra = 5000
    t0 = time.perf_counter()
    for k in range(recording.QUEUE_RECORDS + extra):
        rec.call("on_bytes", [b"\xfd" * 40], k)
    put_s = time.perf_counter() - t0
    assert rec.status()["dropped"] == extra
    assert put_s < 5.0, put_s  # never waited on the stalled writer (~25k puts take ~0.2 s)
    release.set()
    rec.close()
    assert rec.status()["records"] == 1 + recording.QUEUE_RECORDS and rec.status()["failed"] is None
    lines = (rec.folder / "core-0000.jsonl").read_text().splitlines()
    assert len(lines) == 1 + recording.QUEUE_RECORDS  # the header, then what the queue held
    assert json.loads(lines[-1])["n"] == recording.QUEUE_RECORDS - 1  # the oldest kept, newest dropped


def test_the_counters_stay_bounded_under_a_flood_of_acks():
    session, ap = Session(session_settings()), autopilot_packer()
    for command in range(5000):
        session.on_bytes(ap.command_ack_encode(command, 0).pack(ap), 0)
    assert len(session.counters) < 100, len(session.counters)
