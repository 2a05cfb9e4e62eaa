"""Server settings, all from environment variables (documented in docs/serving.md)."""

from __future__ import annotations

import ipaddress
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

__all__ = ["Settings", "bind_is_loopback", "detect_bind_host"]

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off", ""}


def _bool(name: str, raw: str) -> bool:
    v = raw.strip().lower()
    if v in _TRUE:
        return True
    if v in _FALSE:
        return False
    raise ValueError(f"{name} must be 0/1 (or true/false), got {raw!r}")


def _ranged(name: str, raw: str, lo: float, hi: float, cast: type, what: str) -> Any:
    """``raw`` parsed by ``cast`` and checked to lie in ``lo..hi``; ``what`` names the type."""
    try:
        v = cast(raw.strip())
    except ValueError:
        raise ValueError(f"{name} must be {what}, got {raw!r}") from None
    if not lo <= v <= hi:
        raise ValueError(f"{name} must be in {lo}..{hi}, got {v}")
    return v


def _int(name: str, raw: str, lo: int, hi: int) -> int:
    return _ranged(name, raw, lo, hi, int, "an integer")


def _float(name: str, raw: str, lo: float, hi: float) -> float:
    return _ranged(name, raw, lo, hi, float, "a number")


@dataclass(frozen=True)
class Settings:
    """Everything configurable about the server. ``Settings.from_env()`` reads ``HT_*``."""

    bundle: Path | None = None  # HT_BUNDLE; None = the committed default bundle
    token: str | None = None  # HT_TOKEN (or HT_TOKEN_FILE)
    host: str | None = None  # HT_HOST: the bind address (python -m ht_service.server uses it)
    port: int = 8000  # HT_PORT
    allow_remote: bool = False  # HT_ALLOW_REMOTE: allow a non-loopback bind without a token
    max_message_bytes: int = 4 * 1024 * 1024  # HT_MAX_MESSAGE_BYTES (WS messages, /v1/act)
    max_upload_bytes: int = 256 * 1024 * 1024  # HT_MAX_UPLOAD_BYTES (scoring uploads)
    max_frame_pixels: int = 4096 * 4096  # HT_MAX_FRAME_PIXELS
    max_frame_side: int = 4096  # HT_MAX_FRAME_SIDE: longest image side, from the header
    max_frame_aspect: float = 4.0  # HT_MAX_FRAME_ASPECT: long side / short side, from the header
    max_sessions: int = 16  # HT_MAX_SESSIONS
    max_pending: int = 64  # HT_MAX_PENDING: WebSockets waiting for their hello, in total
    max_pending_per_peer: int = 8  # HT_MAX_PENDING_PER_PEER: ... from one client address
    admission: bool = True  # HT_ADMISSION: refuse sessions beyond the measured capacity
    capacity: float | None = None  # HT_CAPACITY: robots at the bundle's rates (None: measure)
    max_queue: int = 64  # HT_MAX_QUEUE: inference jobs waiting for a worker
    infer_workers: int | None = None  # HT_INFER_WORKERS (None: CPUs // threads per graph)
    ort_threads: int | None = None  # HT_ORT_THREADS: threads per graph (None: min(4, CPUs))
    hello_timeout_s: float = 5.0  # HT_HELLO_TIMEOUT_S
    session_idle_s: float = 60.0  # HT_SESSION_IDLE_S
    header_timeout_s: float = 10.0  # HT_HEADER_TIMEOUT_S: a request's headers must arrive within
    body_timeout_s: float = 10.0  # HT_BODY_TIMEOUT_S: grace before the body rate is enforced
    body_min_rate: int = 16384  # HT_BODY_MIN_RATE: bytes per second a request body must average
    audio_wait_s: float = 0.15  # HT_AUDIO_WAIT_S: how long a chunk waits for its window's audio
    audio_history_s: float = 0.5  # HT_AUDIO_HISTORY_S: audio kept behind the newest sample
    data_root: Path | None = None  # HT_DATA_ROOT: where scoring requests may name episodes
    max_jobs: int = 32  # HT_MAX_JOBS: finished scoring jobs kept in memory
    score_batch: int = 16  # HT_SCORE_BATCH: steps per batched forward in scoring
    debug_infer_delay_s: float = 0.0  # HT_DEBUG_INFER_DELAY_S: testing only, slows inference
    verify_bundle: bool = True  # HT_VERIFY_BUNDLE: re-check hashes at load
    keep_warm: str = "sessions"  # HT_KEEP_WARM: off | sessions | always (server/warm.py)
    device: str = "cpu"  # HT_DEVICE: cpu | cuda[:N] | tensorrt[:N] (runtime.parse_device)
    batch: bool = True  # HT_BATCH: sessions' encoder calls batched together (server/batching.py)
    batch_max: int = 8  # HT_BATCH_MAX: most rows (chunks, frames) in one batched call
    batch_wait_ms: float = 2.0  # HT_BATCH_WAIT_MS: how long a batch may wait for more items
    frame_skip: bool = True  # HT_FRAME_SKIP: frames no coming chunk can select are not encoded
    extra: Mapping[str, str] = field(default_factory=dict)

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> Settings:
        """Read ``HT_*`` variables; raises ValueError naming the bad variable."""
        e = os.environ if env is None else env
        kw: dict[str, object] = {}
        if e.get("HT_BUNDLE"):
            kw["bundle"] = Path(e["HT_BUNDLE"]).expanduser()
        token = e.get("HT_TOKEN") or None
        if not token and e.get("HT_TOKEN_FILE"):
            token = Path(e["HT_TOKEN_FILE"]).read_text(encoding="utf-8").strip() or None
        if token is not None and len(token) < 8:
            raise ValueError("HT_TOKEN must be at least 8 characters")
        kw["token"] = token
        if e.get("HT_HOST"):
            kw["host"] = e["HT_HOST"].strip()
        if e.get("HT_PORT"):
            kw["port"] = _int("HT_PORT", e["HT_PORT"], 0, 65535)
        if "HT_ALLOW_REMOTE" in e:
            kw["allow_remote"] = _bool("HT_ALLOW_REMOTE", e["HT_ALLOW_REMOTE"])
        ints = {
            "max_message_bytes": ("HT_MAX_MESSAGE_BYTES", 1024, 1 << 31),
            "max_upload_bytes": ("HT_MAX_UPLOAD_BYTES", 1024, 1 << 40),
            "max_frame_pixels": ("HT_MAX_FRAME_PIXELS", 64, 1 << 28),
            "max_frame_side": ("HT_MAX_FRAME_SIDE", 8, 1 << 16),
            "max_sessions": ("HT_MAX_SESSIONS", 1, 4096),
            "max_pending": ("HT_MAX_PENDING", 1, 1 << 16),
            "max_pending_per_peer": ("HT_MAX_PENDING_PER_PEER", 1, 1 << 16),
            "body_min_rate": ("HT_BODY_MIN_RATE", 1, 1 << 30),
            "max_queue": ("HT_MAX_QUEUE", 1, 1 << 20),
            "infer_workers": ("HT_INFER_WORKERS", 1, 256),
            "ort_threads": ("HT_ORT_THREADS", 1, 256),
            "max_jobs": ("HT_MAX_JOBS", 1, 1 << 16),
            "score_batch": ("HT_SCORE_BATCH", 1, 4096),
            "batch_max": ("HT_BATCH_MAX", 1, 256),
        }
        for attr, (name, lo, hi) in ints.items():
            if e.get(name):
                kw[attr] = _int(name, e[name], lo, hi)
        floats = {
            "hello_timeout_s": ("HT_HELLO_TIMEOUT_S", 0.01, 3600.0),
            "session_idle_s": ("HT_SESSION_IDLE_S", 0.01, 86400.0),
            "header_timeout_s": ("HT_HEADER_TIMEOUT_S", 0.1, 3600.0),
            "body_timeout_s": ("HT_BODY_TIMEOUT_S", 0.1, 3600.0),
            "max_frame_aspect": ("HT_MAX_FRAME_ASPECT", 1.0, 1000.0),
            "audio_wait_s": ("HT_AUDIO_WAIT_S", 0.0, 10.0),
            "audio_history_s": ("HT_AUDIO_HISTORY_S", 0.0, 60.0),
            "debug_infer_delay_s": ("HT_DEBUG_INFER_DELAY_S", 0.0, 60.0),
            "batch_wait_ms": ("HT_BATCH_WAIT_MS", 0.0, 100.0),
        }
        for attr, (name, lo, hi) in floats.items():
            if e.get(name):
                kw[attr] = _float(name, e[name], lo, hi)
        if e.get("HT_DATA_ROOT"):
            kw["data_root"] = Path(e["HT_DATA_ROOT"]).expanduser()
        if "HT_ADMISSION" in e:
            kw["admission"] = _bool("HT_ADMISSION", e["HT_ADMISSION"])
        if e.get("HT_CAPACITY"):
            kw["capacity"] = _float("HT_CAPACITY", e["HT_CAPACITY"], 0.01, 1e6)
        for attr, name in (("batch", "HT_BATCH"), ("frame_skip", "HT_FRAME_SKIP")):
            if name in e:
                kw[attr] = _bool(name, e[name])
        if e.get("HT_DEVICE"):
            from ht_service.runtime import parse_device

            try:
                kw["device"] = str(parse_device(e["HT_DEVICE"]))
            except ValueError as exc:
                raise ValueError(f"HT_DEVICE: {exc}") from None
        if "HT_VERIFY_BUNDLE" in e:
            kw["verify_bundle"] = _bool("HT_VERIFY_BUNDLE", e["HT_VERIFY_BUNDLE"])
        if e.get("HT_KEEP_WARM"):
            from ht_service.server.warm import KEEP_WARM_MODES

            mode = e["HT_KEEP_WARM"].strip().lower()
            if mode not in KEEP_WARM_MODES:
                raise ValueError(
                    f"HT_KEEP_WARM must be one of {', '.join(KEEP_WARM_MODES)}, "
                    f"got {e['HT_KEEP_WARM']!r}"
                )
            kw["keep_warm"] = mode
        return cls(**kw)  # type: ignore[arg-type]

    @property
    def image_limits(self) -> Any:
        """The frame limits as ``ht_service.imaging.ImageLimits``."""
        from ht_service.imaging import ImageLimits

        return ImageLimits(self.max_frame_pixels, self.max_frame_side, self.max_frame_aspect)

    @property
    def http_deadlines(self) -> Any:
        """The HTTP request deadlines as ``ht_service.server.guard.HttpDeadlines``."""
        from ht_service.server.guard import HttpDeadlines

        return HttpDeadlines(self.header_timeout_s, self.body_timeout_s, float(self.body_min_rate))

    def public(self) -> dict[str, object]:
        """The settings without secrets (for logs and /v1/model)."""
        out: dict[str, object] = {}
        for f in fields(self):
            if f.name in ("token", "extra"):
                continue
            v = getattr(self, f.name)
            out[f.name] = str(v) if isinstance(v, Path) else v
        out["token_configured"] = self.token is not None
        return out


def bind_is_loopback(host: str | None) -> bool:
    """True for loopback addresses and names (127.0.0.0/8, ::1, localhost); None counts as
    loopback (uvicorn's default bind is 127.0.0.1)."""
    if host is None:
        return True
    h = host.strip().strip("[]")
    if h.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False  # a host name or a wildcard we cannot prove to be loopback


def detect_bind_host(settings: Settings, argv: list[str] | None = None) -> str | None:
    """The address the server is bound to, as far as the process can tell: HT_HOST, else
    uvicorn's ``--host`` (command line or UVICORN_HOST), else None (uvicorn's default loopback)."""
    if settings.host:
        return settings.host
    args = sys.argv if argv is None else argv
    for i, a in enumerate(args):
        if a == "--host" and i + 1 < len(args):
            return args[i + 1]
        if a.startswith("--host="):
            return a.split("=", 1)[1]
    return os.environ.get("UVICORN_HOST") or None
