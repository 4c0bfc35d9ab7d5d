"""The served app: the server's API with the dashboard mounted by the web layer."""

from __future__ import annotations

from pathlib import Path

from fastapi.testclient import TestClient

from sinusim.server.app import Settings, create_app
from sinusim.web.app import STATIC_DIR, create_web_app


def _settings(tmp_path: Path) -> Settings:
    return Settings(viser_port=None, controller="pd", data_dir=tmp_path, instructor_token="t",
                    allowed_hosts=("testserver",))  # TestClient's Host


def test_web_app_serves_the_dashboard_and_its_scripts(tmp_path: Path) -> None:
    with TestClient(create_web_app(_settings(tmp_path))) as client:
        page = client.get("/")
        assert page.status_code == 200 and "text/html" in page.headers["content-type"]
        assert client.get("/static/app.js").status_code == 200
        assert client.get("/api/health").status_code == 200


def test_server_app_alone_serves_only_the_api(tmp_path: Path) -> None:
    assert (STATIC_DIR / "index.html").is_file()
    with TestClient(create_app(_settings(tmp_path))) as client:
        assert client.get("/").status_code == 404
        assert client.get("/api/health").status_code == 200
