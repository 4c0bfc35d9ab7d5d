"""``GET /api/auth/check``: lets the page validate an instructor token."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, HTTPException, Request, status

from sinusim.server.auth import bearer_token, token_matches
from sinusim.server.routes.strict import StrictJsonRoute

router = APIRouter(prefix="/api/auth", tags=["auth"], route_class=StrictJsonRoute)


@router.get("/check")
async def check(request: Request, authorization: Annotated[str | None, Header()] = None) -> dict[str, bool]:
    """200 ``{"instructor": true}`` for the right token, 401 otherwise (missing or wrong)."""
    token = bearer_token(authorization)
    if token is None or not token_matches(token, request.app.state.instructor_token):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "not an instructor token",
                            headers={"WWW-Authenticate": "Bearer"})
    return {"instructor": True}
