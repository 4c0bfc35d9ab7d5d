"""Fixtures: an app on the simulated rig with the PD controller (fast enough for a 200 Hz loop)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import uvicorn
from fastapi.testclient import TestClient

from sinusim.server.app import Settings, create_app
from tests.helpers import free_port, wait_until

TOKEN = "test-instructor-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def make_settings(data_dir: Path, **kw: object) -> Settings:
    return Settings(viser_port=None, controller="pd", data_dir=data_dir, instructor_token=TOKEN,
                    allowed_hosts=("testserver",), **kw)  # TestClient's Host


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """One running app per test module (startup designs the stack, ~0.5 s)."""
    with TestClient(create_app(make_settings(tmp_path_factory.mktemp("data")))) as c:
        yield c


@pytest.fixture
def fresh_client(tmp_path: Path) -> Iterator[TestClient]:
    """An app of its own, for tests that change global state."""
    with TestClient(create_app(make_settings(tmp_path))) as c:
        yield c




@pytest.fixture(scope="module")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real uvicorn server in a thread; yields its base URL ``http://127.0.0.1:PORT``."""
    port = free_port()
    app = create_app(make_settings(tmp_path_factory.mktemp("live")))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    assert wait_until(lambda: server.started, 20.0), "uvicorn did not start"
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(10.0)
