"""``companion run`` and ``companion check``: the asyncio shell around the Session. The only
asyncio module.

Tasks: the MAVLink link (a UDP datagram endpoint, a TCP stream, or a serial device read with
``loop.add_reader``), the detections input (UDP, one JSON object per frame), the camera frame
source when one is configured (:mod:`companion.camera_sources`), a once-a-second tick
(heartbeat, TIMESYNC, stream requests, watchdog), the periodic counters log, and the status
server (a Unix socket: each connection gets :meth:`Session.status` as one JSON object and is
closed). Bytes arrive through asyncio transports and go straight into the Session, which is
synchronous and fast; nothing blocks the loop. The vision output is the Session's, driven by the
IMU messages themselves. SIGTERM and SIGINT stop it in order. The reset counter is persisted in
the state folder and bumped at every start, so that a restart is a reference-frame change for
the autopilot.

Camera frames: decoding and detection run in one worker thread; one frame is processed at a
time and one waits (a newer frame replaces the waiting one: ``frames_dropped_busy``), so a slow
detector costs frames, never latency or memory. The SINS prediction for the detector's windows
is taken when the frame is handed over; the result goes into the Session on the loop.

Recording (``recording.dir``; :mod:`companion.logs.recording`): every call into the Session with
its arrival time, the events it reports, and every MAVLink packet in and out. Every call into
the Session goes through :meth:`Daemon.guarded`, which records it: that is what makes a replay
bit-identical.

Serial: the device is opened non-blocking, in raw mode at the configured baud rate; writes that
the device cannot take now are buffered (up to ``SERIAL_TX_BUFFER`` bytes, the rest dropped and
counted) and flushed when it is writable again; a read or write error closes the device and the
once-a-second tick reopens it.

:func:`check` is ``companion check``: the same Daemon in shadow (no vision sent, the reset
counter neither bumped nor saved, no sd_notify, no status socket), listening for a few seconds,
then :meth:`Session.preflight` on what it saw.

Bad input is counted, never raised: a datagram that is not MAVLink is ``bad_data``; a detections
datagram that is not the expected JSON is ``detections_malformed``; a frame stream that breaks
its framing is dropped (``camera_stream_errors``) and reconnected.
"""

import asyncio
import concurrent.futures
import dataclasses
import functools
import json
import logging
import math
import os
import signal
import socket
import stat
import termios
import time
import tty

import numpy as np

import cv2

from companion import camera_sources, mavlink_io
from companion.logs.recording import Recorder
from companion.session import Session

log = logging.getLogger(__name__)
SERIAL_TX_BUFFER = 65536  # bytes: ~0.7 s at 921600 baud; more means the link is not draining
LINK_TX_BUFFER = 65536  # bytes waiting in a UDP or TCP transport (~10 s of our output): beyond, dropped
FAST_TIMESYNC_HZ = 5.0  # TIMESYNC requests until settled (window full, ~3 s) and in check mode
FOLDER_POLL_S = 0.005  # how often a frames folder source checks the IMU time
CAPTURE_POLL_S = 0.005  # how often a VideoCapture source's newest frame is taken
RECONNECT_S = 1.0  # a lost camera stream is retried this often
DETECTIONS_MAX_BYTES = 2048  # a detections record is ~100 bytes: more is not one
UV_LIMIT_PX = 1e5  # a centroid this far outside any image is not a detection


def _now_ns():
    return time.monotonic_ns()


class _MavlinkLink(asyncio.DatagramProtocol):
    """UDP: udpin replies to the address the autopilot's datagrams last came from (before the
    autopilot is known, to whoever sent last): a datagram of another system must not take our
    output away from it; udpout sends to the configured peer."""

    def __init__(self, daemon, peer):
        self.daemon = daemon
        self.peer = peer
        self.transport = None

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        session = self.daemon.session
        udpin = self.daemon.endpoint.kind == "udpin"
        if udpin and session.ap.system_id is None:
            self.peer = addr  # before the autopilot is known: whoever sent, and before the reply to it
        session.autopilot_heard = False
        self.daemon.receive(data)
        if udpin and session.autopilot_heard and addr != self.peer:
            self.daemon.count("link_peer_changes")  # the autopilot's address moved (a router restart)
            self.peer = addr

    def error_received(self, exc):
        self.daemon.count("link_errors")

    def write(self, data):
        if self.transport is not None and self.peer is not None:
            # asyncio buffers what the kernel refuses, without a limit: bound it like the serial link
            if self.transport.get_write_buffer_size() + len(data) > LINK_TX_BUFFER:
                self.daemon.count("link_tx_dropped")
                return
            self.transport.sendto(data, self.peer)


class _DetectionsInput(asyncio.DatagramProtocol):
    def __init__(self, daemon):
        self.daemon = daemon

    def datagram_received(self, data, addr):
        try:
            time_usec, uv_px = parse_detections(data)
        except (ValueError, KeyError, TypeError, RecursionError) as exc:
            self.daemon.count("detections_malformed")
            log.debug("malformed detections datagram: %s", exc)
            return
        self.daemon.guarded(self.daemon.session.on_detections, time_usec, uv_px)


def parse_detections(data):
    """(time_usec, uv_px) of one detections datagram: JSON {"time_usec": int, "uv_px": three
    [u, v] (finite) or null}, at most DETECTIONS_MAX_BYTES. Raises ValueError (a record too
    large or too deep to be one, a time_usec outside 0-2^63, a coordinate that is not a JSON
    number - "600", true - or beyond +-UV_LIMIT_PX), KeyError or TypeError."""
    if len(data) > DETECTIONS_MAX_BYTES:
        raise ValueError(f"{len(data)} bytes: a detections record is under {DETECTIONS_MAX_BYTES}")
    if data.count(b"[") > 8 or data.count(b"{") > 2:  # three pairs in a list, in one object
        raise ValueError("nested deeper than a detections record")
    record = json.loads(data)
    if not isinstance(record, dict):
        raise ValueError(f"expected a JSON object, got {type(record).__name__}")
    time_usec = record["time_usec"]
    if isinstance(time_usec, bool) or not isinstance(time_usec, int) or not 0 <= time_usec < 1 << 63:
        raise ValueError(f"time_usec must be an integer within 0-2^63, got {str(time_usec)[:40]}")
    uv_px = record["uv_px"]
    if not isinstance(uv_px, list) or len(uv_px) != 3:
        raise ValueError("uv_px must be a list of 3 entries")
    out = []
    for p in uv_px:
        if p is None:
            out.append(None)
            continue
        if (not isinstance(p, list) or len(p) != 2
                or any(isinstance(x, bool) or not isinstance(x, int | float) for x in p)):
            raise ValueError("each uv_px entry must be a [u, v] pair of numbers or null")
        try:
            u, v = float(p[0]), float(p[1])
        except OverflowError:  # an integer of 400 digits
            raise ValueError("a uv_px coordinate too large for a float") from None
        if not (abs(u) <= UV_LIMIT_PX and abs(v) <= UV_LIMIT_PX):  # NaN and inf fail too
            raise ValueError(f"each uv_px coordinate must be finite and within +-{UV_LIMIT_PX:g} px")
        out.append([u, v])
    return time_usec, out


class _SerialLink:
    """A serial device as the MAVLink link: raw, non-blocking, read through loop.add_reader."""

    def __init__(self, daemon, loop, device, baud):
        self.daemon, self.loop, self.device, self.baud = daemon, loop, device, baud
        self.fd = None
        self._tx = bytearray()

    def open(self):
        """Open and configure the device; raises OSError (the caller decides what it means)."""
        fd = os.open(self.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            tty.setraw(fd)
            attrs = termios.tcgetattr(fd)
            speed = mavlink_io.termios_speed(self.baud)
            attrs[4] = attrs[5] = speed  # ispeed, ospeed
            attrs[2] |= termios.CLOCAL | termios.CREAD  # no modem control, enable the receiver
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except OSError:
            os.close(fd)
            raise
        except termios.error as exc:  # not a terminal (e.g. a regular file or /dev/null)
            os.close(fd)
            raise OSError(f"{self.device} is not a serial device: {exc}") from None
        self.fd = fd
        self._tx.clear()
        self.loop.add_reader(fd, self._readable)
        log.info("serial link %s open at %d baud", self.device, self.baud)

    def close(self):
        if self.fd is None:
            return
        self.loop.remove_reader(self.fd)
        self.loop.remove_writer(self.fd)
        try:
            os.close(self.fd)
        except OSError:
            pass
        self.fd = None

    def _fail(self, what, exc):
        self.daemon.count("link_errors")
        log.warning("serial link %s: %s failed (%s); reopening every second", self.device, what, exc)
        self.close()

    def _readable(self):
        while self.fd is not None:
            try:
                data = os.read(self.fd, 65536)
            except BlockingIOError:
                return
            except OSError as exc:  # EIO: the device went away (USB unplugged, pty closed)
                self._fail("read", exc)
                return
            if not data:
                self._fail("read", "end of file")
                return
            self.daemon.receive(data)

    def write(self, data):
        if self.fd is None:
            self.daemon.count("link_tx_dropped")
            return
        if self._tx:  # keep the order: behind what is already waiting
            self._queue(data)
            return
        try:
            n = os.write(self.fd, data)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            self._fail("write", exc)
            return
        if n < len(data):
            self._queue(data[n:])
            self.loop.add_writer(self.fd, self._writable)

    def _queue(self, data):
        if len(self._tx) + len(data) > SERIAL_TX_BUFFER:
            self.daemon.count("link_tx_dropped")
            return
        self._tx += data

    def _writable(self):
        try:
            n = os.write(self.fd, self._tx)
        except BlockingIOError:
            return
        except OSError as exc:
            self._fail("write", exc)
            return
        del self._tx[:n]
        if not self._tx:
            self.loop.remove_writer(self.fd)


class Daemon:
    """One service instance. ``run()`` returns when ``stop`` is set.

    check: the ``companion check`` mode (shadow, nothing persisted, no status socket, no
    sd_notify, TIMESYNC requested at FAST_TIMESYNC_HZ throughout); see :func:`check`.
    """

    def __init__(self, service, *, check=False):
        self.service = service
        self.endpoint = service.connection
        self.check_mode = check
        settings = dataclasses.replace(service.settings, shadow=True) if check else service.settings
        self.counters = {}  # before anything that counts: the state folder's errors below
        self._saved_reset_counter = None
        reset_counter = 0 if check else self._bump_reset_counter()
        self.unix_offset_ns = time.time_ns() - _now_ns()
        self.signing_timestamp = self._read_state("signing_timestamp") or 0
        self.session = Session(settings, reset_counter=reset_counter,
                               signing_timestamp=self.signing_timestamp, unix_offset_ns=self.unix_offset_ns)
        self.stop = asyncio.Event()
        self.started_ns = _now_ns()
        self._link = None
        self._tcp_writer = None
        self._serial = None
        self._status_inode = None
        self.recorder = None
        self._seconds = 0
        self._udp_ports = [("detections", service.detections.port)]  # and the link's, if UDP in
        self._worker = None  # the camera frames' thread
        self._frame_busy = False
        self._frame_waiting = None  # (time_usec, prior, load): the next frame to process
        self._capture = None
        self.camera_error = None  # why the camera source gives no frames now (None: it does, or none)

    def count(self, key):
        self.counters[key] = self.counters.get(key, 0) + 1

    def receive(self, data):
        """Bytes from the MAVLink link, whatever the transport."""
        if self.recorder is not None:
            self.recorder.packet_in(data, _now_ns())
        self.guarded(self.session.on_bytes, data)

    def guarded(self, handler, *args):
        """handler(*args, now_ns) — a method of the Session — and send what it returns; the call
        is recorded; a bug of ours is logged and counted (``handler_errors``), never raised into
        the transport's callback."""
        now_ns = _now_ns()
        if self.recorder is not None:
            self.recorder.call(handler.__name__, args, now_ns)
        try:
            outputs = handler(*args, now_ns)
        except Exception:
            self.count("handler_errors")
            log.exception("%s failed", getattr(handler, "__name__", handler))
            outputs = []
        if self.session.events:
            if self.recorder is not None:
                self.recorder.events(self.session.events)
            self.session.events = []
        self.send(outputs, now_ns)

    def send(self, outputs, now_ns=None):
        if self.recorder is not None and outputs:
            now_ns = _now_ns() if now_ns is None else now_ns
            for data in outputs:
                self.recorder.packet_out(data, now_ns)
        for data in outputs:
            if self._tcp_writer is not None:
                if self._tcp_writer.transport.get_write_buffer_size() + len(data) > LINK_TX_BUFFER:
                    self.count("link_tx_dropped")  # a peer that stopped reading: drop, never grow
                    continue
                self._tcp_writer.write(data)
            elif self._serial is not None:
                self._serial.write(data)
            elif self._link is not None:
                self._link.write(data)
            else:  # the TCP link, while it is reconnected
                self.count("link_tx_dropped")

    def status(self):
        """The Session's status with the daemon's own counters and uptime."""
        st = self.session.status()
        st["daemon"] = {"uptime_s": (_now_ns() - self.started_ns) * 1e-9, "link": str(self.endpoint.kind),
                        "camera_source": self.service.camera_source, "camera_error": self.camera_error,
                        "recording": None if self.recorder is None else self.recorder.status(),
                        "counters": dict(sorted(self.counters.items()))}
        return st

    # -- lifecycle -----------------------------------------------------------------------------

    async def run(self):
        loop = self._loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self.stop.set)
        loop.add_signal_handler(signal.SIGHUP, self._sighup)
        det = self.service.detections
        det_transport, _ = await loop.create_datagram_endpoint(lambda: _DetectionsInput(self),
                                                               local_addr=(det.host, det.port))
        try:
            link_transport = await self._open_link(loop)
        except BaseException:
            det_transport.close()
            raise
        status_server = None if self.check_mode else await self._serve_status()
        if self.service.recording is not None and not self.check_mode:
            rec = self.service.recording
            self.recorder = Recorder(rec.dir, self.service, self.session.reset_counter,
                                     max_part_mb=rec.max_part_mb, max_total_mb=rec.max_total_mb,
                                     frames_every=rec.frames_every,
                                     session_args={"unix_offset_ns": self.unix_offset_ns,
                                                   "signing_timestamp": self.signing_timestamp})
        source = None
        if self.service.camera_source is not None:
            source = camera_sources.parse_source(self.service.camera_source, self.service.path.parent)
            self._worker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="frames")
        if self.recorder is not None and self.recorder.folder is not None:
            recording = f"recording to {self.recorder.folder}"
        elif self.recorder is not None:
            recording = f"recording failed: {self.recorder.failed}"
        else:  # said at every start: a config without recording.dir records nothing
            recording = "recording off (check)" if self.check_mode else "recording off (no recording.dir)"
        log.info("companion %s: MAVLink %s, detections udpin:%s:%d, reset_counter %d, %s",
                 "check" if self.check_mode else "running", self.endpoint, det.host, det.port,
                 self.session.reset_counter, recording)
        self._notify("READY=1")
        try:
            async with asyncio.TaskGroup() as tasks:
                tasks.create_task(self._every(1.0, self._tick_second))
                tasks.create_task(self._every(self.service.log_interval_s, self._log_counters))
                if source is not None:
                    tasks.create_task(self._camera(source))
                tasks.create_task(self._every(1.0 / FAST_TIMESYNC_HZ, self._tick_timesync))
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
            if self._serial is not None:
                self._serial.close()
            if status_server is not None:
                status_server.close()
                _unlink_socket(self.service.status_socket, self._status_inode)
            if self._capture is not None:
                self._capture.close()
            if self._worker is not None:
                self._worker.shutdown(wait=True, cancel_futures=True)
            if self.recorder is not None:
                self.recorder.close()
            self._log_counters()
            self._notify("STOPPING=1")
        return 0

    def _notify(self, state):
        if not self.check_mode:
            _notify(state)

    # -- companion status ----------------------------------------------------------------------

    async def _serve_status(self):
        """The Unix socket server of ``companion status``; None (navigation goes on) if it
        cannot be created."""
        path = self.service.status_socket
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            if _socket_in_use(path):
                raise OSError(f"another companion serves {path}")
            _unlink_socket(path)  # a stale socket left by a killed instance
            server = await asyncio.start_unix_server(self._status_client, path=str(path))
            os.chmod(path, 0o660)  # the state of the flight: the service's user and group only
        except OSError as exc:
            log.error("no status socket at %s (companion status will not work): %s", path, exc)
            return None
        self._status_inode = os.stat(path).st_ino
        return server

    async def _status_client(self, reader, writer):
        try:
            writer.write(json.dumps(_finite(self.status()), allow_nan=False, default=str).encode() + b"\n")
            await writer.drain()
        except Exception as exc:  # a client that went away, or a bug: never out of the task
            self.count("status_errors")
            log.warning("status request failed: %s: %s", type(exc).__name__, exc)
        finally:
            writer.close()

    async def _open_link(self, loop):
        ep = self.endpoint
        self._tcp_reader = None
        if ep.kind == "udpin":
            transport, self._link = await loop.create_datagram_endpoint(
                lambda: _MavlinkLink(self, None), local_addr=(ep.host, ep.port))
            self._udp_ports.append(("link", ep.port))
            return transport
        if ep.kind == "udpout":
            family = socket.AF_INET6 if ":" in ep.host else socket.AF_INET
            transport, self._link = await loop.create_datagram_endpoint(
                lambda: _MavlinkLink(self, (ep.host, ep.port)), family=family)
            return transport
        if ep.kind == "tcp":
            self._tcp_reader, self._tcp_writer = await asyncio.open_connection(ep.host, ep.port)
            return None
        self._serial = _SerialLink(self, loop, ep.device, ep.baud)
        self._serial.open()  # a device that is not there at start is a start-up error
        return None

    async def _read_tcp(self):
        """The TCP link: read until the peer closes or resets it, then reconnect every RECONNECT_S
        (said once, counted: ``link_errors``, ``link_reopen_failed``, ``link_reconnects``), as the
        serial link reopens; the service goes on meanwhile (a clean close exiting 0 would not be
        restarted by ``Restart=on-failure``, a reset exiting 1 would be a restart loop)."""
        ep = self.endpoint
        while not self.stop.is_set():
            if self._tcp_reader is None:
                try:
                    self._tcp_reader, self._tcp_writer = await asyncio.wait_for(
                        asyncio.open_connection(ep.host, ep.port), timeout=5 * RECONNECT_S)
                except (OSError, TimeoutError) as exc:
                    self.count("link_reopen_failed")
                    log.debug("TCP link %s: cannot reconnect: %s", ep, exc)
                    await self._sleep(RECONNECT_S)
                    continue
                self.count("link_reconnects")
                log.info("TCP link %s reconnected", ep)
            try:
                data = await self._tcp_reader.read(65536)
                why = None if data else "closed by the peer"
            except OSError as exc:  # ConnectionResetError, a timeout of the kernel's keepalive
                why = f"{type(exc).__name__}: {exc}"
            if why is None:
                self.receive(data)
                continue
            self.count("link_errors")
            log.warning("TCP link %s %s; reconnecting every %.0f s", ep, why, RECONNECT_S)
            writer, self._tcp_reader, self._tcp_writer = self._tcp_writer, None, None
            writer.close()
            await self._sleep(RECONNECT_S)

    async def _every(self, period_s, tick):
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        while not self.stop.is_set():
            try:
                tick()
            except Exception:  # a bug of ours: logged with context, the service goes on
                self.count("tick_errors")
                log.exception("%s failed", tick.__name__)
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
        if self._serial is not None and self._serial.fd is None:
            try:
                self._serial.open()
            except OSError as exc:
                self.count("link_reopen_failed")
                log.debug("serial link %s: cannot reopen: %s", self._serial.device, exc)
        self.guarded(self.session.tick_second)
        if not self.check_mode and self.session.reset_counter != self._saved_reset_counter:
            self._save_reset_counter(self.session.reset_counter)
        self._seconds += 1
        # what the kernel dropped before we could read it: a flood, or a loop that stalled
        for name, port in self._udp_ports:
            drops = udp_kernel_drops(port)
            if drops:
                self.counters[f"{name}_kernel_drops"] = drops
        if not self.check_mode and self.session.codec.signing and self._seconds % 10 == 0:
            # MAVLink 2 signing: a restart must not reuse timestamps (a board may have no RTC)
            # 10 s ahead of what was sent: a kill before the next write still restarts past it
            self._write_state("signing_timestamp", self.session.codec.signing_timestamp + 1_000_000)
        # the watchdog is fed while the loop runs and its input lives: an IMU stream that came
        # and stopped for WatchdogSec gets the service restarted (waiting for a first one does not)
        if not self.session.imu_silent(_now_ns()):
            self._notify("WATCHDOG=1")

    def _sighup(self):
        """The config is not reloaded while running: a new landmark map or mount in the middle of
        an approach would move the reference under the autopilot. Say so; a restart applies it."""
        self.count("sighup_refused")
        log.warning("SIGHUP: the config is not reloaded while running; restart the service to apply "
                    "%s", self.service.path)
        self.send(self.session.statustext("companion: config reload refused; restart to apply"))

    def _tick_timesync(self):
        """Extra TIMESYNC requests until its window is full (at the start, after an autopilot
        reboot: converged after 5, nothing is sent before; settled after 15) and always in check
        mode."""
        if self.check_mode or not self.session.timesync.settled:
            self.guarded(self.session.timesync_request)

    # -- camera frames ---------------------------------------------------------------------------

    async def _camera(self, source):
        """Feed the frame source's frames to the worker, for as long as the daemon runs."""
        if source.kind == "sitl":
            await self._camera_stream(source)
        elif source.kind == "folder":
            await self._camera_folder(source)
        else:
            await self._camera_capture(source)

    async def _camera_stream(self, source):
        """The simulator's TCP frame stream: connect, parse, reconnect every RECONNECT_S."""
        while not self.stop.is_set():
            try:
                reader, writer = await asyncio.open_connection(source.host, source.port)
            except OSError as exc:
                self.count("camera_connect_failed")
                self._camera_problem(f"camera stream {source.host}:{source.port}: cannot connect: "
                                     f"{exc.strerror or exc}; retrying every {RECONNECT_S:g} s")
                await self._sleep(RECONNECT_S)
                continue
            self._camera_ok(f"camera stream {source.host}:{source.port} connected")
            parser = camera_sources.StreamParser()
            try:
                while not self.stop.is_set():
                    data = await reader.read(1 << 20)
                    if not data:
                        break
                    cam = self.service.settings.camera
                    for time_usec, width, height, encoding, payload in parser.feed(data):
                        self.count("camera_frames")
                        if (width, height) != (cam.width_px, cam.height_px):  # not decoded (a bomb)
                            self.count("camera_frames_wrong_size")
                            continue
                        self._frame(time_usec, functools.partial(camera_sources.decode, width, height,
                                                                 encoding, payload),
                                    payload if encoding == camera_sources.JPEG else None)
            except ValueError as exc:
                self.count("camera_stream_errors")
                log.warning("camera stream %s:%d: %s; reconnecting", source.host, source.port, exc)
            except OSError as exc:
                self.count("camera_stream_errors")
                log.warning("camera stream %s:%d lost: %s", source.host, source.port, exc)
            finally:
                writer.close()
            await self._sleep(RECONNECT_S)

    async def _camera_folder(self, source):
        """A frames folder: each frame when the autopilot's IMU time reaches its time_usec."""
        try:
            rows = await asyncio.to_thread(camera_sources.read_frames_csv, source.folder)
        except (OSError, ValueError) as exc:
            self._camera_problem(f"camera source {source.folder}: {exc} (no frames will be used)")
            return
        k = 0
        while k < len(rows) and not self.stop.is_set():
            imu_us = self.session.imu_time_usec
            while k < len(rows) and imu_us is not None and rows[k][0] <= imu_us:
                time_usec, path = rows[k]
                self.count("camera_frames")
                cam = self.service.settings.camera  # the size checked before decoding (a PNG bomb)
                self._frame(time_usec, functools.partial(camera_sources.read_image, path,
                                                         (cam.width_px, cam.height_px)), None)
                k += 1
            await self._sleep(FOLDER_POLL_S)
        log.info("camera source %s: all %d frames used", source.folder, len(rows))

    async def _camera_capture(self, source):
        """A VideoCapture: the newest frame, stamped at arrival minus the configured latency."""
        self._capture = camera_sources.CaptureReader(source.target)
        latency_us = int(self.service.camera_latency_s * 1e6)
        while not self.stop.is_set():
            item = self._capture.latest()
            error = self._capture.error
            if error is not None and item is None:
                self._camera_problem(f"camera source {error}; retrying every {self._capture.reopen_s:g} s")
            elif item is not None and self.camera_error is not None:
                self._camera_ok(f"camera source {source.target!r}: frames again")
            if item is not None:
                arrival_ns, image = item
                self.count("camera_frames")
                time_usec = self.session.timesync.remote_from_local_us(arrival_ns // 1000 - latency_us)
                if time_usec is None:
                    self.count("camera_frames_before_timesync")
                else:
                    self._frame(time_usec, lambda image=image: image, None)
            await self._sleep(CAPTURE_POLL_S)

    def _camera_problem(self, text):
        """The camera source gives no frames: said (log, STATUSTEXT) and counted once per
        episode (``camera_source_errors``); ``companion status`` shows it as ``camera_error``
        and ``companion check`` is not ready while it lasts."""
        if self.camera_error == text:
            return
        first = self.camera_error is None
        self.camera_error = text
        self.count("camera_source_errors")
        log.error("%s", text)
        if first:
            self.send(self.session.statustext("companion: camera source failed: no frames"))

    def _camera_ok(self, text):
        if self.camera_error is not None:
            log.info("%s", text)
        self.camera_error = None

    def _frame(self, time_usec, load, jpeg):
        """Hand a frame to the worker: load() gives its BGR image (or None) in the worker;
        jpeg: its JPEG bytes if it came as JPEG (for the recording). Before the SINS is aligned
        there is no prediction: the whole frame is searched (the camera may be what aligns it)."""
        prior = self.session.frame_prior()
        if prior is None:
            self.count("camera_frames_acquisition")
        keep = self.recorder is not None and self.recorder.frame_due()
        item = (time_usec, prior, load, jpeg, keep)
        if self._frame_busy:
            if self._frame_waiting is not None:
                self.count("frames_dropped_busy")
            self._frame_waiting = item
            return
        self._start_frame(item)

    def _start_frame(self, item):
        self._frame_busy = True
        future = self._worker.submit(self._process_frame, *item)
        future.add_done_callback(lambda f: self._loop.call_soon_threadsafe(self._frame_done, item[0], f))

    def _process_frame(self, time_usec, prior, load, jpeg, keep):
        """In the worker thread: decode, detect, and keep the frame for the recording."""
        image = load()
        s = self.service.settings
        record = camera_sources.detect_frame(image, prior, s.camera, s.mount, s.landmark_map)
        if keep and image is not None:
            if jpeg is None:
                ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
                jpeg = encoded.tobytes() if ok else None
            if jpeg is not None:
                self.recorder.frame(time_usec, jpeg)
        return record

    def _frame_done(self, time_usec, future):
        self._frame_busy = False
        try:
            record = future.result()
        except concurrent.futures.CancelledError:
            return
        except Exception:  # a bug of ours in the detector: logged, counted, the next frame goes on
            self.count("frame_errors")
            log.exception("frame processing failed")
        else:
            self.guarded(self.session.on_frame_detection, time_usec, record)
        if self._frame_waiting is not None and not self.stop.is_set():
            item, self._frame_waiting = self._frame_waiting, None
            self._start_frame(item)

    async def _sleep(self, seconds):
        try:
            await asyncio.wait_for(self.stop.wait(), timeout=seconds)
        except TimeoutError:
            pass

    def _log_counters(self):
        log.info("counters: %s", json.dumps({**self.session.counters, **self.counters}, sort_keys=True))

    # -- the persisted reset counter ---------------------------------------------------------

    def _bump_reset_counter(self):
        value = self._read_state("reset_counter")
        value = 0 if value is None else (value + 1) % 256
        self._saved_reset_counter = None
        self._save_reset_counter(value)
        return value

    def _save_reset_counter(self, value):
        self._write_state("reset_counter", value)
        self._saved_reset_counter = value

    def _read_state(self, name):
        """A persisted integer in the state folder, or None."""
        try:
            return int((self.service.state_dir / name).read_text().strip())
        except (OSError, ValueError):
            return None

    def _write_state(self, name, value):
        """Persist an integer atomically; an error is logged (navigation goes on; the value is then
        not kept across a restart)."""
        path = self.service.state_dir / name
        try:
            path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)  # ours alone, whatever the umask
            with os.fdopen(fd, "w") as f:
                f.write(f"{value}\n")
            os.replace(tmp, path)
        except OSError as exc:
            self.count("state_write_errors")
            log.error("cannot persist %s in %s: %s", name, path.parent, exc)


class _Stop(Exception):
    pass


def udp_kernel_drops(port):
    """Datagrams the kernel dropped for the UDP socket bound to port (its receive buffer was full:
    we never saw them), from the last column of /proc/net/udp and udp6; None if there is none."""
    for table in ("/proc/net/udp", "/proc/net/udp6"):
        try:
            with open(table) as f:
                next(f)
                for line in f:
                    fields = line.split()
                    if int(fields[1].rsplit(":", 1)[1], 16) == port:
                        return int(fields[-1])
        except (OSError, ValueError, IndexError, StopIteration):
            continue
    return None


def _finite(value):
    """value with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _unlink_socket(path, inode=None):
    """Remove path if it is a socket (never a regular file a wrong config points at), and only
    ours (inode) when given."""
    try:
        st = os.lstat(path)
        if stat.S_ISSOCK(st.st_mode) and inode in (None, st.st_ino):
            os.unlink(path)
    except FileNotFoundError:
        pass


def _socket_in_use(path):
    """Whether something accepts connections on the Unix socket at path (connect is immediate)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        try:
            s.connect(str(path))
        except OSError:
            return False
    return True


async def check(service, seconds):
    """``companion check``: listen for ``seconds`` with the config, then judge. Returns
    (ready, reasons, warnings, status)."""
    daemon = Daemon(service, check=True)
    loop = asyncio.get_running_loop()
    loop.call_later(seconds, daemon.stop.set)
    await daemon.run()
    status = daemon.status()
    ready, reasons, warnings = daemon.session.preflight(status)
    if daemon.camera_error is not None:  # a configured camera that gives nothing: not ready
        reasons.append("camera_source_error")
        ready = False
    counters = daemon.session.counters
    if counters.get("second_autopilot_heartbeat"):  # the sender rule follows the first: which is it?
        warnings.append("second_autopilot")
    if counters.get("ignored_not_autopilot"):
        warnings.append("messages_from_other_systems")
    return ready, reasons, warnings, status


def read_status(path, timeout_s=2.0):
    """``companion status``: the JSON text a running daemon serves on its Unix socket at path.
    Raises OSError (FileNotFoundError, ConnectionRefusedError: nothing listens) or TimeoutError."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(str(path))
        chunks = []
        while chunk := s.recv(65536):
            chunks.append(chunk)
    return b"".join(chunks).decode()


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
