"""Parameter groups: read, schema, defaults and ``PUT /api/params/{group}`` (instructor).

One PUT route per group, each with that group's pydantic model as its body,
so the OpenAPI schema is exact and bad bodies are 422 before anything is applied.
"""

# No ``from __future__ import annotations``: the per-group routes are built in a
# closure and FastAPI must see the real body type, not a string.
from typing import Annotated, Any

from fastapi import APIRouter, Body
from pydantic import BaseModel

from sinusim.controller.params import GROUPS, RigParams
from sinusim.server.deps import InstructorDep, RuntimeDep
from sinusim.server.routes.errors import as_http
from sinusim.server.schemas import ParamsUpdatePublic

router = APIRouter(prefix="/api/params", tags=["params"])


@router.get("")
def get_params(runtime: RuntimeDep) -> dict[str, Any]:
    """The parameters applied now, by group."""
    return runtime.params.model_dump(mode="json")


@router.get("/schema")
def get_schema() -> dict[str, Any]:
    """JSON schema of ``RigParams`` (each group a ``$defs`` entry)."""
    return RigParams.model_json_schema()


@router.get("/defaults")
def get_defaults() -> dict[str, Any]:
    """The paper's defaults, same shape as ``GET /api/params``."""
    return RigParams().model_dump(mode="json")


def apply_or_http(runtime: Any, group: str, value: BaseModel) -> str:
    """``runtime.update_group`` with its errors as HTTP errors."""
    return as_http(lambda: runtime.update_group(group, value))


def _add_put_route(group: str, model: type[BaseModel]) -> None:
    def put_group(body: Annotated[model, Body()], runtime: RuntimeDep, _: InstructorDep) -> ParamsUpdatePublic:  # type: ignore[valid-type]
        applied = apply_or_http(runtime, group, body)
        return ParamsUpdatePublic(group=group, applied=applied, params=body.model_dump(mode="json"))  # type: ignore[arg-type]

    put_group.__doc__ = f"Replace the ``{group}`` group (full object). {model.__doc__ or ''}".strip()
    router.add_api_route(f"/{group}", put_group, methods=["PUT"], response_model=ParamsUpdatePublic,
                         name=f"put_params_{group}", summary=f"Set {group} parameters")


for _group, _model in GROUPS.items():
    _add_put_route(_group, _model)
