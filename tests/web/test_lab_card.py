"""The lab card in a real Chromium: every station of the store, online or offline, with a link to each."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import update

from sinusim.controller.params import RigParams
from sinusim.server.schemas import TrialCreate
from sinusim.server.storage import open_store, utc_now
from sinusim.server.storage.tables import stations
from tests.web.conftest import ServeProcess, Server
from tests.web.test_browser import open_page, sign_in

pytestmark = pytest.mark.browser


@dataclass(frozen=True)
class LabServer(Server):
    store: str


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LabServer]:
    """Station rig-a serving, on a store where rig-b (online, running a trial) and rig-c (gone) registered."""
    data_dir = tmp_path_factory.mktemp("lab")
    url = f"sqlite:///{data_dir}/sinusim.db"
    for name in ("rig-b", "rig-c"):
        other = open_store(url, station=name)
        other.register_station(url=f"http://{name}.lab:8000/", host=name, pid=1)
    rig_b = open_store(url, station="rig-b")
    rig_b.claim_trial(rig_b.create_trial(TrialCreate(subject="bea"), RigParams()).id)
    with rig_b.engine.begin() as conn:
        conn.execute(update(stations).where(stations.c.name == "rig-c")
                     .values(heartbeat_at=utc_now() - timedelta(minutes=5)))
    serve = ServeProcess(data_dir, extra_args=("--viser-port", "0", "--station", "rig-a"))
    try:
        srv = serve.start()
        yield LabServer(srv.base, srv.token, url)
    finally:
        serve.stop()


def test_the_lab_card_lists_the_stations_with_links(browser: Any, lab: LabServer, screenshots: Path) -> None:
    open_store(lab.store, station="rig-b").heartbeat()  # rig-b beats (its own server is not run here)
    context, page, console = open_page(browser, lab, 1440, 900)
    try:
        sign_in(page, lab.token)
        page.wait_for_selector('#lab-table tr[data-station="rig-c"]')
        rows = {r.get_attribute("data-station"): r for r in page.locator("#lab-table tbody tr").all()}
        assert list(rows) == ["rig-a", "rig-b", "rig-c"]
        assert "this station" in rows["rig-a"].inner_text() and "online" in rows["rig-a"].inner_text()
        assert "bea" in rows["rig-b"].inner_text() and "running" in rows["rig-b"].inner_text()
        assert rows["rig-b"].locator("a").get_attribute("href") == "http://rig-b.lab:8000/"
        assert "offline" in rows["rig-c"].inner_text()
        assert page.inner_text("#lab-card .lab-msg") == "2 of 3 stations online"
        page.locator("#lab-card").screenshot(path=str(screenshots / "lab-card.png"))
        assert console.unexpected() == []
    finally:
        context.close()


def test_the_console_shows_subjects_and_presets_another_station_made(browser: Any, lab: LabServer) -> None:
    """The instructor view on rig-a once kept showing a subject list and presets without rig-b's changes."""
    from sinusim.server.schemas import SubjectCreate

    context, page, console = open_page(browser, lab, 1440, 900)
    try:
        sign_in(page, lab.token)
        page.wait_for_selector("#subject-list", state="attached")
        rig_b = open_store(lab.store, station="rig-b")
        rig_b.create_subject(SubjectCreate(name="Made On B"))
        rig_b.put_preset("b-soft", RigParams())
        page.wait_for_selector('#subject-list :text("Made On B")', timeout=25_000)
        page.wait_for_selector('#preset-list :text("b-soft")', timeout=25_000)
        assert console.unexpected() == []
    finally:
        context.close()
