"""Helpers for the hostile-input tests (test_hostile.py, test_fuzz.py): crafted images, a raw
WebSocket client that can send what a well-behaved library refuses to (invalid UTF-8, broken
frames, half a handshake), a server subprocess whose memory can be read, and the episode
forgeries. Everything talks to 127.0.0.1 only."""

from __future__ import annotations

import base64
import contextlib
import io
import os
import socket
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from ht_service.evidence.server import free_port

TOKEN = "hostile-test-token"


# -- images ------------------------------------------------------------------------------------


def png_header(w: int, h: int, color_type: int = 2, rows: int = 1) -> bytes:
    """A valid PNG header declaring ``w`` x ``h`` with a tiny IDAT (225 bytes for 50000 x 1)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(kind + data) & 0xFFFFFFFF
        return struct.pack("!I", len(data)) + kind + data + struct.pack("!I", crc)

    ihdr = struct.pack("!IIBBBBB", w, h, 8, color_type, 0, 0, 0)
    idat = zlib.compress(b"\0" * min(w * 3 + 1, 1 << 16) * rows, 9)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def jpeg_declaring(w: int, h: int) -> bytes:
    """A small real JPEG whose SOF header is patched to declare ``w`` x ``h``."""
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (8, 8)).save(buf, "JPEG")
    b = bytearray(buf.getvalue())
    i = b.find(b"\xff\xc0")
    struct.pack_into("!HH", b, i + 5, h, w)
    return bytes(b)


def image_file(fmt: str, mode: str = "RGB", size: tuple[int, int] = (64, 48), **kw: Any) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new(mode, size, color=(90, 120, 30) if mode == "RGB" else None).save(buf, fmt, **kw)
    return buf.getvalue()


def rgb_jpeg(h: int = 96, w: int = 128) -> bytes:
    from ht_service.imaging import encode_jpeg

    yy, xx = np.mgrid[0:h, 0:w]
    return encode_jpeg(np.stack([xx % 256, yy % 256, (xx + yy) % 256], -1).astype(np.uint8))


def many_scan_jpeg(scans: int) -> bytes:
    """A baseline JPEG with extra (empty) start-of-scan segments spliced in before EOI."""
    base = rgb_jpeg(16, 16)
    sos = base.find(b"\xff\xda")
    seg_len = struct.unpack("!H", base[sos + 2 : sos + 4])[0]
    seg = base[sos : sos + 2 + seg_len]
    return base[:-2] + seg * scans + base[-2:]


# -- raw WebSocket -------------------------------------------------------------------------------


def ws_handshake(
    port: int, headers: tuple[tuple[str, str], ...] = (), timeout: float = 10.0
) -> tuple[socket.socket, bytes]:
    """Open a WebSocket on 127.0.0.1:port; returns (socket, bytes read past the handshake)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    key = base64.b64encode(os.urandom(16)).decode()
    extra = "".join(f"{k}: {v}\r\n" for k, v in headers)
    s.sendall(
        (
            f"GET /v1/stream HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            f"{extra}\r\n"
        ).encode()
    )
    buf = b""
    while b"\r\n\r\n" not in buf:
        d = s.recv(4096)
        if not d:
            raise ConnectionError("closed during the handshake")
        buf += d
    head, rest = buf.split(b"\r\n\r\n", 1)
    if not head.startswith(b"HTTP/1.1 101"):
        raise ConnectionError(f"handshake refused: {head[:80]!r}")
    return s, rest


def ws_frame(opcode: int, payload: bytes, fin: bool = True, mask: bool = True) -> bytes:
    b0 = (0x80 if fin else 0) | opcode
    n = len(payload)
    bit = 0x80 if mask else 0
    if n < 126:
        hdr = struct.pack("!BB", b0, bit | n)
    elif n < 65536:
        hdr = struct.pack("!BBH", b0, bit | 126, n)
    else:
        hdr = struct.pack("!BBQ", b0, bit | 127, n)
    if not mask:
        return hdr + payload
    key = os.urandom(4)
    arr = np.frombuffer(payload, np.uint8)
    k = np.frombuffer((key * (n // 4 + 1))[:n], np.uint8)
    return hdr + key + (arr ^ k).tobytes()


class RawWs:
    """A minimal client: send frames, read the server's messages until it closes."""

    def __init__(self, port: int, headers: tuple[tuple[str, str], ...] = (), timeout=10.0):
        self.sock, self.buf = ws_handshake(port, headers, timeout)
        self.sock.settimeout(timeout)

    def send(self, data: bytes | str, opcode: int | None = None) -> None:
        if isinstance(data, str):
            data, op = data.encode(), 1
        else:
            op = 2
        with contextlib.suppress(OSError):  # closed already: read_close reports how
            self.sock.sendall(ws_frame(opcode or op, data))

    def send_raw(self, data: bytes) -> None:
        with contextlib.suppress(OSError):
            self.sock.sendall(data)

    def _frame(self) -> tuple[int, bytes] | None:
        while True:
            b = self.buf
            if len(b) >= 2:
                n, off = b[1] & 0x7F, 2
                if n == 126:
                    n, off = (struct.unpack("!H", b[2:4])[0], 4) if len(b) >= 4 else (-1, 0)
                elif n == 127:
                    n, off = (struct.unpack("!Q", b[2:10])[0], 10) if len(b) >= 10 else (-1, 0)
                if n >= 0 and len(b) >= off + n:
                    self.buf = b[off + n :]
                    return b[0] & 0x0F, b[off : off + n]
            try:
                d = self.sock.recv(1 << 16)
            except OSError:  # a timeout, or a reset
                return None
            if not d:
                return None
            self.buf += d

    def recv(self) -> tuple[int, bytes] | None:
        """The next data or close frame (opcode, payload); None on EOF or timeout."""
        while True:
            f = self._frame()
            if f is None or f[0] in (1, 2, 8):
                return f

    def read_close(self) -> tuple[int | None, str, list[bytes]]:
        """Read until the server's close frame: (code or None for none, reason, messages)."""
        msgs: list[bytes] = []
        while True:
            f = self.recv()
            if f is None:
                return None, "no close frame", msgs
            op, payload = f
            if op == 8:
                code = struct.unpack("!H", payload[:2])[0] if len(payload) >= 2 else None
                with_reason = payload[2:].decode("utf-8", "replace")
                self.close()
                return code, with_reason, msgs
            msgs.append(payload)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()


def hello(**kw: Any) -> dict[str, Any]:
    msg = {
        "type": "hello",
        "protocol": 1,
        "audio_channels": 4,
        "audio_rate_hz": 32000,
        "audio_dtype": "int16",
        "camera_rate_hz": 30.0,
    }
    msg.update(kw)
    return msg


# -- a server process ---------------------------------------------------------------------------


class ServerProcess:
    """``python -m ht_service.server`` on 127.0.0.1 (default bundle unless HT_BUNDLE is set),
    its log in a file, its memory readable from /proc."""

    def __init__(self, env: dict[str, str], log_path: Path) -> None:
        self.port = free_port()
        full = {k: v for k, v in os.environ.items() if not k.startswith(("HT_", "UVICORN_"))}
        full.update(HT_HOST="127.0.0.1", HT_PORT=str(self.port), HT_KEEP_WARM="off")
        full.update(env)
        self.log_path = log_path
        self._log = open(log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "ht_service.server"],
            env=full,
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        self.url = f"http://127.0.0.1:{self.port}"

    def wait_ready(self, token: str | None, timeout_s: float = 60.0) -> None:
        from server_helpers import wait_ready

        deadline = time.monotonic() + timeout_s
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited: {self.log()[-3000:]}")
            try:
                wait_ready(self.url, token=token, timeout_s=2)
                return
            except RuntimeError:
                if time.monotonic() > deadline:
                    raise

    def memory_kib(self) -> dict[str, int]:
        """VmRSS (now) and VmHWM (peak resident set since start), KiB."""
        out = {}
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out[key] = int(value.split()[0])
        return out

    def alive(self) -> bool:
        return self.proc.poll() is None

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)
        self._log.close()


# -- episode forgeries -----------------------------------------------------------------------------


def forge_episode(src: Path, dst: Path, kind: str) -> Path:
    """A copy of episode ``src`` with one hostile change: ``sparse_audio`` (audio/samples
    declares (2**28, C) and stores nothing), ``nan_times`` (a NaN step time), ``bomb_frame``
    (frame 0 replaced by a 225-byte 50000 x 1 PNG), ``object_dtype`` (steps/time_s of strings)."""
    import shutil

    import h5py

    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        if kind == "sparse_audio":
            channels = int(f["audio/samples"].shape[1])
            dtype = f["audio/samples"].dtype
            del f["audio/samples"]
            f.create_dataset(
                "audio/samples",
                shape=(2**28, channels),
                dtype=dtype,
                chunks=(16000, channels),
                maxshape=(None, channels),
            )
            f.attrs["n_audio_samples"] = 2**28
        elif kind == "nan_times":
            t = f["steps/time_s"]
            t[3] = np.nan
        elif kind == "bomb_frame":
            f["frames/jpeg"][0] = np.frombuffer(png_header(50000, 1), np.uint8)
        elif kind == "object_dtype":
            n = int(f["steps/time_s"].shape[0])
            del f["steps/time_s"]
            f.create_dataset("steps/time_s", data=np.array([b"x"] * n))
        else:
            raise ValueError(kind)
    return dst
