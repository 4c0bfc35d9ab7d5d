"""Named parameter presets: list, save the current params, read, load, delete."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Response, status

from sinusim.server.deps import InstructorDep, RuntimeDep, StoreDep
from sinusim.server.routes.errors import as_http
from sinusim.server.routes.strict import StrictJsonRoute
from sinusim.server.schemas import PresetPublic

router = APIRouter(prefix="/api/presets", tags=["presets"], route_class=StrictJsonRoute)

PresetName = Annotated[str, Path(min_length=1, max_length=100, pattern=r"^[A-Za-z0-9_.\- ]+$",
                                  description="Preset name: letters, digits, space, _ . -")]


@router.get("", response_model=list[PresetPublic])
def list_presets(store: StoreDep) -> list[PresetPublic]:
    return store.list_presets()


@router.put("/{name}", response_model=PresetPublic)
def save_preset(name: PresetName, runtime: RuntimeDep, store: StoreDep, _: InstructorDep) -> PresetPublic:
    """Save the parameters applied now under ``name`` (replaces an existing preset)."""
    return store.put_preset(name, runtime.params)


@router.get("/{name}")
def get_preset(name: PresetName, store: StoreDep) -> dict[str, Any]:
    return as_http(lambda: store.get_preset(name)).model_dump(mode="json")


@router.post("/{name}/load")
def load_preset(name: PresetName, runtime: RuntimeDep, store: StoreDep, _: InstructorDep) -> dict[str, Any]:
    """Apply a preset: ``{name, applied: "now"|"redesigning", params}``."""
    params = as_http(lambda: store.get_preset(name))
    applied = as_http(lambda: runtime.apply_params(params))
    return {"name": name, "applied": applied, "params": params.model_dump(mode="json")}


@router.delete("/{name}", status_code=status.HTTP_204_NO_CONTENT)
def delete_preset(name: PresetName, store: StoreDep, _: InstructorDep) -> Response:
    as_http(lambda: store.delete_preset(name))
    return Response(status_code=status.HTTP_204_NO_CONTENT)
