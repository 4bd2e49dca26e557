"""Request-scoped access to the service's state, and the API token hook.

Handlers take ``ctx: ServiceContext = Depends(get_ctx)``. The token check is applied to every
request that may change state by the middleware in :mod:`service.app` when ``--api-token`` /
``KHEPERA_API_TOKEN`` is set: the request must carry ``Authorization: Bearer TOKEN``
(docs/security.md).
"""

from __future__ import annotations

import hashlib
import hmac

from fastapi import Request

from service.errors import ApiError


def get_ctx(request: Request):
    ctx = getattr(request.app.state, "ctx", None)
    if ctx is None:  # pragma: no cover - only outside the lifespan
        raise ApiError(503, "not_ready", "the service is starting or stopping")
    return ctx


def token_ok(headers, token: str) -> bool:
    """Does a request carry ``Authorization: Bearer <token>``? ``headers``: a mapping with
    lower-case names. Constant time: both sides are hashed to 32 bytes first, so that
    :func:`hmac.compare_digest` sees equal lengths and the time does not depend on how much
    of the token (or its length) a guess got right."""
    auth = headers.get("authorization")
    if not auth:
        return False
    scheme, _, given = auth.strip().partition(" ")
    if scheme.lower() != "bearer":
        return False
    want = hashlib.sha256(token.encode("utf-8")).digest()
    got = hashlib.sha256(given.strip().encode("utf-8", "surrogateescape")).digest()
    return hmac.compare_digest(got, want)
