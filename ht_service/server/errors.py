"""JSON errors that name the problem, never a traceback (docs/protocol.md §3)."""

from __future__ import annotations

import contextvars
import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from client.contract import ErrorBody
from ht_service.imaging import strip_reprs

log = logging.getLogger("ht_service.server")

clean_message = strip_reprs  # every message that reaches a client goes through it


_STATUS_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    411: "length_required",
    413: "too_large",
    415: "unsupported_media_type",
    422: "invalid_value",
    429: "busy",
    503: "not_ready",
}


#: the error answers every route may give, for the OpenAPI document (docs/protocol.md §3)
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    status: {"model": ErrorBody, "description": f"{code} (and the other {status} codes)"}
    for status, code in _STATUS_CODES.items()
    if status in (400, 401, 403, 404, 413, 415, 422, 429, 503)
}


class ApiError(Exception):
    """An error with an HTTP status, a short machine code and a message naming the problem."""

    def __init__(
        self,
        status: int,
        code: str,
        message: str,
        field: str | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        message = clean_message(message)
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.headers = headers


def error_body(code: str, message: str, field: str | None = None) -> dict[str, Any]:
    err: dict[str, Any] = {"code": code, "message": message}
    if field is not None:
        err["field"] = field
    return {"error": err}


def install_error_handlers(app: FastAPI) -> None:
    """Every error path answers JSON; unexpected exceptions are logged, not returned."""

    @app.exception_handler(ApiError)
    async def _api_error(_request: Request, exc: ApiError) -> JSONResponse:
        return JSONResponse(
            error_body(exc.code, exc.message, exc.field),
            status_code=exc.status,
            headers=exc.headers,
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = _STATUS_CODES.get(exc.status_code, "error")
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        return JSONResponse(
            error_body(code, detail), status_code=exc.status_code, headers=exc.headers
        )

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errs = exc.errors()
        first = errs[0] if errs else {}
        loc = ".".join(str(x) for x in first.get("loc", ()) if x not in ("body", "query"))
        msg = f"{loc or 'request'}: {first.get('msg', 'invalid')}"
        return JSONResponse(error_body("invalid_value", msg, loc or None), status_code=422)

    @app.exception_handler(ClientDisconnect)
    async def _gone(request: Request, _exc: Exception) -> JSONResponse:
        # nobody is left to read the answer; the status is for the access log and the metrics
        log.warning(
            "client %s disconnected before its %s %s request was read",
            _client(request),
            request.method,
            request.url.path,
        )
        return JSONResponse(
            error_body("client_disconnected", "the client disconnected mid-request"),
            status_code=400,
        )

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("internal error on %s %s", request.method, request.url.path)
        return JSONResponse(
            error_body("internal", f"internal error ({type(exc).__name__}); see the server log"),
            status_code=500,
        )


def _client(request: Request) -> str:
    c = request.client
    return f"{c.host}:{c.port}" if c else "(unknown)"


#: set (in the connection's own task) when QuietDisconnectMiddleware dropped a response write,
#: so the log filter in app.py can tell uvicorn's "returned without completing response" for a
#: client that left from the same line for an app bug
CLIENT_GONE: contextvars.ContextVar[bool] = contextvars.ContextVar("ht_client_gone", default=False)


class QuietDisconnectMiddleware:
    """ASGI middleware: a response sent to a client that has already gone (a pipelined request
    whose connection was reset, a client that read half its answer) makes uvicorn's transport
    raise on write (uvloop: ``RuntimeError: unable to perform operation on <TCPTransport
    closed=True ...>``). That is the client's doing, not a server error: the write is dropped
    with one debug line instead of an "internal error" and two tracebacks."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope.get("type") != "http":
            await self.app(scope, receive, send)
            return
        gone = False

        async def guarded_send(message: Any) -> None:
            nonlocal gone
            if gone:
                return
            try:
                await send(message)
            except (OSError, RuntimeError) as exc:
                if isinstance(exc, RuntimeError) and "closed" not in str(exc):
                    raise
                gone = True
                CLIENT_GONE.set(True)
                log.debug(
                    "client left before the response to %s %s was sent",
                    scope.get("method"),
                    scope.get("path"),
                )

        await self.app(scope, receive, guarded_send)
