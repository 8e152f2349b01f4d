"""``companion run``: the asyncio shell around the Session. The only asyncio module.

Tasks: the MAVLink link (a UDP datagram endpoint, or a TCP stream), the detections input (UDP,
one JSON object per frame), a once-a-second tick (heartbeat, TIMESYNC, stream requests,
watchdog), the output tick at the configured rate, and the periodic counters log. Bytes arrive
through asyncio transports and go straight into the Session, which is synchronous and fast;
nothing blocks the loop. SIGTERM and SIGINT stop it in order. The reset counter is persisted in
the state folder and bumped at every start, so that a restart is a reference-frame change for
the autopilot.

Bad input is counted, never raised: a datagram that is not MAVLink is ``bad_data``; a detections
datagram that is not the expected JSON is ``detections_malformed``.
"""

import asyncio
import json
import logging
import os
import signal
import socket
import time

import numpy as np

from companion.session import Session

log = logging.getLogger(__name__)


def _now_ns():
    return time.monotonic_ns()


class _MavlinkLink(asyncio.DatagramProtocol):
    """UDP: udpin replies to whoever last sent; udpout sends to the configured peer."""

    def __init__(self, daemon, peer):
        self.daemon = daemon
        self.peer = peer
        self.transport = None

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        self.peer = addr if self.daemon.endpoint.kind == "udpin" else self.peer
        self.daemon.send(self.daemon.session.on_bytes(data, _now_ns()))

    def error_received(self, exc):
        self.daemon.count("link_errors")

    def write(self, data):
        if self.transport is not None and self.peer is not None:
            self.transport.sendto(data, self.peer)


class _DetectionsInput(asyncio.DatagramProtocol):
    def __init__(self, daemon):
        self.daemon = daemon

    def datagram_received(self, data, addr):
        try:
            record = json.loads(data)
            time_usec = int(record["time_usec"])
            uv_px = np.asarray(record["uv_px"], dtype=float)
            if uv_px.shape != (3, 2) or not np.isfinite(uv_px).all():
                raise ValueError("uv_px must be 3 finite [u, v] pairs")
        except (ValueError, KeyError, TypeError) as exc:
            self.daemon.count("detections_malformed")
            log.debug("malformed detections datagram: %s", exc)
            return
        self.daemon.send(self.daemon.session.on_detections(time_usec, uv_px, _now_ns()))


class Daemon:
    """One service instance. ``run()`` returns when ``stop`` is set."""

    def __init__(self, service):
        self.service = service
        self.endpoint = service.connection
        self.session = Session(service.settings, reset_counter=self._bump_reset_counter())
        self.stop = asyncio.Event()
        self.counters = {}
        self._link = None
        self._tcp_writer = None

    def count(self, key):
        self.counters[key] = self.counters.get(key, 0) + 1

    def send(self, outputs):
        for data in outputs:
            if self._tcp_writer is not None:
                self._tcp_writer.write(data)
            elif self._link is not None:
                self._link.write(data)

    # -- lifecycle -----------------------------------------------------------------------------

    async def run(self):
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self.stop.set)
        det = self.service.detections
        det_transport, _ = await loop.create_datagram_endpoint(lambda: _DetectionsInput(self),
                                                               local_addr=(det.host, det.port))
        link_transport = await self._open_link(loop)
        log.info("companion running: MAVLink %s, detections udpin:%s:%d, reset_counter %d",
                 self.endpoint, det.host, det.port, self.session.reset_counter)
        _notify("READY=1")
        try:
            async with asyncio.TaskGroup() as tasks:
                tasks.create_task(self._every(1.0, self._tick_second))
                tasks.create_task(self._every(1.0 / self.service.settings.output_rate_hz, self._tick_output))
                tasks.create_task(self._every(self.service.log_interval_s, self._log_counters))
                if self._tcp_reader is not None:
                    tasks.create_task(self._read_tcp())
                await self.stop.wait()
                raise _Stop
        except* _Stop:
            pass
        finally:
            det_transport.close()
            if link_transport is not None:
                link_transport.close()
            if self._tcp_writer is not None:
                self._tcp_writer.close()
            self._log_counters()
            _notify("STOPPING=1")
        return 0

    async def _open_link(self, loop):
        ep = self.endpoint
        self._tcp_reader = None
        if ep.kind == "udpin":
            transport, self._link = await loop.create_datagram_endpoint(
                lambda: _MavlinkLink(self, None), local_addr=(ep.host, ep.port))
            return transport
        if ep.kind == "udpout":
            family = socket.AF_INET6 if ":" in ep.host else socket.AF_INET
            transport, self._link = await loop.create_datagram_endpoint(
                lambda: _MavlinkLink(self, (ep.host, ep.port)), family=family)
            return transport
        if ep.kind == "tcp":
            self._tcp_reader, self._tcp_writer = await asyncio.open_connection(ep.host, ep.port)
            return None
        raise NotImplementedError("serial links are not implemented yet; use udpin/udpout/tcp "
                                  "(e.g. through mavlink-router)")

    async def _read_tcp(self):
        while not self.stop.is_set():
            data = await self._tcp_reader.read(65536)
            if not data:
                log.warning("TCP link closed by the autopilot side")
                self.stop.set()
                return
            self.send(self.session.on_bytes(data, _now_ns()))

    async def _every(self, period_s, tick):
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while not self.stop.is_set():
            tick()
            next_t += period_s
            delay = next_t - loop.time()
            if delay < -period_s:  # fell behind (a stall): restart the schedule, count it
                self.count("ticks_late")
                next_t, delay = loop.time(), 0.0
            try:
                await asyncio.wait_for(self.stop.wait(), timeout=max(delay, 0.0))
            except TimeoutError:
                pass

    def _tick_second(self):
        self.send(self.session.tick_second(_now_ns()))
        if self.session.reset_counter != self._saved_reset_counter:
            self._save_reset_counter(self.session.reset_counter)
        _notify("WATCHDOG=1")

    def _tick_output(self):
        self.send(self.session.tick_output(_now_ns()))

    def _log_counters(self):
        log.info("counters: %s", json.dumps({**self.session.counters, **self.counters}, sort_keys=True))

    # -- the persisted reset counter ---------------------------------------------------------

    def _bump_reset_counter(self):
        path = self.service.state_dir / "reset_counter"
        try:
            value = int(path.read_text().strip())
        except (OSError, ValueError):
            value = -1
        value = (value + 1) % 256
        self._saved_reset_counter = None
        self._save_reset_counter(value)
        return value

    def _save_reset_counter(self, value):
        path = self.service.state_dir / "reset_counter"
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(f"{value}\n")
            os.replace(tmp, path)
            self._saved_reset_counter = value
        except OSError as exc:
            # navigation goes on; the counter is then not persisted across a restart
            log.error("cannot persist the reset counter in %s: %s", path.parent, exc)
            self._saved_reset_counter = value


class _Stop(Exception):
    pass


def _notify(state):
    """sd_notify without libsystemd: a datagram to $NOTIFY_SOCKET, if systemd gave one."""
    address = os.environ.get("NOTIFY_SOCKET")
    if not address:
        return
    if address.startswith("@"):
        address = "\0" + address[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.sendto(state.encode(), address)
    except OSError as exc:
        log.debug("sd_notify failed: %s", exc)
