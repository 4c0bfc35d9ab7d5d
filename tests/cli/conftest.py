"""The CLI's tests drive a running server for the server-side commands."""

from tests.server.conftest import live_server  # noqa: F401 - a fixture, re-exported for this folder
