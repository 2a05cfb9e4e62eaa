"""Server settings: a typed model read from ``HT_*`` environment variables with
pydantic-settings (each variable, its default and its range: docs/serving.md).

``Settings(...)`` takes keyword arguments only (the environment is not read: tests and embedding
code get exactly what they pass); ``Settings.from_env()`` reads the environment (or a given
mapping) and raises ValueError naming the bad variable.
"""

from __future__ import annotations

import contextvars
import ipaddress
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, EnvSettingsSource, SettingsConfigDict

from client.contract import MAX_MESSAGE_BYTES

__all__ = ["Settings", "bind_is_loopback", "detect_bind_host"]

ENV_PREFIX = "HT_"
_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off", ""}
# the mapping Settings.from_env reads, while it builds the model
_ENVIRON: contextvars.ContextVar[Mapping[str, str] | None] = contextvars.ContextVar(
    "ht_settings_environ", default=None
)


class _MappingEnv(EnvSettingsSource):
    """pydantic-settings' environment source over a given mapping instead of ``os.environ``;
    an empty variable counts as unset, except a boolean one, where it is false (as before)."""

    def __init__(self, settings_cls: type[BaseSettings], environ: Mapping[str, str]) -> None:
        self._environ = environ
        super().__init__(settings_cls)

    def _load_env_vars(self) -> Mapping[str, str | None]:
        bools = {
            ENV_PREFIX + name.upper()
            for name, f in Settings.model_fields.items()
            if f.annotation in (bool, "bool")
        }
        # keys lower-cased, as pydantic-settings' own source does when not case-sensitive
        return {
            k.lower(): ("false" if v.strip() == "" else v) if k in bools else v
            for k, v in self._environ.items()
            if k.startswith(ENV_PREFIX) and (v.strip() != "" or k in bools)
        }


def _env_name(field: str) -> str:
    return ENV_PREFIX + field.upper()


class Settings(BaseSettings):
    """Everything configurable about the server; each field is the variable ``HT_<NAME>``."""

    model_config = SettingsConfigDict(
        env_prefix=ENV_PREFIX, case_sensitive=False, frozen=True, extra="ignore"
    )

    bundle: Path | None = Field(default=None, description="None = the committed default bundle")
    token: str | None = Field(default=None, description="HT_TOKEN (or HT_TOKEN_FILE)")
    host: str | None = Field(default=None, description="the bind address (python -m ...server)")
    port: int = Field(default=8000, ge=0, le=65535)
    allow_remote: bool = Field(default=False, description="a non-loopback bind without a token")
    max_message_bytes: int = Field(default=MAX_MESSAGE_BYTES, ge=1024, le=1 << 31)
    max_upload_bytes: int = Field(default=256 * 1024 * 1024, ge=1024, le=1 << 40)
    max_frame_pixels: int = Field(default=4096 * 4096, ge=64, le=1 << 28)
    max_frame_side: int = Field(default=4096, ge=8, le=1 << 16)
    max_frame_aspect: float = Field(default=4.0, ge=1.0, le=1000.0)
    max_sessions: int = Field(default=16, ge=1, le=4096)
    max_pending: int = Field(default=64, ge=1, le=1 << 16, description="WebSockets before hello")
    max_pending_per_peer: int = Field(default=8, ge=1, le=1 << 16)
    admission: bool = Field(default=True, description="refuse sessions beyond the capacity")
    capacity: float | None = Field(default=None, ge=0.01, le=1e6, description="None: measure")
    max_queue: int = Field(default=64, ge=1, le=1 << 20)
    infer_workers: int | None = Field(
        default=None, ge=1, le=256, description="None: CPUs // threads"
    )
    ort_threads: int | None = Field(default=None, ge=1, le=256, description="None: min(4, CPUs)")
    hello_timeout_s: float = Field(default=5.0, ge=0.01, le=3600.0)
    session_idle_s: float = Field(default=60.0, ge=0.01, le=86400.0)
    header_timeout_s: float = Field(default=10.0, ge=0.1, le=3600.0)
    body_timeout_s: float = Field(default=10.0, ge=0.1, le=3600.0)
    body_min_rate: int = Field(default=16384, ge=1, le=1 << 30, description="bytes/s a body needs")
    audio_wait_s: float = Field(default=0.15, ge=0.0, le=10.0)
    audio_history_s: float = Field(default=0.5, ge=0.0, le=60.0)
    data_root: Path | None = Field(default=None, description="where scoring may name episodes")
    max_jobs: int = Field(default=32, ge=1, le=1 << 16)
    score_batch: int = Field(default=16, ge=1, le=4096)
    debug_infer_delay_s: float = Field(default=0.0, ge=0.0, le=60.0, description="testing only")
    verify_bundle: bool = True
    keep_warm: str = Field(default="sessions", description="off | sessions | always (warm.py)")
    device: str = Field(default="cpu", description="cpu | cuda[:N] | tensorrt[:N]")
    batch: bool = Field(default=True, description="sessions' encoder calls batched together")
    batch_max: int = Field(default=8, ge=1, le=256)
    batch_wait_ms: float = Field(default=2.0, ge=0.0, le=100.0)
    frame_skip: bool = Field(default=True, description="frames no chunk can select: not encoded")

    _SECRETS: ClassVar[tuple[str, ...]] = ("token",)

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: Any,
        env_settings: Any,
        dotenv_settings: Any,
        file_secret_settings: Any,
    ) -> tuple[Any, ...]:
        environ = _ENVIRON.get()
        if environ is None:  # Settings(...): the arguments and the defaults only
            return (init_settings,)
        return (init_settings, _MappingEnv(settings_cls, environ))

    @field_validator("bundle", "data_root")
    @classmethod
    def _expand(cls, v: Path | None) -> Path | None:
        return None if v is None else v.expanduser()

    @field_validator("token")
    @classmethod
    def _token(cls, v: str | None) -> str | None:
        if v is not None and len(v) < 8:
            raise ValueError("must be at least 8 characters")
        return v

    @field_validator("host")
    @classmethod
    def _host(cls, v: str | None) -> str | None:
        return None if v is None else v.strip()

    @field_validator("keep_warm")
    @classmethod
    def _keep_warm(cls, v: str) -> str:
        from ht_service.server.warm import KEEP_WARM_MODES

        mode = v.strip().lower()
        if mode not in KEEP_WARM_MODES:
            raise ValueError(f"must be one of {', '.join(KEEP_WARM_MODES)}, got {v!r}")
        return mode

    @field_validator("device")
    @classmethod
    def _device(cls, v: str) -> str:
        from ht_service.runtime import parse_device

        return str(parse_device(v))

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> Settings:
        """Read ``HT_*`` variables (``env``, default ``os.environ``); raises ValueError naming
        the bad variable. ``HT_TOKEN_FILE`` names a file holding the token (when HT_TOKEN is
        unset)."""
        e = dict(os.environ if env is None else env)
        if not e.get("HT_TOKEN") and e.get("HT_TOKEN_FILE"):
            e["HT_TOKEN"] = Path(e["HT_TOKEN_FILE"]).read_text(encoding="utf-8").strip()
        e.pop("HT_TOKEN_FILE", None)
        reset = _ENVIRON.set(e)
        try:
            return cls()
        except ValidationError as exc:
            raise ValueError(_env_problem(exc, e)) from None
        finally:
            _ENVIRON.reset(reset)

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
        for name in type(self).model_fields:
            if name in self._SECRETS:
                continue
            v = getattr(self, name)
            out[name] = str(v) if isinstance(v, Path) else v
        out["token_configured"] = self.token is not None
        return out


def _env_problem(exc: ValidationError, env: Mapping[str, str]) -> str:
    """The first error as ``HT_<NAME> must be ..., got ...``: the variable and its limit."""
    err = exc.errors(include_url=False)[0]
    field = str(err["loc"][0]) if err.get("loc") else "?"
    name = _env_name(field)
    raw = env.get(name, env.get(name.lower(), err.get("input")))
    kind = err["type"]
    ctx = err.get("ctx") or {}
    if kind == "int_parsing" or kind == "int_from_float":
        return f"{name} must be an integer, got {raw!r}"
    if kind == "float_parsing":
        return f"{name} must be a number, got {raw!r}"
    if kind == "bool_parsing":
        return f"{name} must be 0/1 (or true/false), got {raw!r}"
    if kind in ("greater_than_equal", "less_than_equal", "greater_than", "less_than"):
        f = Settings.model_fields[field]
        lo = next((m.ge for m in f.metadata if getattr(m, "ge", None) is not None), None)
        hi = next((m.le for m in f.metadata if getattr(m, "le", None) is not None), None)
        return f"{name} must be in {lo}..{hi}, got {err.get('input')}"
    if kind == "value_error":
        cause = ctx.get("error")
        return f"{name} {cause}" if name != "HT_DEVICE" else f"{name}: {cause}"
    return f"{name}: {err.get('msg')} (got {raw!r})"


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
