"""A whole training session in a real Chromium against the real ``sinusim serve`` (issue #17).

One module-scoped server, in order: a trainee created in place does two trials with the keyboard alone, each
ending by itself after the fracture and the release; the felt force and the fracture marker are on the plot;
a past trial is reviewed with the replay driving the 3-D scene; an expert's trials set the thresholds, and the
trainee's trials pass and fail against them; the learning curve and the cohort table show it.
"""

from __future__ import annotations

import csv
import io
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.web.conftest import DOCS_IMG, Console, Server, decode_png, pixels, set_operator
from tests.web.test_browser import EXPECTED_ERROR, canvas_png, no_horizontal_overflow, sign_in

pytestmark = pytest.mark.browser

TRAINEE = "Novak"
EXPERT = "Hale"
PUSH_PRESSES = 28  # 7 N in 0.25 N steps: fractures the default floor in ~2 s
TRIAL_END_MS = 40_000
#: The fracture marker's colour on the plots (markers.js) and the felt force's (app.js).
MARKER_RGB = (197, 48, 48)
FELT_RGB = (124, 58, 237)
#: The expert holds on this long after seeing the fracture: slower than the trainee's quick release below, by more
#: than the test's polls of the API can stall on a loaded box (0.43 s seen), yet far quicker than a 4 N/s release.
EXPERT_DELAY_S = 0.5


def open_page(browser: Any, server: Server, width: int, height: int) -> tuple[Any, Any, Console]:
    """The dashboard without the embedded 3-D scene: its software-WebGL client shares the page's renderer
    and can stall it for seconds on a loaded 2-core box (the scene has its own tests, and the replay is
    checked through the API the scene reads)."""
    context = browser.new_context(viewport={"width": width, "height": height}, accept_downloads=True)
    viser_url = server.request("GET", "/api/health")["viser_url"]
    if viser_url:
        context.route(f"{viser_url}/**", lambda route: route.fulfill(status=200, body="<p>3-D scene off in this test</p>",
                                                                      content_type="text/html"))
    page = context.new_page()
    console = Console(page, EXPECTED_ERROR)
    page.goto(server.base + "/")
    page.wait_for_function("() => document.body.dataset.connection === 'online'")
    return context, page, console


@pytest.fixture(scope="module")
def rig(server: Server) -> Server:
    set_operator(server, mode="interactive", push_n=0.0, push_rate_n_per_s=4.0)
    return server


@pytest.fixture()
def wide(browser: Any, rig: Server) -> Iterator[tuple[Any, Console]]:
    context, page, console = open_page(browser, rig, 1440, 900)
    yield page, console
    context.close()


def has_colour(png_data_url: str, rgb: tuple[int, int, int], tol: int = 12) -> int:
    import base64

    data = base64.b64decode(png_data_url.split(",", 1)[1])
    width, height, _, _ = decode_png(data)
    return sum(1 for p in pixels(data) if all(abs(a - b) <= tol for a, b in zip(p, rgb)))


def keyboard_trial(page: Any, server: Server, *, quick_release: bool) -> dict:
    """Space, push with the arrows, wait for the fracture cue, let go with 0: the trial ends by itself."""
    page.click("h1")  # keyboard focus on the page, not in a field
    page.keyboard.press("Space")
    page.wait_for_selector('#trial-info[data-state="running"]')
    trial_id = int(page.text_content("#trial-info").split()[1])
    if quick_release:
        # The 28 presses in one burst (as keydown events on the page): the push steps to 7 N at once, as the
        # expert's does, so the fracture does not come mid-way through the presses and nothing is added after it.
        page.evaluate(f"""() => {{ for (let i = 0; i < {PUSH_PRESSES}; i++)
            document.body.dispatchEvent(new KeyboardEvent("keydown", {{ key: "ArrowUp", bubbles: true }})); }}""")
    else:
        for _ in range(PUSH_PRESSES):
            page.keyboard.press("ArrowUp")
    if quick_release:  # the simulated hand lets go as soon as the floor breaks (the page's cue lags on a busy box)
        deadline = time.monotonic() + TRIAL_END_MS / 1000
        while not any(e["kind"] == "fracture" for e in server.request("GET", f"/api/trials/{trial_id}")["events"]):
            assert time.monotonic() < deadline, "no fracture"
            time.sleep(0.03)
        server.request("POST", "/api/sim/push", {"push_n": 0.0})
    page.wait_for_selector("#fracture-cue:not([hidden])", timeout=TRIAL_END_MS)
    if not quick_release:
        page.wait_for_timeout(300)
    page.keyboard.press("0")
    page.wait_for_selector('#trial-info[data-state="completed"]', timeout=TRIAL_END_MS)
    trial = server.request("GET", f"/api/trials/{trial_id}")
    assert any(e["kind"] == "stopped" and e["detail"].startswith("task done: re") for e in trial["events"]), trial["events"]
    assert not any(e["detail"] == "stopped by request" for e in trial["events"])  # nobody pressed Stop
    page.wait_for_selector('#verdict:not([data-verdict=""])')
    return trial


def api_trial(server: Server, subject: str, *, delay_s: float) -> int:
    """A trial run through the API by a simulated operator who releases ``delay_s`` after the fracture."""
    trial = server.request("POST", "/api/trials", {"subject": subject, "condition": "expert", "notes": ""})
    server.request("POST", f"/api/trials/{trial['id']}/start")
    server.request("POST", "/api/sim/push", {"push_n": 7.0})
    deadline = time.monotonic() + TRIAL_END_MS / 1000
    while time.monotonic() < deadline:
        if any(e["kind"] == "fracture" for e in server.request("GET", f"/api/trials/{trial['id']}")["events"]):
            break
        time.sleep(0.03)
    time.sleep(delay_s)
    server.request("POST", "/api/sim/push", {"push_n": 0.0})
    while server.request("GET", f"/api/trials/{trial['id']}")["state"] == "running" and time.monotonic() < deadline:
        time.sleep(0.1)
    return int(trial["id"])


def test_two_keyboard_trials_end_by_themselves(wide: tuple[Any, Console], rig: Server, screenshots: Path) -> None:
    page, console = wide
    page.wait_for_selector("#task-instructions:text('orbital floor')")
    page.select_option("#session-subject", "__new__")
    page.fill("#new-subject-name", TRAINEE)
    page.keyboard.press("Enter")
    page.wait_for_function(f"() => document.querySelector('#session-subject').value === '{TRAINEE}'")
    page.fill("#session-condition", "day 1")
    page.press("#session-condition", "Tab")

    first = keyboard_trial(page, rig, quick_release=False)
    assert first["subject"] == TRAINEE and first["condition"] == "day 1"
    assert any(s["name"] == TRAINEE for s in rig.request("GET", "/api/subjects")["items"])  # created in place
    trainee = first["metrics"]["trainee"]
    assert trainee["status"] == "complete" and trainee["released"]
    assert page.get_attribute("#phase-steps li[data-step='done']", "data-state") == "now"
    assert "past the floor" in page.text_content("#cue-orbit") or "Not past" in page.text_content("#cue-orbit")
    # The felt (tissue) force is plotted and the fracture instant is marked, in the whole trial's review.
    page.wait_for_selector(f"#review-title:text('trial {first['id']}')")
    assert "felt (tissue) force" in page.text_content("#review-force .readout")
    page.wait_for_timeout(300)
    review_png = canvas_png(page, "#review-force")
    assert has_colour(review_png, MARKER_RGB) > 30, "no fracture marker on the review plot"
    assert has_colour(review_png, FELT_RGB) > 30, "no felt-force curve on the review plot"
    assert "fracture" in page.text_content("#review-phases")
    # The live plots hold the whole trial that just ended (not the idle seconds since), beside the score card.
    page.wait_for_selector(f"#live-plot-held:text('Trial {first['id']}, the whole trial')")
    span = "() => { const x = document.querySelector('#plot-force').plotView.data[0]; return [x[0], x.at(-1)]; }"
    start_s, end_s = page.evaluate(span)
    assert start_s < 0.2 and abs(end_s - first["duration_s"]) < 0.5, (start_s, end_s, first["duration_s"])
    assert page.is_visible("#plot-live") and page.is_hidden("#live-plot-help")
    assert page.text_content("#plot-force .readout-x").startswith("end ")
    page.wait_for_timeout(600)
    assert page.evaluate(span) == [start_s, end_s], "a held trial must not scroll"

    page.keyboard.press("n")  # next trial: same subject and condition, stale state cleared
    page.wait_for_selector('#trial-info[data-state="pending"]')
    assert page.is_hidden("#fracture-cue")
    assert page.text_content("#verdict") == "The score appears when the trial ends."
    assert page.input_value("#session-condition") == "day 1"
    page.click("h1")
    page.keyboard.press("Space")
    page.wait_for_selector('#trial-info[data-state="running"]')
    page.wait_for_selector("#live-plot-held", state="hidden")  # live again at the start
    assert page.is_hidden("#plot-live") and page.is_visible("#live-plot-help")
    for _ in range(PUSH_PRESSES):
        page.keyboard.press("ArrowUp")
    page.wait_for_selector("#fracture-cue:not([hidden])", timeout=TRIAL_END_MS)
    page.wait_for_timeout(250)
    live = canvas_png(page, "#plot-force")
    assert has_colour(live, MARKER_RGB) > 20, "no fracture marker on the live force plot"
    assert has_colour(live, FELT_RGB) > 20, "no felt force on the live force plot"
    page.screenshot(path=str(DOCS_IMG / "session-fracture.png"))
    page.keyboard.press("0")
    page.wait_for_selector('#trial-info[data-state="completed"]', timeout=TRIAL_END_MS)
    second_id = int(page.text_content("#trial-info").split()[1])
    second = rig.request("GET", f"/api/trials/{second_id}")
    assert second["subject"] == TRAINEE and second["condition"] == "day 1" and second_id == first["id"] + 1
    assert any(e["detail"].startswith("task done: re") for e in second["events"])
    page.wait_for_selector(f"#live-plot-held:text('Trial {second_id}, the whole trial')")
    page.click("#plot-live")  # back to the live window before the next start
    page.wait_for_selector("#live-plot-held", state="hidden")
    page.wait_for_function(f"() => document.querySelector('#plot-force').plotView.data[0].at(-1) > {second['duration_s'] + 1}")
    assert no_horizontal_overflow(page)
    assert console.unexpected() == []


def test_review_a_past_trial_with_the_replay(wide: tuple[Any, Console], rig: Server) -> None:
    page, console = wide
    page.select_option("#session-subject", TRAINEE)
    first = min(t["id"] for t in rig.request("GET", f"/api/trials?subject={TRAINEE}")["items"])
    page.wait_for_selector(f"#review-pick option[value='{first}']", state="attached")
    page.select_option("#review-pick", str(first))
    page.wait_for_selector(f"#review-title:text('trial {first}')")
    page.select_option("#review-speed", "2")
    page.click("#review-play")
    page.wait_for_function("() => Number(document.querySelector('#review-scrub').value) > 0.5")
    deadline = time.monotonic() + 10
    while (state := rig.request("GET", "/api/replay")) is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert state is not None and state["trial_id"] == first and state["speed"] == 2.0 and state["t_s"] > 0
    page.click("#review-play")  # pause
    page.eval_on_selector("#review-scrub", """e => { e.value = "3"; e.dispatchEvent(new Event("input"));
                                                  e.dispatchEvent(new Event("change")); }""")
    page.wait_for_function("() => document.querySelector('#review-time').textContent.startsWith('3.00')")
    deadline = time.monotonic() + 10
    while rig.request("GET", "/api/replay")["t_s"] != 3.0 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert rig.request("GET", "/api/replay") == {**state, "t_s": 3.0, "playing": False, "speed": 2.0}
    page.locator("#review-card").scroll_into_view_if_needed()
    page.locator("#review-card").screenshot(path=str(DOCS_IMG / "review.png"))
    page.click("#review-live")
    page.wait_for_selector("#review-msg:text('live rig')")
    assert rig.request("GET", "/api/replay") is None
    assert console.unexpected() == []


def test_pass_and_fail_against_an_expert_then_curve_and_cohort(browser: Any, rig: Server) -> None:
    set_operator(rig, push_rate_n_per_s=40.0)  # a hand that lets go at once
    expert_ids = [api_trial(rig, EXPERT, delay_s=EXPERT_DELAY_S) for _ in range(3)]
    context, page, console = open_page(browser, rig, 1440, 900)  # the trainee's screen
    staff, desk, desk_console = open_page(browser, rig, 1440, 900)  # the instructor's, beside it
    try:
        sign_in(desk, rig.token)
        expert = next(s for s in rig.request("GET", "/api/subjects")["items"] if s["name"] == EXPERT)
        desk.wait_for_selector(f"#expert-list input[data-subject='{expert['id']}']")
        desk.check(f"#expert-list input[data-subject='{expert['id']}']")
        desk.wait_for_selector("#threshold-table tr[data-metric='reaction_time_s'] td:text('expert:')")
        th = {t["key"]: t for t in rig.request("GET", "/api/assessment/thresholds")["items"]}
        assert th["reaction_time_s"]["source"] == "expert" and th["reaction_time_s"]["n"] == 3
        assert {rig.request("GET", f"/api/assessment/trials/{i}")["verdict"] for i in expert_ids} <= {"pass", "fail"}

        page.select_option("#session-subject", TRAINEE)
        page.wait_for_selector("#curve-grid figure[data-metric='reaction_time_s']")
        trainee_id = next(s["id"] for s in rig.request("GET", "/api/subjects")["items"] if s["name"] == TRAINEE)
        judged = rig.request("GET", f"/api/assessment/subjects/{trainee_id}/curve")
        assert [t["verdict"] for t in judged["trials"]] == ["fail", "fail"]  # 4 N/s: a slow release
        third = keyboard_trial(page, rig, quick_release=True)
        assert page.get_attribute("#verdict", "data-verdict") == "pass", page.text_content("#score")
        assert page.get_attribute("#score [data-metric='reaction_time_s']", "data-passed") == "true"
        # A pass is on the safety metrics; the skill metrics outside their range are named with it.
        skill_misses = [m for m in rig.request("GET", f"/api/assessment/trials/{third['id']}")["metrics"] if m["passed"] is False]
        verdict = page.text_content("#verdict")
        assert ("to work on" in verdict) == bool(skill_misses), verdict
        assert third["metrics"]["trainee"]["reaction_time_s"] < th["reaction_time_s"]["upper"]
        page.wait_for_function("() => document.querySelector('#proficiency').textContent.includes('1 of 3')")
        page.wait_for_timeout(500)
        page.screenshot(path=str(DOCS_IMG / "session-pass.png"))
        assert len(page.query_selector_all("#curve-grid figure")) == 9
        curve_png = canvas_png(page, "#curve-grid figure[data-metric='reaction_time_s']")
        assert has_colour(curve_png, (183, 121, 31), tol=20) > 10, "no threshold line on the learning curve"
        # Every threshold stays in view beside the values, however far from them; the readout names the trial.
        for spec in rig.request("GET", "/api/assessment/thresholds")["items"]:
            low, high = page.evaluate("(k) => { const u = document.querySelector(`#curve-grid figure[data-metric='${k}'] "
                                      ".curve-plot`).plotView.plot; return [u.scales.y.min, u.scales.y.max]; }", spec["key"])
            for bound in (spec["lower"], spec["upper"]):
                assert bound is None or low <= bound <= high, (spec["key"], bound, low, high)
        assert page.text_content("#curve-grid figure[data-metric='reaction_time_s'] .readout-x") == "last trial 3:"
        # The readout says the last value and its verdict once, not a "fail -" beside a pass.
        readout = page.inner_text("#curve-grid figure[data-metric='reaction_time_s'] .readout")
        assert "pass" in readout and "fail" not in readout and readout.count(" s") == 1, readout
        steadiness = page.inner_text("#curve-grid figure[data-metric='indentation_rate_cv'] .readout")
        assert re.search(r"value\s+\d+\.\d+\s+(pass|fail)$", steadiness.strip()), steadiness  # no "-" as its unit
        page.locator(".curve-card").screenshot(path=str(DOCS_IMG / "learning-curve.png"))

        desk.click("#tab-instructor")  # re-reads the cohort
        row = desk.locator(f"#cohort-table tr[data-subject='{TRAINEE}']")
        desk.wait_for_function(f"() => document.querySelector(\"#cohort-table tr[data-subject='{TRAINEE}'] td:nth-child(2)\")?.textContent === '3'")
        assert row.locator("td").nth(2).text_content() == "1 / 3"
        desk.click("#cohort-table button[data-sort='trials']")
        desk.click("#cohort-table button[data-sort='trials']")
        assert desk.get_attribute("#cohort-table th:has(button[data-sort='trials'])", "aria-sort") == "descending"
        counts = [int(t) for t in desk.locator("#cohort-table tbody tr td:nth-child(2)").all_text_contents()]
        assert counts == sorted(counts, reverse=True)
        with desk.expect_download() as dl:
            desk.click("#cohort-csv")
        table = list(csv.DictReader(io.StringIO(Path(dl.value.path()).read_text())))
        mine = next(r for r in table if r["subject"] == TRAINEE)
        assert mine["passes"] == "1" and mine["trials"] == "3"
        desk.locator(".cohort-card").screenshot(path=str(DOCS_IMG / "cohort.png"))
        desk.locator(".proficiency-card").screenshot(path=str(DOCS_IMG / "proficiency.png"))
        assert console.unexpected() == [] and desk_console.unexpected() == []
    finally:
        context.close()
        staff.close()
        set_operator(rig, push_rate_n_per_s=4.0)


def test_phone_layout_puts_the_session_and_push_first(browser: Any, rig: Server) -> None:
    context, page, console = open_page(browser, rig, 390, 844)
    try:
        page.select_option("#session-subject", TRAINEE)
        page.wait_for_selector("#curve-grid figure")
        top = {sel: page.eval_on_selector(sel, "e => e.getBoundingClientRect().top")
               for sel in (".session", ".score", ".push", "#plot-force")}
        assert top[".session"] < top[".push"] < top[".score"] < top["#plot-force"], top  # the push under Start/Stop
        assert no_horizontal_overflow(page)
        page.screenshot(path=str(DOCS_IMG / "session-phone.png"))
        assert console.unexpected() == []
    finally:
        context.close()


def test_the_orbit_cue_judges_the_plunge_by_the_score_cards_threshold(wide: tuple[Any, Console], rig: Server) -> None:
    """The live cue agrees with the score card: a plunge within the plunge threshold in force is not called "in the
    orbit" (before, any plunge past 0.05 mm was, in red, next to a PASS); one past it is, in the bad colour."""
    page, console = wide
    rules = rig.request("GET", "/api/assessment/rules")
    page.select_option("#session-subject", "__new__")  # its own subject: the tests above count the trainee's trials
    page.fill("#new-subject-name", "Orbit Cue")
    page.keyboard.press("Enter")
    page.wait_for_function("() => document.querySelector('#session-subject').value === 'Orbit Cue'")
    seen: set[str] = set()
    try:
        for limit_mm in (45.0, 0.06):
            rig.request("PUT", "/api/assessment/rules", {**rules, "manual": {"plunge_depth_mm": {"upper": limit_mm}}}, auth=True)
            trial = keyboard_trial(page, rig, quick_release=False)
            plunge = trial["metrics"]["trainee"]["plunge_depth_mm"]
            cue, level = page.text_content("#cue-orbit"), page.get_attribute("#cue-orbit", "data-level")
            card = rig.request("GET", f"/api/assessment/trials/{trial['id']}")
            verdict = next(m for m in card["metrics"] if m["key"] == "plunge_depth_mm")
            # The finished trial's cue shows the plunge it was scored on.
            if plunge <= 0.05:
                assert "Not past" in cue and level == "ok", cue
            elif plunge <= limit_mm:
                assert f"{plunge:.1f} mm past the floor" in cue, (cue, plunge)
                assert "In the orbit" not in cue and f"within the {limit_mm:.1f} mm limit" in cue and level == "warn", cue
                assert verdict["passed"] is True
                seen.add("within")
            else:
                assert f"{plunge:.1f} mm past the floor" in cue, (cue, plunge)
                assert cue.startswith("In the orbit:") and f"limit {limit_mm:.1f} mm" in cue and level == "bad", cue
                assert verdict["passed"] is False
                seen.add("past")
            page.keyboard.press("n")
            page.wait_for_selector('#trial-info[data-state="pending"]')
    finally:
        rig.request("PUT", "/api/assessment/rules", rules, auth=True)
    assert seen == {"within", "past"}, seen  # the keyboard's push goes past the floor: both sides were shown
    assert console.unexpected() == []
