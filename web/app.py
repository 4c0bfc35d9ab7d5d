"""The served application: the server's FastAPI app with the dashboard and the 3-D scene."""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI

from sinusim.server.app import Settings, create_app
from sinusim.web.scene import start_scene

#: The dashboard page and its scripts.
STATIC_DIR = Path(__file__).resolve().parent / "static"


def create_web_app(settings: Settings | None = None) -> FastAPI:
    """``create_app(settings)`` serving the dashboard and starting the viser scene on ``settings.viser_port``."""
    return create_app(settings, static_dir=STATIC_DIR, start_scene=start_scene)
