"""The HTTP boundary: Host and Origin checks and a bound on every request body (pure ASGI middleware).

Checked before any route runs, for HTTP and WebSocket alike:

Host
    Must be ``localhost``, an IP literal or one of ``allowed_hosts``
    (``sinusim serve --allowed-host NAME``). A DNS-rebinding page reaches
    the server under its own domain name, so its requests are refused (400).
Origin
    A browser sends it; on a state-changing request (anything but GET, HEAD,
    OPTIONS) and on a WebSocket it must be this server's own origin (the
    scheme and the ``Host`` it was reached by) or one of ``allowed_origins``.
    Otherwise 403 (a WebSocket handshake is refused with 403 too, RFC 6455
    section 10.2). ``Origin: null`` and ``Sec-Fetch-Site: cross-site`` count
    as foreign. Requests without an Origin (curl, scripts, the CLI) pass.
Body size
    ``max_body_bytes`` per request, ``upload_body_bytes`` under
    ``upload_prefixes``: 413 at once when ``Content-Length`` says more, or
    as soon as a streamed body passes the limit.
Concurrency
    At most ``max_active_requests`` reads (GET, HEAD, OPTIONS) are worked on
    at once; the others wait their turn in arrival order, costing nothing.
    State-changing requests (a trial stop or abort) never wait behind them, nor
    does ``GET /api/health`` (``unqueued_paths``: answered from memory, it is
    what a monitor polls). Of the reads, at most ``max_active_exports`` trial
    exports (``/api/trials/{id}/export``, which encode whole trials) run at once:
    40 zip downloads together once left the loop with 232 ms gaps. The event loop
    thus always has time for the telemetry frames, and the control loop
    shares the GIL with few threads, however many requests arrive together.
"""

from __future__ import annotations

import asyncio
import ipaddress
import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from urllib.parse import urlsplit

from starlette.types import ASGIApp, Message, Receive, Scope, Send

#: Methods that never change state (RFC 9110 safe methods).
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


class _BodyTooLarge(Exception):
    pass


@dataclass(frozen=True)
class GuardPolicy:
    """What the boundary lets through."""

    allowed_hosts: frozenset[str] = frozenset()
    allowed_origins: frozenset[str] = frozenset()
    max_body_bytes: int = 64 * 1024
    upload_body_bytes: int = 4 * 1024 * 1024
    upload_prefixes: tuple[str, ...] = field(default=())
    max_active_requests: int = 16
    max_active_exports: int = 2
    unqueued_paths: frozenset[str] = frozenset({"/api/health"})

    def host_allowed(self, host_header: str) -> bool:
        host = split_host(host_header)
        if host is None:
            return False
        if host == "localhost" or host in self.allowed_hosts:
            return True
        try:
            ipaddress.ip_address(host)
        except ValueError:
            return False
        return True

    def body_limit(self, path: str) -> int:
        return self.upload_body_bytes if path.startswith(self.upload_prefixes) else self.max_body_bytes


def split_host(host_header: str) -> str | None:
    """The host name of a ``Host`` header (lower case, IPv6 without brackets), ``None`` if malformed."""
    value = host_header.strip().lower()
    if not value or any(c.isspace() or c in "/@?#" for c in value):
        return None
    if value.startswith("["):
        end = value.find("]")
        rest = value[end + 1:] if end > 0 else None
        if rest is None or (rest and not (rest.startswith(":") and rest[1:].isdigit())):
            return None
        return value[1:end]
    if value.count(":") > 1:
        return None  # an IPv6 literal must be bracketed
    host, sep, port = value.partition(":")
    if sep and not port.isdigit():
        return None
    return host or None


def _same_origin(origin: str, scheme: str, host_header: str) -> bool:
    try:
        parts = urlsplit(origin)
    except ValueError:
        return False
    own = "https" if scheme in ("https", "wss") else "http"
    return parts.scheme == own and parts.netloc.lower() == host_header.strip().lower() and not parts.path


def _headers(scope: Scope) -> dict[str, str]:
    return {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}


async def _json_response(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


class GuardMiddleware:
    """Refuses foreign Hosts and Origins and over-long bodies before the app sees them (see the module)."""

    def __init__(self, app: ASGIApp, *, policy: GuardPolicy) -> None:
        self.app = app
        self.policy = policy
        self._active: asyncio.Semaphore | None = None  # made on the server's event loop
        self._exports: asyncio.Semaphore | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = _headers(scope)
        host = headers.get("host", "")
        refusal = self._refusal(kind, scope.get("method", "GET"), scope.get("scheme", "http"), host, headers)
        if refusal is not None:
            status, detail = refusal
            if kind == "websocket":
                await send({"type": "websocket.close", "code": 1008, "reason": detail[:120]})  # before accept: 403
            else:
                await _json_response(send, status, detail)
            return
        if kind == "websocket":
            await self.app(scope, receive, send)
            return
        path = scope.get("path", "")
        if scope.get("method", "GET").upper() not in SAFE_METHODS or path in self.policy.unqueued_paths:
            await self._bounded(scope, receive, send, headers)  # a stop or an abort never waits behind reads
            return
        if self._active is None:
            self._active = asyncio.Semaphore(self.policy.max_active_requests)
            self._exports = asyncio.Semaphore(self.policy.max_active_exports)
        if path.startswith("/api/trials/") and path.endswith("/export") and self._exports is not None:
            async with self._exports, self._active:  # waiting for an export turn holds no read slot
                await self._bounded(scope, receive, send, headers)
            return
        async with self._active:
            await self._bounded(scope, receive, send, headers)

    def _refusal(self, kind: str, method: str, scheme: str, host: str,
                 headers: dict[str, str]) -> tuple[int, str] | None:
        if not self.policy.host_allowed(host):
            return 400, (f"Host {host[:100]!r} is not served here: use http://127.0.0.1 or http://localhost, "
                         "or start the server with --allowed-host NAME")
        if kind == "http" and method.upper() in SAFE_METHODS:
            return None
        origin = headers.get("origin")
        if headers.get("sec-fetch-site") == "cross-site" and origin is None:
            return 403, "cross-site request refused"
        if origin is None:
            return None
        if origin in self.policy.allowed_origins or _same_origin(origin, scheme, host):
            return None
        return 403, f"Origin {origin[:100]!r} may not change this server's state (start it with --allowed-origin)"

    async def _bounded(self, scope: Scope, receive: Receive, send: Send, headers: dict[str, str]) -> None:
        limit = self.policy.body_limit(scope.get("path", ""))
        declared = headers.get("content-length")
        too_large = f"request body larger than {limit} bytes (docs/API.md, Limits)"
        if declared is not None and (not declared.strip().isdigit() or int(declared) > limit):
            await _json_response(send, 413 if declared.strip().isdigit() else 400,
                                 too_large if declared.strip().isdigit() else "bad Content-Length")
            return
        received = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise _BodyTooLarge
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _BodyTooLarge:
            if not started:
                await _json_response(send, 413, too_large)
        except BaseExceptionGroup as group:  # anyio task groups wrap it
            if group.subgroup(_BodyTooLarge) is None or group.subgroup(lambda e: not isinstance(e, _BodyTooLarge)):
                raise
            if not started:
                await _json_response(send, 413, too_large)


def policy_of(*, allowed_hosts: Iterable[str], allowed_origins: Iterable[str], max_body_bytes: int,
              upload_body_bytes: int, upload_prefixes: tuple[str, ...], max_active_requests: int) -> GuardPolicy:
    """A :class:`GuardPolicy` with the names normalised (lower case, no trailing slash)."""
    return GuardPolicy(
        allowed_hosts=frozenset(h.strip().lower().strip("[]") for h in allowed_hosts if h.strip()),
        allowed_origins=frozenset(o.strip().rstrip("/") for o in allowed_origins if o.strip()),
        max_body_bytes=max_body_bytes, upload_body_bytes=upload_body_bytes, upload_prefixes=upload_prefixes,
        max_active_requests=max_active_requests,
    )

