"""`python -m ht_service.server`: run uvicorn with HT_HOST / HT_PORT and the message limits.

Unlike bare `uvicorn ht_service:app`, this also sets uvicorn's own WebSocket frame limit from
HT_MAX_MESSAGE_BYTES, so oversized frames are refused by the protocol layer too.
"""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    import uvicorn

    from ht_service.server.app import create_app
    from ht_service.server.settings import Settings

    settings = Settings.from_env()
    app = create_app(settings)
    uvicorn.run(
        app,
        host=settings.host or "127.0.0.1",
        port=settings.port,
        ws_max_size=settings.max_message_bytes + 1024,
        log_level="info",
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
