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


def stalled_viewer(port: int, topics: int, timeout_s: float = 30.0) -> socket.socket:
    """Connect to 127.0.0.1:``port``, wait until ``topics`` channels are advertised,
    subscribe to all of them, and return the socket, never to be read again (the caller
    closes it)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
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
                  f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {SUBPROTOCOL}\r\n\r\n"
                  ).encode())
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = sock.recv(4096)
        if not chunk:
            raise ConnectionError("the server closed the connection during the handshake")
        head += chunk
    status, rest = head.split(b"\r\n\r\n", 1)
    if b" 101 " not in status.split(b"\r\n")[0]:
        raise ConnectionError(status.decode(errors="replace"))
    reader = _Reader(sock, rest)
    channels: dict[int, str] = {}
    while len(channels) < topics:
        opcode, data = reader.frame()
        if opcode == 1:
            msg = json.loads(data)
            if msg.get("op") == "advertise":
                channels.update({c["id"]: c["topic"] for c in msg["channels"]})
    subs = [{"id": i, "channelId": cid} for i, cid in enumerate(sorted(channels))]
    sock.sendall(_frame(json.dumps({"op": "subscribe", "subscriptions": subs})))
    return sock
