"""The routes' typed dependencies (FastAPI ``Depends``): the service state and the token check.

Every router (health, model, act, stream, score, the docs) takes the state it needs through
:data:`State`, and every route but liveness requires :data:`Authorized` (docs/protocol.md §2).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated

from fastapi import Depends, Request
from starlette.requests import HTTPConnection

if TYPE_CHECKING:
    from ht_service.server.app import ServiceState

__all__ = ["Authorized", "State", "require_token", "service_state"]


def service_state(conn: HTTPConnection) -> ServiceState:
    """The app's :class:`~ht_service.server.app.ServiceState` (HTTP requests and WebSockets)."""
    return conn.app.state.ht


State = Annotated["ServiceState", Depends(service_state)]


def require_token(request: Request, state: State) -> None:
    """The bearer token when the server has one; loopback clients only when it has none."""
    state.http_auth(request)


#: the dependency list of every route that needs the token
Authorized = [Depends(require_token)]
