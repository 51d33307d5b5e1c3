"""REST routers of the control plane, and what they share."""
from __future__ import annotations

import hmac
import json
from typing import Optional

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from ..models import ErrorOut

_bearer = HTTPBearer(auto_error=False, description="the control plane's API token (needed when it has one)")


def cp(request: Request):
    return request.app.state.cp


def token_ok(token: str, given: str | None) -> bool:
    """Constant-time comparison of a presented Bearer token with the configured one."""
    return given is not None and hmac.compare_digest(given.encode("utf-8", "surrogateescape"),
                                                     token.encode("utf-8", "surrogateescape"))


def require_token(request: Request, creds: Optional[HTTPAuthorizationCredentials] = Depends(_bearer)) -> None:
    """Every router depends on this (reads, the live stream and the dashboard's lookups included;
    only ``GET /health`` does not): with a token configured, a matching Bearer token is required."""
    token = request.app.state.cp.settings.token
    if not token:
        return
    if not token_ok(token, creds.credentials if creds is not None else None):
        raise HTTPException(401, "missing or wrong API token (Authorization: Bearer <token>)",
                            headers={"WWW-Authenticate": "Bearer"})


def authorized(request: Request) -> bool:
    """Whether this request may see more than liveness (no token configured, or the right one)."""
    token = request.app.state.cp.settings.token
    if not token:
        return True
    scheme, _, cred = request.headers.get("authorization", "").partition(" ")
    return scheme.lower() == "bearer" and token_ok(token, cred.strip())


def not_found(kind: str, ident: str) -> HTTPException:
    return HTTPException(404, f"no {kind} {ident!r}")


def dumps(obj) -> str:
    return json.dumps(obj, separators=(",", ":"))


ERR = {"model": ErrorOut}
R404 = {404: ERR}
R422 = {422: ERR}
R401 = {401: ERR}
