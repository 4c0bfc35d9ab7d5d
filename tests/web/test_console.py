"""Issue #18 in a real Chromium against the real ``sinusim serve``: a page that stays true, labels, plots, a11y.

One module-scoped server (restartable): the sync tests first, then the instructor console, the
overlay and the exports, the accessibility checks, and last the kill and restart of the server.
Pages open with the 3-D scene switched off (software WebGL slows everything) except where the
scene is the subject.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.web.conftest import DOCS_IMG, REPO, Console, Server, ServeProcess, scene_pixels

pytestmark = pytest.mark.browser

AXE = REPO / "tests" / "web" / "vendor" / "axe-core" / "axe.min.js"
#: Screenshots kept in docs/img stay below this size.
DOCS_MAX_BYTES = 400_000
SCENE_OFF = "localStorage.setItem('sinusim.scene', 'off')"
#: Records every text a canvas draws with its box in CSS pixels of the page, for the overlap checks.
CANVAS_TEXT_HOOK = """
(() => {
  const proto = CanvasRenderingContext2D.prototype;
  const fill = proto.fillText;
  const clear = proto.clearRect;
  window.__canvasText = [];
  proto.clearRect = function (x, y, w, h) {  // a whole-canvas clear starts a new frame: forget the old texts
    if (x <= 0 && y <= 0 && w >= this.canvas.width && h >= this.canvas.height) {
      window.__canvasText = window.__canvasText.filter((t) => t.canvas !== this.canvas);
    }
    return clear.call(this, x, y, w, h);
  };
  proto.fillText = function (text, x, y, maxWidth) {
    try {
      const m = this.measureText(text);
      const t = this.getTransform();
      const xs = [x - m.actualBoundingBoxLeft, x + m.actualBoundingBoxRight];
      const ys = [y - m.actualBoundingBoxAscent, y + m.actualBoundingBoxDescent];
      const pts = xs.flatMap((px) => ys.map((py) => [t.a * px + t.c * py + t.e, t.b * px + t.d * py + t.f]));
      window.__canvasText.push({ canvas: this.canvas, text: String(text),
        x0: Math.min(...pts.map((p) => p[0])), x1: Math.max(...pts.map((p) => p[0])),
        y0: Math.min(...pts.map((p) => p[1])), y1: Math.max(...pts.map((p) => p[1])) });
    } catch (e) { /* measuring must never break drawing */ }
    return fill.call(this, text, x, y, maxWidth);
  };
})();
"""
#: Page boxes of the texts of the frame each canvas inside ``root`` shows now.
CANVAS_BOXES_JS = """
(root) => {
  const out = [];
  for (const canvas of root.querySelectorAll('canvas')) {
    const r = canvas.getBoundingClientRect();
    const sx = r.width / canvas.width, sy = r.height / canvas.height;
    for (const t of window.__canvasText.filter((t) => t.canvas === canvas)) out.push({ text: t.text, x0: r.left + t.x0 * sx, x1: r.left + t.x1 * sx,
      y0: r.top + t.y0 * sy, y1: r.top + t.y1 * sy, canvas: [r.left, r.top, r.right, r.bottom] });
  }
  return out;
}
"""


#: The expected 4xx responses and, around a restart, the offline errors.
EXPECTED_ERROR = re.compile(r"Failed to load resource|ERR_CONNECTION_REFUSED|WebSocket connection")



def choose_subject(page: Any, name: str) -> None:
    """Pick ``name`` in the session card's subject list, creating it in place (issue #17's picker)."""
    page.select_option("#session-subject", "__new__")
    page.fill("#new-subject-name", name)
    page.click("#btn-add-subject")
    page.wait_for_function(f"() => document.querySelector('#session-subject').value === '{name}'")

def open_page(browser: Any, server: Server, *, width: int = 1440, height: int = 900, scene: bool = False,
              hook: bool = False) -> tuple[Any, Any, Console]:
    context = browser.new_context(viewport={"width": width, "height": height}, accept_downloads=True)
    if not scene:
        context.add_init_script(SCENE_OFF)
    if hook:
        context.add_init_script(CANVAS_TEXT_HOOK)
    page = context.new_page()
    console = Console(page, EXPECTED_ERROR)
    page.goto(server.base + "/")
    page.wait_for_function("() => document.body.dataset.connection === 'online'")
    page.wait_for_selector("#trial-info:not(:text('Connecting'))")
    return context, page, console


def sign_in(page: Any, token: str) -> None:
    page.click("#tab-instructor")
    if page.is_visible("#login-form"):
        page.fill("#token-input", token)
        page.click("#login-form button[type=submit]")
    page.wait_for_selector("#instructor-body:not([hidden])")
    page.wait_for_function("() => document.querySelector('form[data-group=tissue] [data-path=surface_position_mm]')?.value !== ''")


def push_value(page: Any) -> float:
    return float(page.input_value("#push"))


def press(page: Any, key: str, times: int) -> None:
    page.click("h1")  # focus outside the fields, so the arrow keys drive the push
    for _ in range(times):
        page.keyboard.press(key)


@pytest.fixture()
def wide(browser: Any, rig: Server) -> Iterator[tuple[Any, Console]]:
    context, page, console = open_page(browser, rig)
    yield page, console
    context.close()


def test_reload_and_two_tabs_show_the_servers_push_and_trial(browser: Any, rig: Server) -> None:
    ctx_a, a, console_a = open_page(browser, rig)
    ctx_b, b, console_b = open_page(browser, rig, width=1024, height=768)
    try:
        press(a, "ArrowUp", 12)
        b.wait_for_function("() => Number(document.querySelector('#push').value) === 3")
        assert b.text_content("#push-value") == "3.00 N"
        a.reload()
        a.wait_for_function("() => document.body.dataset.connection === 'online'")
        a.wait_for_function("() => Number(document.querySelector('#push').value) === 3")
        press(a, "ArrowUp", 1)  # the issue: after a reload the next press dropped the push to 0.25 N
        b.wait_for_function("() => Number(document.querySelector('#push').value) === 3.25")
        assert rig.request("GET", "/api/sim/push") == {"push_n": 3.25}

        choose_subject(a, "Okafor")
        a.click("#btn-next")
        b.wait_for_selector('#trial-info[data-state="pending"]')
        assert "Okafor" in b.text_content("#trial-info") and b.is_enabled("#btn-start")
        b.click("#btn-start")
        a.wait_for_selector('#trial-info[data-state="running"]')
        assert a.is_enabled("#btn-stop") and a.is_disabled("#btn-start") and a.is_disabled("#btn-next")
        a.reload()
        a.wait_for_selector('#trial-info[data-state="running"]')
        assert a.is_enabled("#btn-stop")
        a.click("#btn-stop")
        b.wait_for_selector('#trial-info[data-state="completed"]')
        b.wait_for_function("() => Number(document.querySelector('#push').value) === 0")  # the server released it
        b.wait_for_function("() => document.querySelector('#score [data-metric=peak_force_n] .value')?.textContent.endsWith(' N')")
        assert console_a.unexpected() == [] and console_b.unexpected() == []
    finally:
        ctx_a.close()
        ctx_b.close()


def overlaps(a: dict[str, float], b: dict[str, float], slack: float = 0.5) -> bool:
    return a["x0"] < b["x1"] - slack and b["x0"] < a["x1"] - slack and a["y0"] < b["y1"] - slack and b["y0"] < a["y1"] - slack


def dom_boxes(page: Any, selector: str) -> list[dict[str, Any]]:
    return list(page.eval_on_selector_all(selector, """els => els.filter((e) => e.offsetParent !== null).map((e) => {
        const r = e.getBoundingClientRect();
        return { text: e.textContent.trim().slice(0, 40), x0: r.left, x1: r.right, y0: r.top, y1: r.bottom };
    })"""))


@pytest.mark.parametrize(("width", "height"), [(1440, 900), (1024, 768), (390, 844)])
def test_plot_and_form_labels_do_not_overlap(browser: Any, rig: Server, width: int, height: int) -> None:
    context, page, console = open_page(browser, rig, width=width, height=height, hook=True)
    try:
        rig.request("POST", "/api/sim/push", {"push_n": 0.0})
        page.wait_for_timeout(700)  # a few redraws at 30 fps
        for plot in ("#plot-force", "#plot-disp", "#plot-fd"):
            root = page.query_selector(plot)
            texts = page.evaluate(CANVAS_BOXES_JS, root)
            assert len(texts) >= 6, f"{plot}: too few canvas texts drawn: {texts}"
            for i, t in enumerate(texts):
                left, top, right, bottom = t["canvas"]
                assert t["x0"] >= left - 1 and t["x1"] <= right + 1 and t["y0"] >= top - 1 and t["y1"] <= bottom + 1, (plot, t)
                for u in texts[i + 1:]:
                    assert not overlaps(t, u), f"{plot}: {t['text']!r} overlaps {u['text']!r}"
            legend = dom_boxes(page, f"{plot} .readout-item")
            canvas = texts[0]["canvas"]
            assert legend and all(item["y0"] >= canvas[3] - 1 for item in legend), f"{plot}: legend over the plot"
            for i, item in enumerate(legend):
                assert all(not overlaps(item, other) for other in legend[i + 1:]), (plot, item)

        sign_in(page, rig.token)
        form = page.locator('form[data-group="tissue"]')
        form.locator("details.expert summary").click()
        names = dom_boxes(page, 'form[data-group="tissue"] .flabel')
        inputs = dom_boxes(page, 'form[data-group="tissue"] [data-path]')
        texts = dom_boxes(page, 'form[data-group="tissue"] .fdesc, form[data-group="tissue"] .fpaper, form[data-group="tissue"] .fpreview')
        assert any("Slowest push speed" in n["text"] for n in names) and any("Fastest push speed" in n["text"] for n in names)
        boxes = names + inputs + texts
        for i, box in enumerate(boxes):
            for other in boxes[i + 1:]:
                assert not overlaps(box, other, slack=1.0), f"{box['text']!r} overlaps {other['text']!r}"
        assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth"), "the page scrolls sideways"
        assert console.unexpected() == []
    finally:
        context.close()


def test_plots_have_fixed_ranges_pause_zoom_and_a_readout(wide: tuple[Any, Console], rig: Server) -> None:
    page, console = wide
    rig.request("POST", "/api/sim/push", {"push_n": 0.0})
    page.wait_for_timeout(1500)
    scale = "([sel, key]) => { const u = document.querySelector(sel).plotView.plot; return [u.scales[key].min, u.scales[key].max]; }"
    low, high = page.evaluate(scale, ["#plot-force", "y"])
    assert low <= -2 and high >= 8, "at rest the force axis must keep its default range, not zoom into the noise"
    assert page.evaluate(scale, ["#plot-disp", "y"])[1] >= 20
    readout = page.text_content("#plot-force .readout")
    assert "now" in readout and "operator force" in readout and " N" in readout

    page.click("#live-plot-controls .plot-pause")
    assert page.get_attribute("#live-plot-controls .plot-pause", "aria-pressed") == "true"
    frozen = page.evaluate("() => document.querySelector('#plot-force').plotView.data[0].at(-1)")
    page.wait_for_timeout(600)
    assert page.evaluate("() => document.querySelector('#plot-force').plotView.data[0].at(-1)") == frozen
    page.click("#live-plot-controls .plot-pause")
    page.wait_for_function(f"() => document.querySelector('#plot-force').plotView.data[0].at(-1) > {frozen}")

    box = page.query_selector("#plot-force .u-over").bounding_box()
    page.mouse.move(box["x"] + box["width"] * 0.3, box["y"] + box["height"] / 2)
    page.wait_for_function("() => document.querySelector('#plot-force .readout-x').textContent.startsWith('at ')")
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.6, box["y"] + box["height"] / 2, steps=5)
    page.mouse.up()
    page.wait_for_function("() => document.querySelector('#plot-force').plotView.zoomed")
    assert page.get_attribute("#live-plot-controls .plot-pause", "aria-pressed") == "true", "zooming pauses"
    page.click("#live-plot-controls .plot-reset")
    page.wait_for_function("() => !document.querySelector('#plot-force').plotView.zoomed")

    page.focus("#plot-disp")
    page.keyboard.press("ArrowRight")
    page.wait_for_function("() => document.querySelector('#plot-disp .readout-x').textContent.startsWith('at ')")
    page.keyboard.press("+")
    assert page.evaluate("() => document.querySelector('#plot-disp').plotView.zoomed")
    page.keyboard.press("0")
    assert not page.evaluate("() => document.querySelector('#plot-disp').plotView.zoomed")
    assert console.unexpected() == []


def test_phase_and_fracture_labels_sit_inside_their_band_and_plot(wide: tuple[Any, Console]) -> None:
    """The labels were drawn with the alignment uPlot's axes left on the canvas (right): "approach" was cut off at
    the plot's left edge and each phase's name stood in the phase before it."""
    page, _ = wide
    drawn = page.evaluate("""async () => {
        const { markersPlugin } = await import("/static/markers.js");
        const ctx = document.createElement("canvas").getContext("2d");
        const calls = [];
        const fill = ctx.fillText.bind(ctx);
        ctx.fillText = (text, x, y) => { calls.push({ text, x, width: ctx.measureText(text).width, align: ctx.textAlign }); fill(text, x, y); };
        ctx.textAlign = "right";
        const u = { ctx, bbox: { left: 50, top: 0, width: 400, height: 100 }, valToPos: (v) => 50 + 100 * v };
        const plugin = markersPlugin(() => ({ bands: [{ from: 0, to: 1, label: "approach", color: "#eee" },
                                                      { from: 1, to: 3, label: "loading", color: "#fed" }],
                                              x: [{ value: 1.5, label: "fracture" }, { value: 3.95, label: "now" }] }));
        plugin.draw[0](u);
        return calls;
    }""")
    labels = {c["text"]: c for c in drawn}
    scale = page.evaluate("devicePixelRatio || 1")
    assert all(c["align"] == "left" for c in drawn), drawn
    assert 50 <= labels["approach"]["x"] and labels["approach"]["x"] + labels["approach"]["width"] <= 150, labels
    assert 150 <= labels["loading"]["x"] <= 150 + 4 * scale, labels  # in its own band, not the one before
    assert labels["fracture"]["x"] > 200, labels  # right of its line
    assert labels["now"]["x"] + labels["now"]["width"] <= 450 < labels["now"]["x"] + labels["now"]["width"] + 10, labels  # at the end: left of it


def test_status_bar_in_plain_words_with_details(wide: tuple[Any, Console], rig: Server, screenshots: Path) -> None:
    page, console = wide
    assert page.query_selector("#statusbar [aria-live], #statusbar[aria-live]") is None, "the status bar must not speak every second"
    word = page.text_content("#status-word")
    assert word in ("ready", "attention"), word  # attention only if this busy machine misses > 2 % of ticks
    page.hover("#status-state")
    assert page.is_visible("#status-reason") and page.text_content("#status-reason").strip()
    page.click("#status-state")
    assert page.get_attribute("#status-state", "aria-expanded") == "true"
    # frames are counted per whole second: "connected" until one has passed, then frames/s (0 would be a stall)
    page.wait_for_function("() => /Live dataconnected, [1-9][0-9]* frames\\/s/.test(document.querySelector('#status-figures').textContent)",
                           timeout=10_000)
    details = page.text_content("#status-figures")
    for term in ("Control loop", "Deadline misses", "Watchdog", "Haptic device", "Force sensor", "Controller", "Live data"):
        assert term in details
    assert "p99" not in details and " fb " not in details and "relaxed:" not in details
    page.screenshot(path=str(DOCS_IMG / "status-details.png"), clip={"x": 740, "y": 0, "width": 700, "height": 640})
    assert (DOCS_IMG / "status-details.png").stat().st_size < DOCS_MAX_BYTES
    page.keyboard.press("Escape")
    assert page.is_hidden("#status-details")

    # The threshold rule itself, on synthetic health documents (the module is the page's own).
    verdicts = page.evaluate("""async () => {
      const { overallState, MISS_RATE_ATTENTION } = await import('/static/status.js');
      const h = await (await fetch('/api/health')).json();
      const ok = { ...h, status: 'ok', safety: '', redesign: { ...h.redesign, state: 'done' }, loop: { ...h.loop, watchdog: { tripped: false, reason: '' } } };
      const ctx = (rate, trial) => ({ online: true, rate, state: { trial } });
      return {
        threshold: MISS_RATE_ATTENTION,
        ready: overallState(ok, ctx(0.001, null)).word,
        running: overallState(ok, ctx(0.001, { id: 1, state: 'running' })).word,
        misses: overallState(ok, ctx(0.05, null)),
        safety: overallState({ ...ok, status: 'degraded', safety: 'force sensor stale: sample 130 ms old (limit 100 ms)' }, ctx(0, null)),
        fault: overallState({ ...ok, status: 'fault', loop: { ...ok.loop, watchdog: { tripped: true, reason: '20 misses' } } }, ctx(0, null)).word,
        offline: overallState(ok, { online: false, rate: 0, state: null }).word,
      };
    }""")
    assert verdicts["threshold"] == 0.02
    assert (verdicts["ready"], verdicts["running"], verdicts["fault"], verdicts["offline"]) == ("ready", "running", "fault", "fault")
    assert verdicts["misses"]["word"] == "attention" and "missed their deadline" in verdicts["misses"]["reason"]
    assert verdicts["safety"]["word"] == "attention" and "late" in verdicts["safety"]["reason"]
    assert console.unexpected() == []


def run_trial(server: Server, subject: str, push_n: float, *, min_samples: int = 500) -> int:
    """Create, start, push until fracture (or ``min_samples``) and stop one trial through the API; its id."""
    trial = server.request("POST", "/api/trials", {"subject": subject, "condition": f"push {push_n}", "notes": ""})
    server.request("POST", f"/api/trials/{trial['id']}/start")
    server.request("POST", "/api/sim/push", {"push_n": push_n})
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        state = server.request("GET", "/api/state")
        if state["trial"]["sample_count"] >= min_samples and (state["fracture"] or push_n < 4):
            break
        time.sleep(0.2)
    time.sleep(0.5)  # the plunge after the fracture
    server.request("POST", "/api/sim/push", {"push_n": 0.0})
    server.request("POST", f"/api/trials/{trial['id']}/stop")
    return int(trial["id"])


@pytest.fixture(scope="module")
def five_trials(rig: Server) -> list[int]:
    return [run_trial(rig, "Lindqvist", push) for push in (8.0, 7.0, 6.5, 6.0, 7.5)]


def test_trials_table_sorts_paginates_and_overlays_five_trials_aligned(
    wide: tuple[Any, Console], rig: Server, five_trials: list[int], screenshots: Path
) -> None:
    page, console = wide
    sign_in(page, rig.token)
    page.fill('#filter-form [name="subject"]', "lindq")  # a search: any part of the name, any case
    page.select_option('#filter-form [name="limit"]', "10")
    page.click("#filter-form button[type=submit]")
    # The first, unfiltered listing may still be on screen: wait for the filtered one.
    page.wait_for_function("() => document.querySelector('#table-msg').textContent.startsWith('1–5 of 5')")
    page.wait_for_selector(f'#trial-table tr[data-trial="{five_trials[0]}"]')
    headers = page.eval_on_selector_all("#trial-table thead th", "ths => ths.map((t) => t.textContent)")
    for name in ("Peak force [N]", "Fracture force [N]", "Plunge past the fracture [mm]", "Fracture at [s from start]", "Duration [s]"):
        assert any(name in h for h in headers), headers

    page.click('#trial-table button[data-sort="peak_force_n"]')
    page.wait_for_selector('#trial-table th[data-col="peak"][aria-sort="descending"]')
    peaks = [float(v) for v in page.eval_on_selector_all('#trial-table tbody td[data-col="peak"]', "tds => tds.map((t) => t.textContent)")]
    assert peaks == sorted(peaks, reverse=True) and len(peaks) == 5
    page.click('#trial-table button[data-sort="peak_force_n"]')
    page.wait_for_selector('#trial-table th[data-col="peak"][aria-sort="ascending"]')
    peaks = [float(v) for v in page.eval_on_selector_all('#trial-table tbody td[data-col="peak"]', "tds => tds.map((t) => t.textContent)")]
    assert peaks == sorted(peaks)

    for _ in range(8):  # enough trials for a second page of 10
        rig.request("POST", "/api/trials", {"subject": "Ortiz", "condition": "", "notes": ""})
    page.fill('#filter-form [name="subject"]', "")
    page.click("#filter-form button[type=submit]")
    page.wait_for_function("() => /^1–10 of \\d+/.test(document.querySelector('#table-msg').textContent)")
    total = int(page.text_content("#table-msg").split(" of ")[1].split()[0])
    assert total >= 6
    page.click("#page-next")
    page.wait_for_function("() => document.querySelector('#table-msg').textContent.startsWith('11–')")
    page.click("#page-prev")
    page.wait_for_function("() => document.querySelector('#table-msg').textContent.startsWith('1–10')")

    page.fill('#filter-form [name="subject"]', "Lindqvist")
    page.click("#filter-form button[type=submit]")
    for trial_id in five_trials:
        page.locator(f'#trial-table tr[data-trial="{trial_id}"] input[type=checkbox]').check()
    page.wait_for_function("() => document.querySelectorAll('#plot-ov-fd .readout-item').length === 5")
    page.select_option("#overlay-align", "fracture")
    page.wait_for_function("() => document.querySelector('#overlay-msg').textContent.startsWith('Time 0 is the fracture')")
    for trial_id in five_trials:
        samples = rig.request("GET", f"/api/trials/{trial_id}/samples")
        phases = [row[samples["fields"].index("phase")] for row in samples["rows"]]
        assert "fractured" in phases, f"trial {trial_id} did not fracture"
    series = page.evaluate("""() => ['#plot-ov-force', '#plot-ov-disp', '#plot-ov-fd'].map((sel) =>
        document.querySelector(sel).plotView.data.slice(1).map(([xs, ys]) => ({ n: xs.length, zero: xs.some((x) => x === 0),
            xmin: Math.min(...xs.filter((x) => x != null)), xmax: Math.max(...xs.filter((x) => x != null)) })))""")
    for plot in series:
        assert len(plot) == 5 and all(s["n"] > 50 and s["xmin"] < 0 < s["xmax"] for s in plot), plot
    assert all(s["zero"] for s in series[0]), "time 0 is each trial's first fractured sample"
    assert all(s["zero"] for s in series[2]), "displacement 0 is where each trial fractured"
    page.select_option("#overlay-align", "contact")
    page.wait_for_function("() => document.querySelector('#overlay-msg').textContent.startsWith('Time 0 is first contact')")
    fd = page.evaluate("() => document.querySelector('#plot-ov-fd').plotView.data.slice(1).map(([xs, ys]) => xs.some((x) => x === 0))")
    assert fd == [True] * 5
    page.locator("#overlay-title").scroll_into_view_if_needed()
    page.screenshot(path=str(screenshots / "overlay-5.png"), full_page=True)
    assert console.unexpected() == []


def test_json_export_holds_the_samples(wide: tuple[Any, Console], rig: Server, five_trials: list[int], tmp_path: Path) -> None:
    page, console = wide
    sign_in(page, rig.token)
    page.fill('#filter-form [name="subject"]', "Lindqvist")
    page.click("#filter-form button[type=submit]")
    row = page.locator(f'#trial-table tr[data-trial="{five_trials[0]}"]')
    with page.expect_download() as dl:
        row.locator('a[data-format="json"]').click()
    path = tmp_path / "trial.json"
    dl.value.save_as(path)
    doc = json.loads(path.read_text())
    trial = rig.request("GET", f"/api/trials/{five_trials[0]}")
    assert doc["trial"]["id"] == five_trials[0]
    rows = doc["samples"]["rows"]
    assert len(rows) == trial["sample_count"] > 0
    assert doc["samples"]["fields"] == rig.request("GET", f"/api/trials/{five_trials[0]}/samples")["fields"]
    assert console.unexpected() == []


def test_parameter_panel_for_people(wide: tuple[Any, Console], rig: Server, screenshots: Path) -> None:
    page, console = wide
    sign_in(page, rig.token)
    form = page.locator('form[data-group="tissue"]')
    labels = form.locator(".fname").all_text_contents()
    assert "Force at which the floor breaks" in labels and "Tissue surface position" in labels
    assert not [label for label in labels if "_" in label], labels
    # Forces in newtons, with the paper's gram-force values beside them.
    constant = form.locator('[data-path="fracture_force_coeffs_gf.2"]')
    assert float(constant.input_value()) == pytest.approx(697.1 * 9.80665e-3, rel=1e-5)
    field = form.locator('.field[data-field="fracture_force_coeffs_gf"]')
    assert "N/(mm/min)^k" in field.locator(".fmeta").text_content()
    assert "697.1" in field.locator(".fpaper").text_content() and "Table 1" in field.locator(".fpaper").text_content()
    assert "5.78 / " in field.locator(".fpreview").text_content() or "/ 5.78 /" in field.locator(".fpreview").text_content()
    assert form.locator("details.expert").get_attribute("open") is None, "expert settings start folded"
    tabs = page.locator("#param-tabs button").all_text_contents()
    assert [t.split(" · ")[0] for t in tabs[:3]] == ["Tissue", "Controller", "Virtual tool"]

    # An untouched gram-force value goes back exactly; a changed one is converted back and marked.
    tissue = rig.request("GET", "/api/params")["tissue"]
    page.fill("#preset-name", "lab-default")
    page.click("#preset-form button[type=submit]")
    page.wait_for_selector('#preset-list li[data-preset="lab-default"][data-active]')
    assert "lab-default" in page.text_content("#params-summary")
    surface = form.locator('[data-path="surface_position_mm"]')
    surface.fill("-4")
    form.locator("button[type=submit]").click()
    page.wait_for_selector('form[data-group="tissue"] .form-msg:text("Applied")')
    applied = rig.request("GET", "/api/params")["tissue"]
    assert applied == {**tissue, "surface_position_mm": -4.0}, "only the edited field changed, exactly"
    page.wait_for_selector('.field[data-field="surface_position_mm"].changed.off-preset')
    diff = form.locator('.field[data-field="surface_position_mm"] .fdiff').text_content()
    assert "default -5 mm" in diff and "lab-default" in diff
    page.wait_for_function("() => document.querySelector('#params-summary').textContent.includes('changes since')")

    # During a trial, a change asks first; cancelled, nothing happens; confirmed, it is a trial event.
    trial = rig.request("POST", "/api/trials", {"subject": "params", "condition": "", "notes": ""})
    rig.request("POST", f"/api/trials/{trial['id']}/start")
    try:
        # The page knows the trial runs (not the status word: on a loaded host it says "attention" for the misses)
        page.wait_for_selector('#trial-info[data-state="running"]', state="attached")
        surface.fill("-3")
        form.locator("button[type=submit]").click()
        page.wait_for_selector("#confirm-dialog[open]")
        assert f"Trial {trial['id']} is running" in page.text_content("#confirm-text")
        page.click('#confirm-dialog button[value="cancel"]')
        page.wait_for_selector('form[data-group="tissue"] .form-msg:text("Not applied")')
        assert rig.request("GET", "/api/params")["tissue"]["surface_position_mm"] == -4.0
        form.locator("button[type=submit]").click()
        page.click("#confirm-ok")
        page.wait_for_selector('form[data-group="tissue"] .form-msg:text("Applied")')
        assert rig.request("GET", "/api/params")["tissue"]["surface_position_mm"] == -3.0
    finally:
        rig.request("POST", f"/api/trials/{trial['id']}/stop")
    events = rig.request("GET", f"/api/trials/{trial['id']}")["events"]
    assert any(e["kind"] == "params" and e["detail"].startswith("tissue:") for e in events)
    page.wait_for_selector('#trial-info[data-state="completed"]', state="attached")  # no confirmation needed now

    # A redesign shows its progress, then its outcome.
    page.click("#param-tab-controller")
    cform = page.locator('form[data-group="controller"]')
    umax = cform.locator('[data-path="u_max_n"]')
    umax.fill("9")
    cform.locator("button[type=submit]").click()
    page.wait_for_selector('form[data-group="controller"] .redesign-status[data-state="done"]', timeout=30_000)
    assert "in use" in cform.locator(".redesign-status").text_content()
    page.click("#preset-list li[data-preset='lab-default'] button:text('Load')")
    page.wait_for_selector('#preset-list li[data-preset="lab-default"] .chip:text-is("active")', timeout=30_000)
    page.wait_for_function("() => !document.querySelector('#preset-msg').textContent.includes('being redesigned')",
                           timeout=30_000)  # the note follows the redesign to its end
    page.click("#param-tab-tissue")
    page.wait_for_timeout(300)
    page.screenshot(path=str(DOCS_IMG / "instructor-1440.png"), full_page=False)
    assert (DOCS_IMG / "instructor-1440.png").stat().st_size < DOCS_MAX_BYTES
    # A caught script error must not reach the instructor as a message (a removed element did, once).
    messages = page.eval_on_selector_all("[id$='-msg']", "els => els.map((e) => `${e.id}: ${e.textContent}`)")
    assert not [m for m in messages if re.search(r"Cannot read|is not a function|is not defined|undefined|null", m)], messages
    assert console.unexpected() == []


AXE_RULES = {"runOnly": {"type": "tag", "values": ["wcag2a", "wcag2aa", "wcag21a", "wcag21aa"]}}


def axe_violations(page: Any) -> list[str]:
    if not page.evaluate("typeof window.axe !== 'undefined'"):
        page.add_script_tag(path=str(AXE))
    result = page.evaluate("(opts) => axe.run(document, opts)", AXE_RULES)
    return [f"{v['id']}: {v['help']} ({[n['target'] for n in v['nodes']][:4]})" for v in result["violations"]]


def test_wcag_aa_everywhere_and_one_live_region(browser: Any, rig: Server) -> None:
    context, page, console = open_page(browser, rig)
    try:
        live = page.evaluate("""() => [...document.querySelectorAll('[aria-live], [role=status], [role=alert], [role=log], output')]
            .map((e) => e.id || e.tagName)""")
        assert live == ["announcer"], f"live regions other than the phase/outcome announcer: {live}"
        assert axe_violations(page) == []
        page.click("#status-state")
        assert axe_violations(page) == []
        page.keyboard.press("Escape")
        trial = run_trial(rig, "a11y", 8.0, min_samples=300)
        page.wait_for_function(f"() => document.querySelector('#announcer').textContent.startsWith('Trial {trial} completed')")
        assert axe_violations(page) == []  # the badges of every phase and the score card
        sign_in(page, rig.token)
        for details in page.locator("details.expert").all():
            details.evaluate("d => d.open = true")
        for tab in page.locator("#param-tabs button").all():
            tab.click()
            assert axe_violations(page) == [], tab.text_content()
        page.locator(f'#trial-table tr[data-trial="{trial}"] input[type=checkbox]').check()
        page.wait_for_selector("#plot-ov-force .readout-item")
        assert axe_violations(page) == []
        assert console.unexpected() == []
    finally:
        context.close()


def test_phone_layout_puts_the_trial_and_push_first(browser: Any, rig: Server) -> None:
    context, page, console = open_page(browser, rig, width=390, height=844)
    try:
        top = {sel: page.eval_on_selector(sel, "e => e.getBoundingClientRect().top + window.scrollY")
               for sel in (".trial", ".score", ".push", "#plot-force", ".scene")}
        # The push right under Start/Stop: a trial needs no scrolling past the score card (QA M5).
        assert top[".trial"] < top[".push"] < top[".score"] < top["#plot-force"] < top[".scene"], top
        assert top[".push"] < 844, "the push is on the first screen"
        assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
        for sel in ("#btn-next", "#btn-start", "#btn-stop"):
            assert page.eval_on_selector(sel, "e => e.getBoundingClientRect().height") >= 40, "touch target"
        page.screenshot(path=str(DOCS_IMG / "phone-trainee.png"), full_page=False)
        assert (DOCS_IMG / "phone-trainee.png").stat().st_size < DOCS_MAX_BYTES
        assert console.unexpected() == []
    finally:
        context.close()


def test_keyboard_reaches_every_action(wide: tuple[Any, Console], rig: Server) -> None:
    page, console = wide
    sign_in(page, rig.token)
    page.click("#tab-trainee")
    seen: set[str] = set()
    page.focus("#tab-trainee")
    for _ in range(80):
        page.keyboard.press("Tab")
        seen.add(page.evaluate("() => document.activeElement.id || document.activeElement.className || document.activeElement.tagName"))
    for needed in ("btn-next", "push", "status-state", "scene-toggle", "plot-force", "plot-disp", "plot-fd"):
        assert needed in seen or any(needed in s for s in seen), (needed, sorted(seen))
    assert console.unexpected() == []


def test_restart_mid_trial_disables_then_recovers_the_page_and_the_scene(
    browser: Any, serve: ServeProcess, rig: Server, screenshots: Path
) -> None:
    context, page, console = open_page(browser, rig, scene=True)
    sockets: list[Any] = []
    page.on("websocket", lambda ws: sockets.append(ws))
    try:
        page.wait_for_selector("#scene-frame:not([hidden])", timeout=30_000)
        frame = page.frame_locator("#scene-frame")
        frame.locator("canvas").first.wait_for(timeout=30_000)
        # viser's own panel is minimized in the embedded view: its status line is not shown.
        page.wait_for_timeout(1500)
        assert not frame.get_by_text("tissue force").first.is_visible()
        press(page, "ArrowUp", 12)
        choose_subject(page, "restart-1")
        page.click("#btn-next")
        page.wait_for_selector('#trial-info[data-state="pending"]')
        page.click("#btn-start")
        page.wait_for_selector('#trial-info[data-state="running"]')
        trial_id = rig.request("GET", "/api/state")["trial"]["id"]
        load_before = page.get_attribute("#scene-frame", "data-load")

        serve.kill()
        page.wait_for_selector("#offline-banner:not([hidden])", timeout=10_000)
        assert page.text_content("#status-word") == "fault"
        assert page.get_attribute("#trial-info", "data-state") == "unknown"
        assert "running" not in page.text_content("#trial-info").split(":")[0]
        for button in ("#btn-stop", "#btn-start", "#btn-next", "#btn-abort", "#push"):
            assert page.is_disabled(button), button
        page.click("#tab-instructor")
        assert page.is_disabled("#login-form button[type=submit]") or page.is_visible("#instructor-body")
        page.click("#tab-trainee")
        page.screenshot(path=str(screenshots / "offline.png"))

        serve.start()
        page.wait_for_selector("#offline-banner", state="hidden", timeout=30_000)
        page.wait_for_selector('#trial-info[data-state="aborted"]', timeout=10_000)
        assert str(trial_id) in page.text_content("#trial-info")
        assert page.text_content("#trial-error") == "" and page.is_enabled("#btn-next")
        page.wait_for_function("() => Number(document.querySelector('#push').value) === 0")
        events = rig.request("GET", f"/api/trials/{trial_id}")["events"]
        assert any("server restarted while running" in e["detail"] for e in events)

        # The 3-D scene comes back by itself: the frame is reloaded and talks to the new viser server.
        page.wait_for_function(f"() => document.querySelector('#scene-frame').dataset.load !== '{load_before}'", timeout=30_000)
        viser_port = str(serve.viser_port)
        deadline = time.monotonic() + 30
        live = []
        while time.monotonic() < deadline and not live:
            live = [ws for ws in sockets if viser_port in ws.url and not ws.is_closed()]
            page.wait_for_timeout(300)
        assert live, [ws.url for ws in sockets]
        deadline = time.monotonic() + 45
        tissue, colours, size = 0, 0, 1
        while time.monotonic() < deadline:
            px = scene_pixels(page)
            if px is not None:
                colours, size = len(set(px)), len(px)
                tissue = sum(1 for r, g, b in px if r > g + 40 and r > b + 40)
                if colours > 30 and tissue > size // 100:
                    break
            page.wait_for_timeout(1000)
        page.screenshot(path=str(screenshots / "after-restart.png"))
        assert colours > 30, "the 3-D scene looks blank after the restart"
        assert tissue > size // 100, "no tissue plate in the 3-D scene after the restart"
        assert console.unexpected() == []
    finally:
        context.close()
