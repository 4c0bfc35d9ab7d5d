"""Named parameter presets: list, save the current params, read, load, delete."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, Request, Response, status

from sinusim.server import profiles
from sinusim.server.deps import InstructorDep, RuntimeDep, StoreDep
from sinusim.server.routes.errors import as_http
from sinusim.server.routes.strict import StrictJsonRoute
from sinusim.server.schemas import PresetPublic

router = APIRouter(prefix="/api/presets", tags=["presets"], route_class=StrictJsonRoute)

#: A new preset's name: it starts with a letter, digit or _ and does not end in a space or a dot, so that no
#: URL path normalisation (".", "..") or trimming makes it unreachable from a browser.
PresetName = Annotated[str, Path(min_length=1, max_length=100,
                                  pattern=r"^[A-Za-z0-9_](?:[A-Za-z0-9_.\- ]*[A-Za-z0-9_\-])?$",
                                  description=("Preset name: letters, digits, space, _ . -; starting with a letter, "
                                               "digit or _, not ending in a space or a dot"))]
#: An existing preset's name (read, load, delete), also one saved before ``PresetName`` was this strict.
PresetRef = Annotated[str, Path(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.\- ]+$",
                                 description="Preset name: letters, digits, space, _ . -")]


def active_preset_name(app_state: Any) -> str | None:
    """The preset last loaded or saved on this server (kept in ``app.state``)."""
    return getattr(app_state, "active_preset", None)


def forget_preset(app_state: Any, name: str) -> None:
    """No preset is active any more if ``name`` was (it was deleted, here or by another station)."""
    if active_preset_name(app_state) == name:
        app_state.active_preset = None


@router.get("", response_model=list[PresetPublic])
def list_presets(store: StoreDep) -> list[PresetPublic]:
    return store.list_presets()


@router.put("/{name}", response_model=PresetPublic)
def save_preset(name: PresetName, request: Request, runtime: RuntimeDep, store: StoreDep,
                _: InstructorDep) -> PresetPublic:
    """Save the parameters applied now under ``name`` (replaces an existing preset); it becomes the active one."""
    params = runtime.params
    saved = store.put_preset(name, params)
    request.app.state.active_preset = name
    return saved


@router.get("/{name}")
def get_preset(name: PresetRef, store: StoreDep) -> dict[str, Any]:
    return as_http(lambda: store.get_preset(name)).model_dump(mode="json")


@router.post("/{name}/load")
def load_preset(name: PresetRef, request: Request, runtime: RuntimeDep, store: StoreDep,
                _: InstructorDep) -> dict[str, Any]:
    """Apply a preset: ``{name, applied: "now"|"redesigning", params}``; it becomes the active one."""
    params = as_http(lambda: store.get_preset(name))
    profile = params.operator.profile
    if profile != runtime.params.operator.profile and not profiles.available(profile, runtime.config.data_dir):
        raise HTTPException(status.HTTP_409_CONFLICT, f"preset {name!r} replays a profile that is gone: "
                                                      f"{profiles.unavailable_message(profile)}")
    applied = as_http(lambda: runtime.apply_params(params))
    request.app.state.active_preset = name
    return {"name": name, "applied": applied, "params": params.model_dump(mode="json")}


@router.delete("/{name}", status_code=status.HTTP_204_NO_CONTENT)
def delete_preset(name: PresetRef, request: Request, store: StoreDep, _: InstructorDep) -> Response:
    as_http(lambda: store.delete_preset(name))
    forget_preset(request.app.state, name)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
