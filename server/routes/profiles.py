"""Operator force profiles: the shipped ones and uploads (instructor) into ``<data-dir>/profiles``."""

from __future__ import annotations

import asyncio
import dataclasses
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Request, Response, status

from sinusim.server import profiles
from sinusim.server.deps import InstructorDep, RuntimeDep
from sinusim.server.routes.strict import StrictJsonRoute
from sinusim.server.schemas import ProfilePublic

router = APIRouter(prefix="/api/profiles", tags=["profiles"], route_class=StrictJsonRoute)

#: Where uploads go; the guard allows these bodies its larger upload limit.
UPLOAD_PREFIX = "/api/profiles/"

ProfileName = Annotated[str, Path(pattern=profiles.NAME_PATTERN, description="1-64 letters, digits, _ or -.")]


def _public(info: profiles.ProfileInfo) -> ProfilePublic:
    return ProfilePublic(**dataclasses.asdict(info))


@router.get("", response_model=list[ProfilePublic])
def list_profiles(runtime: RuntimeDep) -> list[ProfilePublic]:
    """The shipped profiles, then the uploaded ones."""
    return [_public(p) for p in profiles.list_profiles(runtime.config.data_dir)]


@router.put("/{name}", response_model=ProfilePublic,
            openapi_extra={"requestBody": {"required": True, "content": {"text/csv": {"schema": {"type": "string"}}}}})
async def upload_profile(name: ProfileName, request: Request, runtime: RuntimeDep, _: InstructorDep) -> ProfilePublic:
    """Store a ``t,force`` CSV (header ``t,force``, seconds and newtons, time increasing) as ``name``.

    422 names the line and the problem (never the content); 409 for a shipped name.
    """
    content = await request.body()
    data_dir = runtime.config.data_dir
    try:
        info = await asyncio.to_thread(profiles.save_uploaded, name, content, data_dir)
    except profiles.ProfileUnavailable as exc:
        code = status.HTTP_409_CONFLICT if name in profiles.SHIPPED_PROFILES else 422
        raise HTTPException(code, str(exc)) from None
    return _public(info)


@router.delete("/{name}", status_code=status.HTTP_204_NO_CONTENT)
def delete_profile(name: ProfileName, runtime: RuntimeDep, _: InstructorDep) -> Response:
    """Delete an uploaded profile (409 while ``operator.profile`` names it, 404 if there is none)."""
    if runtime.params.operator.profile == name:
        raise HTTPException(status.HTTP_409_CONFLICT, f"operator.profile is {name!r}; choose another profile first")
    try:
        profiles.delete_uploaded(name, runtime.config.data_dir)
    except profiles.ProfileUnavailable as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None
    return Response(status_code=status.HTTP_204_NO_CONTENT)
