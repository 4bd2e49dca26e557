"""Request-scoped access to the service's state, and the API token hook.

Handlers take ``ctx: ServiceContext = Depends(get_ctx)``. The token check (issue 5 will extend
it) is applied to every mutating request by the middleware in :mod:`service.app` when
``--api-token`` / ``KHEPERA_API_TOKEN`` is set: ``Authorization: Bearer TOKEN`` or
``X-API-Token: TOKEN``.
"""

from __future__ import annotations

import hmac

from fastapi import Request

from service.errors import ApiError


def get_ctx(request: Request):
    ctx = getattr(request.app.state, "ctx", None)
    if ctx is None:  # pragma: no cover - only outside the lifespan
        raise ApiError(503, "not_ready", "the service is starting or stopping")
    return ctx


def token_ok(headers, token: str) -> bool:
    """``headers``: a mapping with lower-case names (request headers)."""
    given = headers.get("x-api-token")
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        given = auth[7:].strip()
    return given is not None and hmac.compare_digest(given.encode(), token.encode())
