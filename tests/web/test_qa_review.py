"""The QA review's findings (keyboard, errors for people, one number per metric, phone and long names) in a real
Chromium against the real ``sinusim serve``.

One module-scoped server: the keyboard test runs a trial, the instructor tests use the trials it leaves.
The pages open with the 3-D scene stubbed out (software WebGL slows everything on a 2-core box).
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from typing import Any

import pytest

from sinusim.controller.paper import GRAM_FORCE_N
from tests.web.conftest import Console, Server, set_operator

pytestmark = pytest.mark.browser

#: The expected 4xx responses (the tests provoke some on purpose).
EXPECTED_ERROR = re.compile(r"Failed to load resource: the server responded with a status of (401|404|409|422)")
#: Words of a raw, technical error that must never reach people.
RAW = re.compile(r"body\.|Value error|Method Not Allowed|\b4\d\d:|Input should|_mm_min|String should")
FRACTURE_TIMEOUT_S = 30


def open_page(browser: Any, server: Server, width: int = 1280, height: int = 800,
              on_request: Any = None) -> tuple[Any, Any, Console]:
    context = browser.new_context(viewport={"width": width, "height": height})
    if on_request is not None:
        context.on("request", on_request)
    viser_url = server.request("GET", "/api/health")["viser_url"]
    if viser_url:
        context.route(f"{viser_url}/**", lambda route: route.fulfill(status=200, body="<p>3-D scene stub</p>",
                                                                      content_type="text/html"))
    # Records that the scene's loading note was shown before the frame loaded (L12).
    context.add_init_script("""document.addEventListener('DOMContentLoaded', () => {
        const note = document.querySelector('#scene-loading');
        if (!note) return;  // the scene's own frame
        new MutationObserver(() => { if (!note.hidden) window.__sceneLoadingShown = true; })
          .observe(note, { attributes: true, attributeFilter: ['hidden'] });
    });""")
    page = context.new_page()
    console = Console(page, EXPECTED_ERROR)
    page.goto(server.base + "/")
    page.wait_for_function("() => document.body.dataset.connection === 'online'")
    page.wait_for_selector("#trial-info:not(:text('Connecting'))")
    return context, page, console


@pytest.fixture()
def wide(browser: Any, rig: Server) -> Iterator[tuple[Any, Console]]:
    context, page, console = open_page(browser, rig)
    yield page, console
    context.close()


def sign_in(page: Any, token: str) -> None:
    page.click("#tab-instructor")
    page.fill("#token-input", token)
    page.press("#token-input", "Enter")
    page.wait_for_selector("#instructor-body:not([hidden])")
    page.wait_for_function("() => document.querySelector('form[data-group=tissue] [data-path=surface_position_mm]')?.value !== ''")


def server_push(server: Server) -> float:
    return float(server.request("GET", "/api/sim/push")["push_n"])


def trial_state(server: Server) -> dict[str, Any] | None:
    return server.request("GET", "/api/state")["trial"]


def fractured_trial(server: Server, subject: str) -> int:
    """A trial through the API: pushed until the floor breaks and a while after, then stopped."""
    trial = server.request("POST", "/api/trials", {"subject": subject, "condition": "", "notes": ""})
    server.request("POST", f"/api/trials/{trial['id']}/start")
    server.request("POST", "/api/sim/push", {"push_n": 8.0})
    deadline = time.monotonic() + FRACTURE_TIMEOUT_S
    while not any(e["kind"] == "fracture" for e in server.request("GET", f"/api/trials/{trial['id']}")["events"]):
        assert time.monotonic() < deadline, "no fracture"
        time.sleep(0.05)
    time.sleep(0.8)  # past the rig metric's 300 ms window: the trainee's plunge keeps growing
    server.request("POST", "/api/sim/push", {"push_n": 0.0})
    server.request("POST", f"/api/trials/{trial['id']}/stop")
    return int(trial["id"])


# -- H2, H3, L7, L8, L10, L12: keys belong to the focused control ---------------------------------------------


def test_keys_of_a_focused_control_stay_with_it(wide: tuple[Any, Console], rig: Server) -> None:
    page, console = wide
    posts: list[str] = []
    page.on("request", lambda r: posts.append(r.url) if r.method == "POST" and r.url.endswith("/api/trials") else None)
    page.click("h1")  # nothing focused: Space is the Start/Stop shortcut
    page.keyboard.press("Space")
    page.wait_for_selector('#trial-info[data-state="running"]')
    trial_id = trial_state(rig)["id"]
    for _ in range(6):
        page.keyboard.press("ArrowUp")
    page.wait_for_function("() => Number(document.querySelector('#push').value) === 1.5")
    # L7: the badge speaks the stepper's words.
    steps = page.locator("#phase-steps li").all_text_contents()
    page.wait_for_function("() => document.querySelector('#phase-badge').dataset.step !== undefined")
    assert page.text_content("#phase-badge") in steps

    # H2: the plot's own keys (+, 0, the arrows) zoom and move its cursor; the push stays.
    page.focus("#plot-force")
    for key in ("+", "0", "ArrowUp", "ArrowDown", "-", "0"):
        page.keyboard.press(key)
    page.wait_for_timeout(300)
    assert float(page.input_value("#push")) == 1.5
    assert server_push(rig) == pytest.approx(1.5)

    # H3: Space on Pause pauses the plots, and the trial goes on.
    pause = page.locator("#live-plot-controls .plot-pause")
    pause.focus()
    page.keyboard.press("Space")
    page.wait_for_selector("#live-plot-controls .plot-pause[aria-pressed='true']")
    assert trial_state(rig)["state"] == "running"
    page.keyboard.press("Space")  # and resumes them
    page.wait_for_selector("#live-plot-controls .plot-pause[aria-pressed='false']")

    # H3: Space on Abort aborts (not "completed" through the Stop shortcut).
    page.focus("#btn-abort")
    page.keyboard.press("Space")
    page.wait_for_selector('#trial-info[data-state="aborted"]')
    assert rig.request("GET", f"/api/trials/{trial_id}")["state"] == "aborted"
    rig.request("POST", "/api/sim/push", {"push_n": 0.0})

    # H3: Space on a checkbox ticks it and starts nothing.
    before = page.is_checked("#sound-toggle")
    page.focus("#sound-toggle")
    page.keyboard.press("Space")
    assert page.is_checked("#sound-toggle") != before
    page.wait_for_timeout(300)
    assert trial_state(rig)["id"] == trial_id and len(posts) == 1, posts

    # L10: Space never does what the disabled Start button could not.
    page.click("h1")
    page.evaluate("() => { document.querySelector('#btn-start').disabled = true; }")
    page.keyboard.press("Space")
    page.wait_for_timeout(300)
    assert len(posts) == 1, posts

    # L12: the scene said it was loading until its frame loaded.
    page.wait_for_selector("#scene-frame:not([hidden])")
    page.wait_for_selector("#scene-loading", state="hidden")
    assert page.evaluate("window.__sceneLoadingShown === true")
    assert page.text_content("#scene-loading") == "Loading the 3-D scene…"
    # L10: the offline banner's reason is a sentence.
    page.evaluate("async () => (await import('/static/connection.js')).setOffline('the connection to the rig server was lost')")
    assert "rig. The connection to the rig server was lost." in " ".join(page.text_content("#offline-banner").split())
    assert console.unexpected() == []


def test_profile_mode_turns_the_push_off_with_a_reason(wide: tuple[Any, Console], rig: Server) -> None:
    page, console = wide
    set_operator(rig, mode="profile")
    try:
        page.wait_for_selector("#push:disabled")
        assert page.is_visible("#push-hint") and "profile" in page.text_content("#push-hint")
        shown = page.text_content("#push-value")
        page.click("h1")
        for _ in range(4):
            page.keyboard.press("ArrowUp")
        page.wait_for_timeout(200)
        assert page.text_content("#push-value") == shown == f"{server_push(rig):.2f} N"
    finally:
        set_operator(rig, mode="interactive", push_n=0.0)
    page.wait_for_selector("#push:enabled")
    assert console.unexpected() == []


# -- M1, M2, M3, M8, L1, L2: parameter forms -------------------------------------------------------------------


def test_parameter_errors_in_the_unit_shown(wide: tuple[Any, Console], rig: Server) -> None:
    page, console = wide
    puts: list[str] = []
    page.on("request", lambda r: puts.append(r.url) if r.method == "PUT" else None)
    sign_in(page, rig.token)
    assert page.evaluate("document.activeElement.id") == "btn-signout", "M10: focus stays in the instructor view"
    tissue = rig.request("GET", "/api/params")["tissue"]
    form = page.locator('form[data-group="tissue"]')
    k = form.locator('[data-path="relaxation_k"]')
    k_error = form.locator('.field[data-field="relaxation_k"] .ferror')
    apply = form.locator("button[type=submit]")
    try:
        # M1: a range error in N/mm, checked before anything is sent.
        k.fill("500")
        apply.click()
        page.wait_for_function("() => document.querySelector('.field[data-field=relaxation_k] .ferror').textContent !== ''")
        assert "at most 98.07 N/mm" in k_error.text_content(), k_error.text_content()
        assert "error" in (form.locator(".form-msg").get_attribute("class") or "")
        assert puts == []
        # M3: empty is "required", not 0.
        k.fill("")
        apply.click()
        assert k_error.text_content().startswith("Required"), k_error.text_content()
        assert puts == []
        # M2: a decimal comma is a decimal point.
        k.fill("0,5")
        apply.click()
        page.wait_for_selector('form[data-group="tissue"] .form-msg:text("Applied")')
        assert rig.request("GET", "/api/params")["tissue"]["relaxation_k"] == pytest.approx(0.5 / GRAM_FORCE_N)
        # M3: the cross-field rule next to both fields, in their labels, as an error.
        form.locator("details.expert summary").click()
        form.locator('[data-path="rate_min_mm_min"]').fill("700")
        form.locator('[data-path="rate_max_mm_min"]').fill("600")
        apply.click()
        for name in ("rate_min_mm_min", "rate_max_mm_min"):
            text = form.locator(f'.field[data-field="{name}"] .ferror').text_content()
            assert "“Slowest push speed modelled” must be below “Fastest push speed modelled”" in text, text
        form.locator('[data-path="rate_min_mm_min"]').fill(str(tissue["rate_min_mm_min"]))
        form.locator('[data-path="rate_max_mm_min"]').fill(str(tissue["rate_max_mm_min"]))
        # L2: no made-up preview for an empty coefficient.
        poly = form.locator('.field[data-field="fracture_force_coeffs_gf"]')
        assert "N" in poly.locator(".fpreview").text_content()
        poly.locator('[data-path="fracture_force_coeffs_gf.2"]').fill("")
        assert poly.locator(".fpreview").text_content() == ""
        # The server's own words become people's words too (a bound converted to the unit shown).
        texts = page.evaluate("""async () => { const api = await import('/static/api.js');
            return [api.humanMsg('Input should be less than or equal to 10000', { factor: 0.00980665, unit: 'N/mm' }),
                    api.errorText(new api.ApiError(405, 'Method Not Allowed')),
                    api.errorText(new api.ApiError(422, [{ loc: ['body', 'duration_s'], msg: 'Input should be greater than or equal to 20' }]),
                                  { duration_s: 'Duration' })]; }""")
        assert texts[0] == "must be at most 98.07 N/mm"
        assert not RAW.search(texts[1]) and texts[1], texts[1]
        assert texts[2] == "Duration: must be at least 20.", texts[2]
    finally:
        rig.request("PUT", "/api/params/tissue", tissue, auth=True)

    # M8: a choice has no unit; L1: group names and descriptions for people.
    page.click("#param-tab-controller")
    formulation = page.locator('form[data-group="controller"] .field[data-field="formulation"]')
    assert formulation.locator(".funit").count() == 0
    assert formulation.locator(".fmeta").count() == 0, formulation.locator(".fmeta").all_text_contents()
    assert not [t for t in page.locator(".fdesc").all_text_contents() if "`" in t]
    page.click("#param-tab-virtual_tool")
    assert page.text_content('form[data-group="virtual_tool"] button[type=submit]') == "Apply virtual tool"
    assert console.unexpected() == []


# -- M3, M4, M6: presets, subjects, calibration and proficiency -----------------------------------------------


def test_other_forms_say_what_is_wrong_and_long_names_wrap(browser: Any, rig: Server) -> None:
    context, page, console = open_page(browser, rig, 1280, 800)
    sent: list[str] = []
    page.on("request", lambda r: sent.append(f"{r.method} {r.url}") if r.method in ("PUT", "POST") else None)
    try:
        sign_in(page, rig.token)
        # Presets: blank and bad names are refused here, with the rule.
        page.fill("#preset-name", "   ")
        page.click("#preset-form button[type=submit]")
        assert "Type a name" in page.text_content("#preset-msg")
        page.fill("#preset-name", "bad/name")
        page.click("#preset-form button[type=submit]")
        assert "letters, digits, spaces" in page.text_content("#preset-msg")
        assert "error" in (page.get_attribute("#preset-msg", "class") or "")
        assert not [s for s in sent if "/api/presets" in s], sent
        long_name = "x" * 100
        page.fill("#preset-name", long_name)
        page.click("#preset-form button[type=submit]")
        page.wait_for_selector(f'#preset-list li[data-preset="{long_name}"]')
        # Subjects: blank, and a name that exists.
        page.fill("#subject-name", "  ")
        page.click("#subject-form button[type=submit]")
        assert page.text_content("#subject-msg") == "Type the subject's name."
        page.fill("#subject-name", "Dana")
        page.click("#subject-form button[type=submit]")
        page.wait_for_selector('#subject-list li[data-subject="Dana"]')
        page.fill("#subject-name", "Dana")
        page.click("#subject-form button[type=submit]")
        page.wait_for_selector("#subject-msg:text('already exists')")
        long_subject = "Y" * 150
        page.fill("#subject-name", long_subject)
        page.click("#subject-form button[type=submit]")
        page.wait_for_selector(f'#subject-list li[data-subject="{long_subject}"]')
        # Calibration: the form's limits before anything is sent.
        calls = len(sent)
        page.fill("#cal-duration", "5")
        page.fill("#cal-amplitude", "")
        page.click('#subject-list li[data-subject="Dana"] button.calibrate')
        line = page.locator('#subject-list li[data-subject="Dana"] .subject-error')
        assert "Duration: must be from 20 to 120 s" in line.text_content() and "Amplitude: required" in line.text_content()
        assert len(sent) == calls, sent[calls:]
        page.fill("#cal-duration", "30")
        page.fill("#cal-amplitude", "2")

        # Proficiency: a lower-is-better metric says why it has no lowest value; impossible values are refused.
        plunge = page.locator("#threshold-table tr[data-metric='plunge_depth_mm']")
        plunge.wait_for()
        assert plunge.locator(".man-lo").is_disabled() and "Lower is better" in plunge.locator(".man-note").inner_text()
        plunge.locator(".man-hi").fill("-5")
        band = page.locator("#threshold-table tr[data-metric='fracture_force_n']")
        band.locator(".man-lo").fill("6")
        band.locator(".man-hi").fill("5")
        page.fill("#rule-k", "")
        page.click("#rules-form button[type=submit]")
        msg = page.text_content("#prof-msg")
        assert msg.startswith("Not saved.") and "k of median + k MAD: required" in msg, msg
        assert "must be at least 0" in plunge.locator(".man-error").text_content()
        assert "must not be above" in band.locator(".man-error").text_content()
        assert len(sent) == calls, sent[calls:]
        assert rig.request("GET", "/api/assessment/thresholds")["rules"]["manual"] == {}
        for text in [page.text_content(s) for s in ("#prof-msg", "#subject-msg", "#preset-msg")] + [line.text_content()]:
            assert not RAW.search(text), text

        # M4: long names wrap; the page is never wider than the screen, on a desktop or a phone.
        assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
        page.set_viewport_size({"width": 390, "height": 844})
        page.wait_for_timeout(300)
        assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth"), page.evaluate(
            "document.documentElement.scrollWidth")
        page.click("#tab-trainee")
        page.select_option("#session-subject", long_subject)
        page.wait_for_timeout(200)
        assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
        # M5: on a phone the push is right under Start/Stop, before the score card.
        top = {sel: page.eval_on_selector(sel, "e => e.getBoundingClientRect().top + window.scrollY")
               for sel in (".session", ".push", ".score")}
        assert top[".session"] < top[".push"] < top[".score"], top
        assert console.unexpected() == []
    finally:
        context.close()
        rig.request("DELETE", f"/api/presets/{'x' * 100}", auth=True)


# -- H1, M10, L3, L4, L5, L6, L11, L8, L9, L13: the trials table and the score card --------------------------------


def test_trials_table_shows_the_scored_plunge_and_keeps_focus(browser: Any, rig: Server) -> None:
    ids = [fractured_trial(rig, "Ruiz") for _ in range(2)]
    pending = rig.request("POST", "/api/trials", {"subject": "Ruiz", "condition": "", "notes": ""})["id"]
    stations: list[float] = []
    context, page, console = open_page(browser, rig, 1280, 800, on_request=lambda r: stations.append(time.monotonic())
                                       if r.url.endswith("/api/stations") else None)
    try:
        # L9: the trainee's card before any threshold exists; L8: what the ⚠ means, in text; L13: a reviewed trial.
        page.select_option("#review-pick", str(ids[0]))
        page.wait_for_selector(f"#score-trial[data-trial='{ids[0]}']")
        assert "reviewed" in page.text_content("#score-trial")
        assert page.text_content("#verdict") == "Not assessed yet: your instructor has not set pass thresholds."
        assert page.is_visible("#score-legend") and "safety" in page.text_content("#score-legend")

        sign_in(page, rig.token)
        page.fill('#filter-form [name="subject"]', "Ruiz")
        page.click("#filter-form button[type=submit]")
        page.wait_for_selector(f'#trial-table tr[data-trial="{pending}"]')
        # H1: the plunge the trainee was scored on, under the score card's name.
        assert "Plunge past the fracture" in page.text_content('#trial-table th[data-col="plunge"]')
        for trial_id in ids:
            metrics = rig.request("GET", f"/api/trials/{trial_id}")["metrics"]
            shown = page.text_content(f'#trial-table tr[data-trial="{trial_id}"] td[data-col="plunge"]')
            assert shown == f"{metrics['trainee']['plunge_depth_mm']:.1f}", (shown, metrics["plunge_depth_mm"])
        assert "from start" in page.text_content('#trial-table th[data-col="ttf"]')
        # H1 + M10: sorted by the value shown, and the header keeps the keyboard focus.
        header = page.locator('#trial-table button.sort[data-sort="trainee_plunge_depth_mm"]')
        header.focus()
        page.keyboard.press("Enter")
        page.wait_for_selector('#trial-table th[data-col="plunge"][aria-sort="descending"]')
        assert page.evaluate("document.activeElement.dataset.sort") == "trainee_plunge_depth_mm"
        values = [float(v) for v in page.locator('#trial-table td[data-col="plunge"]').all_text_contents() if v != "–"]
        assert values == sorted(values, reverse=True) and len(values) == 2
        # L5: no export of a trial without samples.
        assert page.locator(f'#trial-table tr[data-trial="{pending}"] a[data-format]').count() == 0
        assert "no samples" in page.text_content(f'#trial-table tr[data-trial="{pending}"] td.actions')
        # L6: at 1280 the actions stay in view.
        right = page.eval_on_selector(f'#trial-table tr[data-trial="{ids[0]}"] button[data-review-trial]',
                                      "b => b.getBoundingClientRect().right")
        assert right <= page.eval_on_selector("#trial-table", "t => t.closest('.table-wrap').getBoundingClientRect().right")
        # L3: "Per page" applies at once.
        for _ in range(10):
            rig.request("POST", "/api/trials", {"subject": "Ruiz", "condition": "", "notes": ""})
        page.select_option('#filter-form [name="limit"]', "10")
        page.wait_for_function("() => document.querySelectorAll('#trial-table tbody tr').length === 10")
        page.select_option('#filter-form [name="limit"]', "25")
        page.wait_for_function("() => document.querySelectorAll('#trial-table tbody tr').length === 13")
        # L4: the deletion's confirmation stays.
        page.locator(f'#trial-table tr[data-trial="{pending}"] button:text("Delete")').click()
        page.click("#confirm-ok")
        page.wait_for_selector(f'#trial-table tr[data-trial="{pending}"]', state="detached")
        page.wait_for_timeout(300)
        assert page.text_content("#table-status") == f"Deleted trial {pending}."
        # L11: one poll of the stations at a time (the card was polled twice per period).
        deadline = time.monotonic() + 4
        while len(stations) < 3 and time.monotonic() < deadline:
            page.wait_for_timeout(200)
        gaps = [b - a for a, b in zip(stations, stations[1:])]
        assert len(stations) >= 2 and all(g > 1.0 for g in gaps), gaps
        assert console.unexpected() == []
    finally:
        context.close()
