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


def require_token(request: Request, creds: Optional[HTTPAuthorizationCredentials] = Depends(_bearer)) -> None:
    """Every mutating endpoint depends on this: with a token configured, a matching Bearer token is required."""
    token = request.app.state.cp.settings.token
    if not token:
        return
    given = creds.credentials if creds is not None else ""
    if not hmac.compare_digest(given.encode(), token.encode()):
        raise HTTPException(401, "missing or wrong API token (Authorization: Bearer <token>)",
                            headers={"WWW-Authenticate": "Bearer"})


def not_found(kind: str, ident: str) -> HTTPException:
    return HTTPException(404, f"no {kind} {ident!r}")


def dumps(obj) -> str:
    return json.dumps(obj, separators=(",", ":"))


ERR = {"model": ErrorOut}
R404 = {404: ERR}
R422 = {422: ERR}
R401 = {401: ERR}
