"""Pieces of the asyncio shell without a process: the serial link's write buffering on a
pseudo-terminal that is not being read, and the status socket's guards."""

import asyncio
import os
import socket

from companion import daemon


class _Counting:
    def __init__(self):
        self.counters, self.data = {}, bytearray()

    def count(self, key):
        self.counters[key] = self.counters.get(key, 0) + 1

    def receive(self, data):
        self.data += data


def test_serial_writes_are_buffered_while_the_device_is_full_and_kept_in_order():
    master, slave = os.openpty()
    os.set_blocking(master, False)
    owner = _Counting()

    async def scenario():
        link = daemon._SerialLink(owner, asyncio.get_running_loop(), os.ttyname(slave), 921600)
        link.open()
        chunks = [bytes([k]) * 1000 for k in range(200)]  # 200 kB: more than a pty holds
        for chunk in chunks:
            link.write(chunk)
        buffered = len(link._tx)
        got = bytearray()
        for _ in range(400):  # drain the other end; the link flushes as it becomes writable
            await asyncio.sleep(0.005)
            try:
                got += os.read(master, 1 << 16)
            except BlockingIOError:
                pass
            if not link._tx and len(got) >= 200_000 - 1000 * owner.counters.get("link_tx_dropped", 0):
                break
        os.write(master, b"from the autopilot")
        await asyncio.sleep(0.05)
        link.close()
        return chunks, buffered, bytes(got)

    chunks, buffered, got = asyncio.run(scenario())
    os.close(master)
    os.close(slave)
    dropped = owner.counters.get("link_tx_dropped", 0)
    assert buffered > 0  # the device refused some: EAGAIN was met and the rest buffered
    assert 0 < dropped < 200 and buffered <= daemon.SERIAL_TX_BUFFER
    # what went out is a prefix of the chunks in order, then the chunks that fitted the buffer:
    # never reordered, never cut inside a chunk
    assert len(got) == 1000 * (200 - dropped)
    kept = [got[i:i + 1000] for i in range(0, len(got), 1000)]
    assert all(len(set(c)) == 1 for c in kept) and [c[0] for c in kept] == sorted(c[0] for c in kept)
    assert bytes(owner.data) == b"from the autopilot"


def test_status_socket_guards(tmp_path):
    regular = tmp_path / "not-a-socket"
    regular.write_text("keep me")
    daemon._unlink_socket(regular)
    assert regular.read_text() == "keep me"  # a wrong config never deletes a file
    live_path = tmp_path / "live.sock"
    live = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    live.bind(str(live_path))
    live.listen()
    assert daemon._socket_in_use(live_path)
    live.close()
    assert not daemon._socket_in_use(live_path)  # stale: nothing accepts
    daemon._unlink_socket(live_path, inode=live_path.stat().st_ino + 1)
    assert live_path.exists()  # not ours: left alone
    daemon._unlink_socket(live_path)
    assert not live_path.exists()
    assert not daemon._socket_in_use(tmp_path / "missing.sock")
    assert daemon._finite({"a": [1.0, float("nan")], "b": float("inf"), "c": "x"}) == \
        {"a": [1.0, None], "b": None, "c": "x"}
