"""The dashboard and the viser scene in a real Chromium against the real ``sinusim serve``.

One module-scoped server: the trainee test runs a trial to fracture with the
arrow keys, the instructor tests use it afterwards, the scene test joins late;
the calibration test comes last, as it leaves the controller on the subject's arm.
"""

from __future__ import annotations

import csv
import io
import re
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from sinusim.controller.paper import GRAM_FORCE_N
from tests.web.conftest import SCREENSHOTS, Console, Server, pixels, scene_pixels

pytestmark = pytest.mark.browser

#: The docs screenshot and its size limit.
FRACTURE_SCREENSHOT = SCREENSHOTS / "dashboard-fracture.png"
FRACTURE_SCREENSHOT_MAX_BYTES = 300_000
#: Arrow-key presses of 0.25 N: a 7 N push, which fractures the default tissue in ~2 s.
PUSH_PRESSES = 28
FRACTURE_TIMEOUT_MS = 30_000
#: Chromium logs an error for every 4xx response; these are the ones the tests provoke on purpose.
EXPECTED_ERROR = re.compile(r"Failed to load resource: the server responded with a status of (401|422)")
SUBJECT = "trainee-1"


@pytest.fixture(scope="module")
def interactive(server: Server) -> Server:
    """The simulated operator in interactive mode, so the page's push acts."""
    operator = server.request("GET", "/api/params")["operator"]
    server.request("PUT", "/api/params/operator", {**operator, "mode": "interactive", "push_n": 0.0}, auth=True)
    return server


def open_page(browser: Any, server: Server, width: int, height: int) -> tuple[Any, Any, Console]:
    """A new context and dashboard page with console capture."""
    context = browser.new_context(viewport={"width": width, "height": height}, accept_downloads=True)
    page = context.new_page()
    console = Console(page, EXPECTED_ERROR)
    page.goto(server.base + "/")
    page.wait_for_function("() => document.body.dataset.connection === 'online'")
    return context, page, console


@pytest.fixture()
def wide(browser: Any, interactive: Server) -> Iterator[tuple[Any, Console]]:
    """The dashboard at 1280x800."""
    context, page, console = open_page(browser, interactive, 1280, 800)
    yield page, console
    context.close()


@pytest.fixture()
def narrow(browser: Any, interactive: Server) -> Iterator[tuple[Any, Console]]:
    """The dashboard at 768x1024."""
    context, page, console = open_page(browser, interactive, 768, 1024)
    yield page, console
    context.close()


def canvas_png(page: Any, selector: str) -> str:
    """The data URL of the uPlot canvas inside ``selector``."""
    return str(page.eval_on_selector(f"{selector} canvas", "c => c.toDataURL()"))


def sign_in(page: Any, token: str) -> None:
    """Open the instructor view and sign in with ``token``."""
    page.click("#tab-instructor")
    if page.is_visible("#login-form"):
        page.fill("#token-input", token)
        page.click("#login-form button[type=submit]")
    page.wait_for_selector("#instructor-body:not([hidden])")
    assert page.is_hidden("#view-trainee") and page.is_hidden("#login-card")


def no_horizontal_overflow(page: Any) -> bool:
    """True when the page is not wider than the viewport."""
    return bool(page.evaluate("document.documentElement.scrollWidth <= window.innerWidth"))


def test_trial_to_fracture_with_keys_then_export(
    wide: tuple[Any, Console], interactive: Server, screenshots: Path, tmp_path: Path
) -> None:
    page, console = wide
    # The test stops the trial itself after the scene has drawn, which can take 30 s on a loaded box: past the
    # task's 30 s limit the trial would end by itself first and Stop would be disabled.
    task = interactive.request("GET", "/api/params")["task"]
    interactive.request("PUT", "/api/params/task", {**task, "timeout_s": 120.0}, auth=True)
    page.select_option("#session-subject", "__new__")
    page.fill("#new-subject-name", SUBJECT)
    page.click("#btn-add-subject")
    page.wait_for_function(f"() => document.querySelector('#session-subject').value === '{SUBJECT}'")
    page.click("#btn-next")
    page.wait_for_selector('#trial-info[data-state="pending"]')
    page.click("#btn-start")
    page.wait_for_selector('#trial-info[data-state="running"]')
    assert page.get_attribute("#phase-badge", "data-phase") == "no_contact"
    before = {sel: canvas_png(page, sel) for sel in ("#plot-force", "#plot-disp", "#plot-fd")}

    page.click("h1")  # focus outside the form fields, so the arrow keys drive the push
    for _ in range(PUSH_PRESSES):
        page.keyboard.press("ArrowUp")
    assert page.input_value("#push") == "7"
    page.wait_for_selector('#phase-badge[data-phase="fractured"]', timeout=FRACTURE_TIMEOUT_MS)
    assert page.text_content("#phase-badge") in ("Fracture", "Stop & release")  # the stepper's words
    page.wait_for_timeout(600)  # the plunge after the fracture
    for sel, png in before.items():
        assert canvas_png(page, sel) != png, f"{sel} did not redraw"
    page.wait_for_function("() => !document.querySelector('#scene-frame').hidden")
    deadline = time.monotonic() + 30  # let the embedded scene draw (software WebGL is slow on a loaded box)
    while time.monotonic() < deadline:
        px = scene_pixels(page)
        if px is not None and sum(1 for r, g, b in px if r > g + 40 and r > b + 40) > len(px) // 100:
            break
        page.wait_for_timeout(500)
    page.evaluate("window.scrollTo(0, 0)")  # the frame screenshots scrolled; the sticky bar belongs on top
    FRACTURE_SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(FRACTURE_SCREENSHOT), full_page=True)
    assert FRACTURE_SCREENSHOT.stat().st_size < FRACTURE_SCREENSHOT_MAX_BYTES

    page.click("#btn-stop")
    page.wait_for_selector('#trial-info[data-state="completed"]')
    page.wait_for_function("() => document.querySelector('#score [data-metric=peak_force_n] .value')?.textContent.endsWith(' N')")
    trial_id = int(page.text_content("#score-trial").split()[1])
    trial = interactive.request("GET", f"/api/trials/{trial_id}")
    assert trial["state"] == "completed" and trial["metrics"]["fracture_detected"] is True
    peak = page.text_content("#score [data-metric=peak_force_n] .value")
    assert peak == f"{trial['metrics']['trainee']['peak_force_n']:.2f} N"
    assert page.text_content("#score [data-metric=time_to_fracture_s] .value").endswith(" s")
    assert "tracking RMSD" in page.text_content("#rig-quality")  # the rig's figure, apart from the score
    page.wait_for_function("() => document.querySelector('#curve-subject').textContent.includes('trainee-1')")
    assert no_horizontal_overflow(page)

    sign_in(page, interactive.token)
    row = page.locator(f'#trial-table tr[data-trial="{trial_id}"]')
    with page.expect_download() as dl:
        row.locator('a[data-format="csv"]').click()
    csv_path = tmp_path / "trial.csv"
    dl.value.save_as(csv_path)
    lines = [line for line in csv_path.read_text().splitlines() if line and not line.startswith("#")]
    header = next(csv.reader(io.StringIO(lines[0])))
    assert {"t", "position_m", "force_n", "phase"} <= set(header)
    assert len(lines) - 1 == trial["sample_count"]
    with page.expect_download() as dl:
        row.locator('a[data-format="zip"]').click()
    zip_path = tmp_path / "trial.zip"
    dl.value.save_as(zip_path)
    with zipfile.ZipFile(zip_path) as archive:
        names = archive.namelist()
    assert {Path(n).suffix for n in names} == {".csv", ".json", ".mcap"}, names
    assert dl.value.suggested_filename == f"sinusim_trial_{trial_id}.zip"
    page.screenshot(path=str(screenshots / "instructor-1280.png"), full_page=True)
    assert console.unexpected() == []
    interactive.request("PUT", "/api/params/task", task, auth=True)


def test_instructor_params_validation_and_delete(narrow: tuple[Any, Console], interactive: Server, screenshots: Path) -> None:
    page, console = narrow
    page.click("#tab-instructor")
    page.fill("#token-input", "not-the-token")
    page.click("#login-form button[type=submit]")
    page.wait_for_selector("#login-error:text('not accepted')")
    sign_in(page, interactive.token)

    operator = interactive.request("GET", "/api/params")["operator"]
    interactive.request("PUT", "/api/params/operator", {**operator, "mode": "profile"}, auth=True)
    page.reload()
    page.wait_for_selector("#btn-interactive:not([hidden])")
    assert "profile" in page.text_content("#push-hint")
    page.click("#btn-interactive")
    page.wait_for_selector("#btn-interactive[hidden]", state="attached")
    assert interactive.request("GET", "/api/params")["operator"]["mode"] == "interactive"
    assert page.is_hidden("#push-hint")
    sign_in(page, interactive.token)

    page.click("#param-tab-tissue")
    form = page.locator('form[data-group="tissue"]')
    assert form.is_visible() and page.is_hidden('form[data-group="controller"]')
    surface = form.locator('[data-path="surface_position_mm"]')
    page.wait_for_function("() => document.querySelector('[data-path=surface_position_mm]').value !== ''")
    new_surface = interactive.request("GET", "/api/params")["tissue"]["surface_position_mm"] + 1.5
    surface.fill(str(new_surface))
    form.locator("button[type=submit]").click()
    page.wait_for_selector('form[data-group="tissue"] .form-msg:text("Applied")')
    assert interactive.request("GET", "/api/params")["tissue"]["surface_position_mm"] == pytest.approx(new_surface)

    surface.fill("-500")
    form.locator("button[type=submit]").click()
    error = form.locator('.field[data-field="surface_position_mm"] .ferror')
    page.wait_for_function("() => document.querySelector('.field[data-field=surface_position_mm] .ferror').textContent !== ''")
    assert "from -50 to 50 mm" in error.text_content(), error.text_content()  # checked here, in the unit shown
    assert "invalid" in (form.locator('.field[data-field="surface_position_mm"]').get_attribute("class") or "")
    assert interactive.request("GET", "/api/params")["tissue"]["surface_position_mm"] == pytest.approx(new_surface)
    page.screenshot(path=str(screenshots / "instructor-768-validation.png"), full_page=True)

    doomed = interactive.request("POST", "/api/trials", {"subject": "to-delete", "condition": "", "notes": ""})
    # The session card follows the station's newest trial: let it fetch this one first, or that fetch can race the
    # delete below and meet a 404 (handled, but logged by the browser).
    page.wait_for_function(f"() => document.querySelector('#trial-info').textContent.startsWith('Trial {doomed['id']} ')")
    page.fill('#filter-form [name="subject"]', "to-delete")
    page.click("#filter-form button[type=submit]")
    row = page.locator(f'#trial-table tr[data-trial="{doomed["id"]}"]')
    row.locator("button:text('Delete')").click()
    page.click("#confirm-ok")
    row.wait_for(state="detached")
    assert interactive.status_of("GET", f"/api/trials/{doomed['id']}") == 404
    assert no_horizontal_overflow(page)
    page.click("#tab-trainee")
    page.wait_for_timeout(300)
    assert no_horizontal_overflow(page)
    assert page.eval_on_selector("#plot-force canvas", "c => c.getBoundingClientRect().right") <= 768
    page.screenshot(path=str(screenshots / "dashboard-768.png"), full_page=True)
    assert console.unexpected() == []


def test_viser_scene_renders_for_a_late_client(browser: Any, interactive: Server, screenshots: Path) -> None:
    url = interactive.request("GET", "/api/health")["viser_url"]
    assert url, "the server started no viser scene"
    context = browser.new_context(viewport={"width": 960, "height": 640})
    page = context.new_page()
    sockets: list[str] = []
    page.on("websocket", lambda ws: sockets.append(ws.url))
    page.goto(url)
    # The plate is sent by the scene server: seeing it proves a late client gets the scene's state.
    page.wait_for_selector("canvas", timeout=30_000)
    deadline = time.monotonic() + 30  # software WebGL on a loaded box takes a while to draw the first frames
    while True:
        px = pixels(page.screenshot(clip={"x": 200, "y": 150, "width": 400, "height": 350}))
        tissue = sum(1 for r, g, b in px if r > g + 40 and r > b + 40)
        if (len(set(px)) > 30 and tissue > len(px) // 50) or time.monotonic() > deadline:
            break
        page.wait_for_timeout(500)
    (screenshots / "viser-scene.png").write_bytes(page.screenshot())
    context.close()
    assert any(s.startswith("ws://127.0.0.1") for s in sockets), sockets
    assert len(set(px)) > 30, "the 3D canvas looks blank"
    assert tissue > len(px) // 50, "no tissue plate visible"


def run_trial(server: Server, subject: str, push_n: float) -> int:
    """Create, start, push and stop one trial through the API; its id."""
    trial = server.request("POST", "/api/trials", {"subject": subject, "condition": "overlay", "notes": ""})
    server.request("POST", f"/api/trials/{trial['id']}/start")
    server.request("POST", "/api/sim/push", {"push_n": push_n})
    deadline = time.monotonic() + FRACTURE_TIMEOUT_MS / 1000
    while server.request("GET", f"/api/trials/{trial['id']}")["sample_count"] < 400 and time.monotonic() < deadline:
        time.sleep(0.2)
    server.request("POST", "/api/sim/push", {"push_n": 0.0})
    server.request("POST", f"/api/trials/{trial['id']}/stop")
    return int(trial["id"])


def test_overlay_presets_and_paper_defaults(wide: tuple[Any, Console], interactive: Server, screenshots: Path) -> None:
    page, console = wide
    ids = [run_trial(interactive, "overlay", 8.0), run_trial(interactive, "overlay", 5.0)]
    sign_in(page, interactive.token)
    page.fill('#filter-form [name="subject"]', "overlay")
    page.click("#filter-form button[type=submit]")
    for trial_id in ids:
        page.locator(f'#trial-table tr[data-trial="{trial_id}"] input[type=checkbox]').check()
    page.wait_for_selector(f'#overlay-ids:text("2 trials: {ids[0]}, {ids[1]}")')
    page.wait_for_selector(f'#plot-ov-force .readout-item:text("trial {ids[1]}")')
    page.wait_for_selector(f'#plot-ov-disp .readout-item:text("trial {ids[0]}")')
    page.screenshot(path=str(screenshots / "overlay-1280.png"), full_page=True)

    tissue = interactive.request("GET", "/api/params")["tissue"]
    page.fill("#preset-name", "browser-preset")
    page.click("#preset-form button[type=submit]")
    page.wait_for_selector('#preset-list li[data-preset="browser-preset"]')
    interactive.request("PUT", "/api/params/tissue", {**tissue, "relaxation_k": tissue["relaxation_k"] + 3}, auth=True)
    page.click('#preset-list li[data-preset="browser-preset"] button:text("Load")')
    page.wait_for_selector('#preset-msg:text("Loaded")')
    assert interactive.request("GET", "/api/params")["tissue"] == tissue
    shown_k = float(f"{tissue['relaxation_k'] * GRAM_FORCE_N:.6g}")  # shown in N/mm
    page.wait_for_function(f"() => Number(document.querySelector('form[data-group=tissue] [data-path=relaxation_k]').value) === {shown_k}")

    page.click("#btn-defaults")
    page.wait_for_selector('#preset-msg:text("paper\'s defaults")', timeout=60_000)
    defaults = interactive.request("GET", "/api/params/defaults")
    assert interactive.request("GET", "/api/params")["tissue"] == defaults["tissue"]
    assert console.unexpected() == []


#: Table 3 scaled by (1.3, 0.7, 1.3, 1.3, 0.7): a trainee 30 % away from the mean arm.
ARM_30 = {"mass_kg": 1.157, "k1_n_per_m": 16.842, "k2_n_per_m": 55.809, "b1_n_s_per_m": 7.28, "b2_n_s_per_m": 9.828}
#: The console's default length. In 20 s the largest relative std came out at 0.8-1.4 % on a fresh server,
#: but 1.9-2.3 % after this module's other tests, against the 2 % bound of "converged".
CALIBRATION_S = 30
#: The largest excitation allowed: the most margin on the 2 % relative-std bound of "converged".
CALIBRATION_N = 2.0
#: A converged estimate (relative std <= 2 %) lands within 5 % of ARM_30; Table 3 is at least 23 % away.
ARM_REL_TOL = 0.05
#: The calibration blocks for the excitation plus identification and design; the lockstep sim stretches it under load.
CALIBRATION_TIMEOUT_MS = 120_000


def test_subject_calibration_from_the_card(wide: tuple[Any, Console], interactive: Server, screenshots: Path) -> None:
    page, console = wide
    operator = interactive.request("GET", "/api/params")["operator"]
    interactive.request("PUT", "/api/params/operator", {**operator, "arm": ARM_30}, auth=True)
    try:
        sign_in(page, interactive.token)
        page.wait_for_function("() => document.querySelector('#arm-source').dataset.source")
        assert "calib-1" not in page.text_content("#arm-source")
        page.fill("#subject-name", "calib-1")
        page.click("#subject-form button[type=submit]")
        item = page.locator('#subject-list li[data-subject="calib-1"]')
        item.wait_for()
        assert item.locator(".cal-status").text_content() == "not calibrated"

        page.fill("#cal-duration", str(CALIBRATION_S))
        page.fill("#cal-amplitude", str(CALIBRATION_N))
        item.locator("button.calibrate").click()
        progress = item.locator(".cal-progress")
        progress.wait_for()
        assert "loosely" in progress.text_content()
        assert item.locator("button.calibrate").is_disabled()
        assert int(progress.get_attribute("data-remaining") or 0) > CALIBRATION_S - 3
        # The trainee's screen, holding the tool: the notice with its progress, and no new trial meanwhile.
        trainee_page = page.context.new_page()
        trainee_page.goto(interactive.base + "/")
        trainee_page.wait_for_selector("#calibration-banner:not([hidden])")
        assert "hold the tool loosely" in trainee_page.text_content("#calibration-banner")
        trainee_page.wait_for_function("() => document.querySelector('#calibration-progress').value > 0")
        assert trainee_page.is_disabled("#btn-start")
        trainee_page.click("h1")
        trainee_page.keyboard.press("Space")
        trainee_page.wait_for_timeout(500)
        assert trainee_page.get_attribute("#trial-info", "data-state") != "running"
        trainee_page.close()
        page.wait_for_function(
            f"() => Number(document.querySelector('#subject-list .cal-progress')?.dataset.remaining) <= {CALIBRATION_S - 3}")
        assert "s left" in progress.text_content()

        progress.wait_for(state="detached", timeout=CALIBRATION_TIMEOUT_MS)
        subject = next(s for s in interactive.request("GET", "/api/subjects")["items"] if s["name"] == "calib-1")
        cal = subject["calibration"]
        assert cal is not None, item.text_content()
        assert cal["converged"] and cal["applied"], cal
        # the card re-renders from its own fetch after the progress bar goes: wait for it, then read
        item.locator('.cal-status[data-converged="true"][data-applied="true"]').wait_for(timeout=10_000)
        assert item.locator("button.calibrate").is_enabled()
        for key, value in ARM_30.items():
            assert cal["arm"][key] == pytest.approx(value, rel=ARM_REL_TOL), (key, cal)
        mass_row = item.locator('.arm-table tr[data-param="mass_kg"]').text_content()
        assert f"{cal['arm']['mass_kg']:.4g}" in mass_row and "kg" in mass_row and "%" in mass_row
        assert cal["detail"] in item.locator(".cal-detail").text_content()
        assert "subject calib-1" in page.text_content("#arm-source")
        controller = interactive.request("GET", "/api/params")["controller"]
        assert controller["arm_source"].startswith("subject calib-1,")
        form = page.locator('form[data-group="controller"]')
        assert form.locator('[data-path="arm_source"]').input_value() == controller["arm_source"]
        page.screenshot(path=str(screenshots / "subjects-calibration-1280.png"), full_page=True)
        assert no_horizontal_overflow(page)
        assert console.unexpected() == []
    finally:
        interactive.request("PUT", "/api/params/operator", {**operator, "arm": operator["arm"]}, auth=True)
