"""FastAPI dependencies as ``Annotated`` aliases: the runtime, the store and instructor auth.

They are ``async`` because they never block: FastAPI runs a plain ``def``
dependency in a worker thread, a hop per request that costs GIL time.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, HTTPException, Path, Request, status

from sinusim.server.auth import bearer_token, token_matches
from sinusim.server.runtime import Runtime
from sinusim.server.storage import MAX_ROW_ID, Store


async def get_runtime(request: Request) -> Runtime:
    return request.app.state.runtime


async def get_store(request: Request) -> Store:
    return request.app.state.store


async def require_instructor(request: Request, authorization: Annotated[str | None, Header()] = None) -> None:
    """401 without a bearer token, 403 with a wrong one."""
    token = bearer_token(authorization)
    if token is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "instructor token required",
                            headers={"WWW-Authenticate": "Bearer"})
    if not token_matches(token, request.app.state.instructor_token):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "wrong instructor token")


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]
StoreDep = Annotated[Store, Depends(get_store)]
InstructorDep = Annotated[None, Depends(require_instructor)]
#: A row id in a path: 1 .. 2^63-1 (the databases' 64-bit integers); anything else is a 422, never a 500.
RowId = Annotated[int, Path(ge=1, le=MAX_ROW_ID, description="Row id, 1 .. 2^63-1.")]
