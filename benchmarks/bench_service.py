"""Service latency and CPU: the Session in process, and ``companion run`` as a process.

In process (no sockets; GC on, as in the daemon): the scripted approach of ``tests/scripted.py``
(200 Hz HIGHRES_IMU, detections at 10 Hz, 50 ms camera latency) is delivered to a Session with
``time.perf_counter_ns`` around each call, after the first ``--warmup`` seconds (alignment and
convergence). Printed, median and p99 in ms:

* IMU -> output: ``on_bytes`` of the IMU messages that drive an output instant (mechanisation,
  covariance every 0.1 s, and the VPE + VSE encoded from that state: the output is driven by
  the IMU time, so this is the whole path from the message's arrival to the bytes to send);
* detection -> first VPE using it: ``on_detections`` (P3P with the SINS prior, then the fix fused
  at its capture time through the delayed-fusion replay) plus the next output-driving
  ``on_bytes`` (its compute; the wait for that sample, up to one output period, is the output
  rate's choice, not a cost);
* the same pieces alone.

Through the daemon (``--daemon``, default on): ``companion run`` on loopback UDP fed in real time
for ``--seconds``; CPU = (utime + stime of the process, /proc/PID/stat) / wall over the fed part,
and detection -> first VPE arriving after it at the scripted peer (this one includes the 30 Hz
output instant's wait and two loopback hops; detections before the first VPE are left out, since nothing
is sent before fusing). Run from the repo root::

    python benchmarks/bench_service.py [--seconds 30] [--no-daemon]

Prints figures; asserts nothing.
"""

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion import config  # noqa: E402
from companion.session import Session  # noqa: E402
from sitl.landing import free_port as free_udp_port  # noqa: E402
from tests.integration.test_session import LOCAL_NS, settings  # noqa: E402
from tests.scripted import (BOOT_US, LoopbackAutopilot, approach_events, autopilot_packer,  # noqa: E402
                            loopback_config, play_realtime)


def pct(values_ns):
    a = np.asarray(values_ns) * 1e-6
    return f"median {np.median(a):7.3f} ms   p99 {np.percentile(a, 99):7.3f} ms   (n={a.size})"


def in_process(seconds, warmup):
    session = Session(settings())
    ap, ground = autopilot_packer(), mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    rng = np.random.default_rng(1)
    s = session.settings
    imu_ns, det_ns = [], []
    imu_path, det_path = [], []
    last_second = -1.0
    pending_det = None
    clock = time.perf_counter_ns

    def answer(outputs, now_ns, t):
        vpe = False
        for data in outputs:
            for out in ground.parse_buffer(data) or []:
                vpe = vpe or out.get_type() == "VISION_POSITION_ESTIMATE"
                if out.get_type() == "TIMESYNC" and out.tc1 == 0:
                    remote_ns = BOOT_US * 1000 + int(t * 1e9) + 100_000
                    session.on_bytes(ap.timesync_encode(remote_ns, out.ts1).pack(ap), now_ns + 200_000)
        return vpe

    for t, kind, payload in approach_events(rng, s.camera, s.mount, s.landmark_map, duration_s=seconds):
        now_ns = LOCAL_NS + int(t * 1e9)
        measuring = t >= warmup
        if kind == "mavlink":
            data = payload.pack(ap)
            is_imu = payload.get_type() == "HIGHRES_IMU"
            t0 = clock()
            outputs = session.on_bytes(data, now_ns)
            dt = clock() - t0
            vpe = answer(outputs, now_ns, t)
            if is_imu and measuring:
                imu_ns.append(dt)
                if vpe:
                    imu_path.append(dt)
                    if pending_det is not None:
                        det_path.append(pending_det + dt)
                        pending_det = None
        else:
            time_usec, uv_px = payload
            t0 = clock()
            outputs = session.on_detections(time_usec, uv_px.tolist(), now_ns)
            dt = clock() - t0
            if measuring:
                det_ns.append(dt)
                pending_det = dt
            answer(outputs, now_ns, t)
        if t - last_second >= 1.0:
            last_second = t
            answer(session.tick_second(now_ns), now_ns, t)
    print(f"in process ({seconds:g} s approach, measured after {warmup:g} s; phase {session.phases.phase}, "
          f"fixes accepted {session.counters.get('fix_accepted', 0)})")
    print(f"  IMU -> output (on_bytes at an output instant) {pct(imu_path)}")
    print(f"  detection -> first VPE (on_detections + that) {pct(det_path)}")
    print(f"  on_bytes(IMU), every sample                   {pct(imu_ns)}")
    print(f"  on_detections alone                           {pct(det_ns)}")


def cpu_s(pid):
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def through_daemon(seconds):
    tmp = Path(tempfile.mkdtemp(prefix="bench_service"))
    mav_port, det_port = free_udp_port(), free_udp_port()
    cfg = loopback_config(tmp, f"udpin:127.0.0.1:{mav_port}", det_port)
    proc = subprocess.Popen([sys.executable, "-m", "companion", "run", "--config", str(cfg),
                             "--log-level", "WARNING"], stderr=subprocess.DEVNULL)
    link = LoopbackAutopilot(mav_port, det_port)
    s = config.load_service(cfg).settings
    time.sleep(1.5)
    det_sent = []

    def send(kind, payload):
        link.send(kind, payload)
        if kind != "mavlink":
            det_sent.append(time.monotonic_ns())

    cpu0, wall0 = cpu_s(proc.pid), time.monotonic()
    events = approach_events(np.random.default_rng(2), s.camera, s.mount, s.landmark_map, duration_s=seconds)
    link.start_ns = time.monotonic_ns()
    play_realtime(events, link.start_ns, send=send, poll=link.poll)
    cpu1, wall1 = cpu_s(proc.pid), time.monotonic()
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=20)
    link.close()
    vpe_at = [ns for ns, m in link.received if m.get_type() == "VISION_POSITION_ESTIMATE"]
    vpe = np.array(vpe_at)
    lat = []
    for t in det_sent:
        if not vpe.size or t < vpe[0]:  # while not yet fusing no VPE goes out at all
            continue
        k = np.searchsorted(vpe, t)
        if k < vpe.size:
            lat.append(vpe[k] - t)
    print(f"through the daemon ({seconds:g} s on loopback UDP, 200 Hz IMU + 10 Hz detections, "
          f"{len(vpe_at)} VPE received)")
    print(f"  CPU: {cpu1 - cpu0:.2f} s over {wall1 - wall0:.2f} s wall = "
          f"{100 * (cpu1 - cpu0) / (wall1 - wall0):.1f} % of one core")
    if lat:
        print(f"  detection sent -> next VPE received (incl. the output instant wait) {pct(lat)}")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--warmup", type=float, default=8.0)
    parser.add_argument("--no-daemon", action="store_true")
    args = parser.parse_args()
    in_process(args.seconds, args.warmup)
    if not args.no_daemon:
        through_daemon(args.seconds)


if __name__ == "__main__":
    main()
