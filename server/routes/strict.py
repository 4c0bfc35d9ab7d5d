"""Request bodies at the API boundary: strict JSON, validated from the raw bytes.

FastAPI validates a body after ``json.loads`` in pydantic's lax Python mode,
where ``"0.5"`` becomes 0.5, ``true`` becomes 1.0 and a lone surrogate
(``"\\ud800"``) passes as a string until something tries to encode it.
:class:`StrictJsonRoute` first validates the raw body against the route's
body model in pydantic's *strict JSON* mode: a number must be a JSON number
(an integer field a JSON integer), a string a JSON string, a boolean
``true``/``false``; arrays still fill tuples and objects fill nested models.
The JSON parser refuses lone surrogates and invalid UTF-8. Any failure is the
usual 422 (``loc`` starts with ``"body"``), before the endpoint runs. Every
router of the app uses this route class.

On a route that needs the instructor, the token is checked first: without
it the answer is 401 (403 with a wrong one) whatever the body, so a caller
without credentials learns nothing of the write surface's schema from the
422's details, and no untrusted body is parsed before the caller is known.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import Request, Response
from fastapi.dependencies.models import Dependant
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute
from pydantic import BaseModel, ValidationError
from starlette.requests import ClientDisconnect

from sinusim.server.deps import require_instructor


def _body_model(route: APIRoute) -> type[BaseModel] | None:
    params = route.dependant.body_params
    if len(params) != 1:
        return None
    annotation = params[0].field_info.annotation
    return annotation if isinstance(annotation, type) and issubclass(annotation, BaseModel) else None


def _needs_instructor(dependant: Dependant) -> bool:
    return any(d.call is require_instructor or _needs_instructor(d) for d in dependant.dependencies)


class StrictJsonRoute(APIRoute):
    """An ``APIRoute`` whose JSON body is validated strictly, from its bytes, before FastAPI's own validation."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        model = _body_model(self)
        if model is None:
            return handler
        guarded = _needs_instructor(self.dependant)

        async def strict_handler(request: Request) -> Response:
            if guarded:  # 401/403 before the body is looked at (FastAPI checks it again, as a dependency)
                await require_instructor(request, request.headers.get("authorization"))
            try:
                body = await request.body()  # cached: FastAPI's handler reads the same bytes
            except ClientDisconnect:  # the client left mid-body: nobody to answer, nothing to log as an error
                return Response(status_code=400)
            if body.strip():
                try:
                    model.model_validate_json(body, strict=True)
                except ValidationError as exc:
                    errors = exc.errors(include_url=False)
                    raise RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in errors]) from None
            return await handler(request)

        return strict_handler
