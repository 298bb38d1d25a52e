"""A Foxglove WebSocket viewer that subscribes to every channel and then stops reading (a
frozen app, a laptop put to sleep): the raw protocol over a socket whose receive buffer is
small, so that the server's sends back up at once."""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import time
from collections.abc import Iterator

SUBPROTOCOL = "foxglove.sdk.v1"


def _frame(text: str) -> bytes:
    """A masked client text frame (RFC 6455: a client masks every frame)."""
    payload = text.encode()
    mask = os.urandom(4)
    head = bytes([0x81])
    n = len(payload)
    if n < 126:
        head += bytes([0x80 | n])
    elif n < 1 << 16:
        head += bytes([0x80 | 126]) + struct.pack("!H", n)
    else:
        head += bytes([0x80 | 127]) + struct.pack("!Q", n)
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


class _Reader:
    """Server frames off the socket, in order (text frames decoded, binary skipped)."""

    def __init__(self, sock: socket.socket, rest: bytes) -> None:
        self.sock, self.buf = sock, rest

    def _need(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("the server closed the connection")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def frame(self) -> tuple[int, bytes]:
        b0, b1 = self._need(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack("!H", self._need(2))[0]
        elif n == 127:
            n = struct.unpack("!Q", self._need(8))[0]
        return b0 & 0x0F, self._need(n)


def handshake(port: int, subprotocols: str = SUBPROTOCOL, rcvbuf: int | None = None,
              timeout_s: float = 30.0) -> tuple[socket.socket, str, bytes]:
    """Connect to 127.0.0.1:``port`` offering ``subprotocols`` (comma-separated); the
    socket, the response's head (status line and headers) and the bytes read after it."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    if rcvbuf is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.settimeout(timeout_s)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            sock.connect(("127.0.0.1", port))
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall((f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                  f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {subprotocols}\r\n\r\n"
                  ).encode())
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = sock.recv(4096)
        if not chunk:
            break
        head += chunk
    status, _, rest = head.partition(b"\r\n\r\n")
    return sock, status.decode(errors="replace"), rest


def subscribe_all(sock: socket.socket, rest: bytes, topics: int) -> tuple[_Reader, dict[int, str]]:
    """Wait until ``topics`` channels are advertised and subscribe to all of them; the
    reader and the topic of each subscription id."""
    reader = _Reader(sock, rest)
    channels: dict[int, str] = {}
    while len(channels) < topics:
        opcode, data = reader.frame()
        if opcode == 1:
            msg = json.loads(data)
            if msg.get("op") == "advertise":
                channels.update({c["id"]: c["topic"] for c in msg["channels"]})
    ids = sorted(channels)
    subs = [{"id": i, "channelId": cid} for i, cid in enumerate(ids)]
    sock.sendall(_frame(json.dumps({"op": "subscribe", "subscriptions": subs})))
    return reader, {i: channels[cid] for i, cid in enumerate(ids)}


def messages(reader: _Reader, topics: dict[int, str]) -> Iterator[tuple[str, int, bytes]]:
    """The server's Message Data frames, in order: (topic, log time ns, payload)."""
    while True:
        opcode, data = reader.frame()
        if opcode == 2 and data[:1] == b"\x01":
            sub, log_ns = struct.unpack_from("<IQ", data, 1)
            yield topics[sub], log_ns, data[13:]


def stalled_viewer(port: int, topics: int, timeout_s: float = 30.0) -> socket.socket:
    """Connect to 127.0.0.1:``port``, wait until ``topics`` channels are advertised,
    subscribe to all of them, and return the socket, never to be read again (the caller
    closes it)."""
    sock, status, rest = handshake(port, rcvbuf=4096, timeout_s=timeout_s)
    if " 101 " not in status.split("\r\n")[0]:
        raise ConnectionError(status)
    subscribe_all(sock, rest, topics)
    return sock
