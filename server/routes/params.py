"""Parameter groups: read, schema, defaults and ``PUT /api/params/{group}`` (instructor).

One PUT route per group, each with that group's whole-body model
(``schemas.GROUP_PUT_BODIES``: every field required) as its body, so the
OpenAPI schema is exact and a bad or partial body is 422 before anything is
applied. Server-set fields (``controller.arm_source``) may be left out or
sent back unchanged; the server keeps them, and names the arm's source
``manual, set TIME`` when a PUT changes the arm itself.
"""

# No ``from __future__ import annotations``: the per-group routes are built in a
# closure and FastAPI must see the real body type, not a string.
from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import APIRouter, Body
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel

from sinusim.controller.models.plant import ArmParams
from sinusim.controller.params import GROUPS, ControllerParams, OperatorParams, RigParams
from sinusim.server import profiles
from sinusim.server.deps import InstructorDep, RuntimeDep
from sinusim.server.routes.errors import as_http
from sinusim.server.routes.strict import StrictJsonRoute
from sinusim.server.runtime import Runtime
from sinusim.server.schemas import GROUP_PUT_BODIES, SERVER_SET_FIELDS, ParamsUpdatePublic

router = APIRouter(prefix="/api/params", tags=["params"], route_class=StrictJsonRoute)


@router.get("")
async def get_params(runtime: RuntimeDep) -> dict[str, Any]:
    """The parameters applied now, by group."""
    return runtime.params.model_dump(mode="json")


@router.get("/schema")
async def get_schema() -> dict[str, Any]:
    """JSON schema of ``RigParams`` (each group a ``$defs`` entry)."""
    return RigParams.model_json_schema()


@router.get("/defaults")
async def get_defaults() -> dict[str, Any]:
    """The paper's defaults, same shape as ``GET /api/params``."""
    return RigParams().model_dump(mode="json")


def apply_or_http(runtime: Any, group: str, value: BaseModel) -> str:
    """``runtime.update_group`` with its errors as HTTP errors."""
    return as_http(lambda: runtime.update_group(group, value))


def _invalid(field: str, value: Any, msg: str) -> RequestValidationError:
    return RequestValidationError([{"type": "value_error", "loc": ("body", field), "msg": msg, "input": value}])


def _arm_source(current: ControllerParams, arm: dict[str, Any]) -> str:
    """Where the arm of a PUT comes from: unchanged keeps its source, Table 3 is ``table-3``, else by hand."""
    if arm == current.arm.model_dump():
        return current.arm_source
    if ArmParams.model_validate(arm) == ArmParams():
        return str(ControllerParams.model_fields["arm_source"].default)
    return f"manual, set {datetime.now(UTC).isoformat(timespec='seconds')}"


def group_value(runtime: Runtime, group: str, body: BaseModel) -> BaseModel:
    """The group's own model for a validated PUT body, with the server-set fields the server's.

    A server-set field may be left out, sent as GET returned it, or sent as
    the server would set it for this body (``table-3`` with the Table 3 arm,
    as in ``/api/params/defaults``); any other value is 422.
    """
    data = body.model_dump()
    current = getattr(runtime.params, group)
    derived: dict[str, Any] = {}
    if group == "controller" and isinstance(current, ControllerParams):
        derived["arm_source"] = _arm_source(current, data["arm"])
    for name in SERVER_SET_FIELDS.get(group, frozenset()):
        sent, now = data.pop(name), derived.get(name, getattr(current, name))
        if sent is not None and sent not in (now, getattr(current, name)):
            raise _invalid(name, sent, f"set by the server (now {getattr(current, name)!r}): leave it out or send "
                                       "it unchanged")
        data[name] = now
    if group == "operator" and isinstance(current, OperatorParams) and data["profile"] != current.profile:
        if not profiles.available(data["profile"], runtime.config.data_dir):
            raise _invalid("profile", data["profile"], profiles.unavailable_message(data["profile"]))
    return GROUPS[group].model_validate(data)


def _add_put_route(group: str, model: type[BaseModel]) -> None:
    def put_group(body: Annotated[model, Body()], runtime: RuntimeDep, _: InstructorDep) -> ParamsUpdatePublic:  # type: ignore[valid-type]
        value = group_value(runtime, group, body)
        applied = apply_or_http(runtime, group, value)
        return ParamsUpdatePublic(group=group, applied=applied, params=value.model_dump(mode="json"))  # type: ignore[arg-type]

    put_group.__doc__ = (f"Replace the ``{group}`` group: the whole object, every field (a missing one is 422). "
                         f"{model.__doc__ or ''}").strip()
    router.add_api_route(f"/{group}", put_group, methods=["PUT"], response_model=ParamsUpdatePublic,
                         name=f"put_params_{group}", summary=f"Set {group} parameters")


for _group, _model in GROUP_PUT_BODIES.items():
    _add_put_route(_group, _model)
