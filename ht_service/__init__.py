"""hearing-touch: audio-visual behaviour cloning with contact microphones.

`uvicorn ht_service:app` serves the policy. The app is resolved lazily so that light modules
(`ht_service.frontend`, `ht_service.episodes`, ...) can be imported on the robot side without
pulling in FastAPI or ONNX Runtime.
"""

from __future__ import annotations

from typing import Any

__all__ = ["app"]
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    if name == "app":
        from ht_service.server.app import create_app

        application = create_app()
        globals()["app"] = application
        return application
    raise AttributeError(f"module 'ht_service' has no attribute {name!r}")
