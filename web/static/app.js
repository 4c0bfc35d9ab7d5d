// SinuSim dashboard: the trainee view and the wiring of the shared modules (uses only docs/API.md).
//
// Shared modules, each with its API at its top: ui.js (helpers, announce), api.js (HTTP),
// connection.js (online/offline), state.js (the server's state), telemetry.js (live frames),
// plots.js (plot factory), status.js (status bar). Instructor cards: instructor.js and the
// modules it wires. Every control here shows the server's state (state.js): the push, the
// trial, the phase; nothing is assumed from what this page sent.

import { api, errorText } from "./api.js";
import { initAssessment, onSignedIn, showTrialScore } from "./assessment.js";
import { connection, onConnection } from "./connection.js";
import { initInstructor } from "./instructor.js";
import { fractureMark, markersPlugin } from "./markers.js";
import { linePlot, plotControls, xyPlot } from "./plots.js";
import { initReview, openReview } from "./review.js";
import * as session from "./session.js";
import { onState, serverState, startState } from "./state.js";
import { onHealth, startStatus } from "./status.js";
import { onFrame, onWindow, startTelemetry, WINDOW_S } from "./telemetry.js";
import { $, $$, announce } from "./ui.js";

const PUSH_STEP_KEYS_N = 0.25;
/** At most one push request per this interval [ms]. */
const PUSH_SEND_MS = 50;
/** After a local push change the slider follows this page, not the server, for this long [ms]. */
const PUSH_LOCAL_MS = 800;
/** The badge speaks the phase stepper's words (session.js): the task phase during a trial, else the tool's state. */
const PHASE_TEXT = { no_contact: "Ready", loading: "Loading", fractured: "Fracture", unknown: "No data" };
const STEP_TEXT = { ready: "Ready", approach: "Approach", contact: "Contact", loading: "Loading", fracture: "Fracture", stop: "Stop & release", done: "Done" };
const PHASE_STABLE_MS = 250;
const SCENE_KEY = "sinusim.scene";
const SCENE_RETRY_MS = 500;

const page = { signedIn: false, deviceKind: null, sceneUrl: null, sceneLoads: 0, refreshTrials: () => undefined };

// -- views ------------------------------------------------------------------------

function selectView(view) {
  for (const name of ["trainee", "instructor"]) {
    $(`#view-${name}`).hidden = name !== view;
    $(`#tab-${name}`).setAttribute("aria-selected", String(name === view));
    $(`#tab-${name}`).tabIndex = name === view ? 0 : -1;
  }
  if (view === "instructor") page.refreshTrials();
}

function wireViews() {
  for (const tab of $$("[data-view]")) {
    tab.addEventListener("click", () => selectView(tab.dataset.view));
    tab.addEventListener("keydown", (event) => {
      if (!["ArrowLeft", "ArrowRight"].includes(event.key)) return;
      const next = tab.dataset.view === "trainee" ? "instructor" : "trainee";
      selectView(next);
      $(`#tab-${next}`).focus();
    });
  }
}

// -- push -------------------------------------------------------------------------

let pushWanted = null; // the value to send next, or null
let pushInFlight = false;
let localPushUntil = 0;

function showPush(value) {
  $("#push").value = String(value);
  $("#push-value").textContent = `${Number($("#push").value).toFixed(2)} N`;
}

/** Send the wanted push, one request at a time, so the server never ends on an older value. */
async function flushPush() {
  pushInFlight = true;
  while (pushWanted !== null) {
    const push_n = pushWanted;
    pushWanted = null;
    try {
      await api("/api/sim/push", { method: "POST", body: { push_n } });
    } catch (error) {
      pushWanted = null;
      $("#push-hint").hidden = false;
      $("#push-hint").textContent = errorText(error);
    }
    await new Promise((r) => setTimeout(r, PUSH_SEND_MS));
  }
  pushInFlight = false;
  localPushUntil = performance.now() + PUSH_LOCAL_MS;
}

function setPush(value) {
  const slider = $("#push");
  showPush(Math.min(Number(slider.max), Math.max(0, value)));
  localPushUntil = performance.now() + PUSH_LOCAL_MS;
  pushWanted = Number(slider.value);
  if (!pushInFlight) flushPush();
}

/** Keys that belong to the focused element: a field being typed in, a plot (its own arrows, +/-, 0), a tab list. */
function keyIsTheTargets(target) {
  if (target === $("#push")) return false;
  return Boolean(target.closest?.("input, textarea, select, [contenteditable], .plot-view, [role=tab], dialog"));
}

function wirePush() {
  $("#push").addEventListener("input", (event) => setPush(Number(event.target.value)));
  document.addEventListener("keydown", (event) => {
    if (!["ArrowUp", "ArrowDown", "0"].includes(event.key) || event.defaultPrevented || keyIsTheTargets(event.target)) return;
    if ($("#view-trainee").hidden || event.ctrlKey || event.metaKey || event.altKey) return;
    if ($("#push").disabled) return;
    event.preventDefault();
    if (event.key === "0") setPush(0); // let go of the tool at once (issue #17)
    else setPush(Number($("#push").value) + (event.key === "ArrowUp" ? PUSH_STEP_KEYS_N : -PUSH_STEP_KEYS_N));
  });
  $("#btn-interactive").addEventListener("click", switchInteractive);
}

function renderPush() {
  const state = serverState.current;
  const sim = state ? state.push_n !== null : true;
  const interactive = state?.operator_mode === "interactive";
  // Not interactive (a recorded profile pushes): the slider shows the server's value and does nothing, so it is off.
  const local = interactive && (pushInFlight || performance.now() <= localPushUntil);
  if (state && state.push_n !== null && !local) showPush(state.push_n);
  $("#push").disabled = !connection.online || !sim || (state !== null && !interactive);
  const hint = $("#push-hint");
  hint.hidden = !state || (sim && interactive);
  $("#btn-interactive").hidden = !state || !sim || interactive || !page.signedIn;
  if (!sim) hint.textContent = `The push is for the simulated device; this rig uses “${page.deviceKind ?? "a real device"}”.`;
  else if (state && !interactive) {
    hint.textContent = page.signedIn
      ? "The simulated operator replays a recorded force profile; switch it to interactive to push from here."
      : "The simulated operator replays a recorded force profile; an instructor must switch it to interactive for the push to act.";
  }
}

async function switchInteractive() {
  try {
    const body = { ...(await api("/api/params")).operator, mode: "interactive" };
    await api("/api/params/operator", { method: "PUT", body, auth: true });
  } catch (error) {
    $("#push-hint").textContent = errorText(error);
  }
}

// -- phase ------------------------------------------------------------------------

let phaseTimer = null;

function renderPhase(phase, step = "") {
  const badge = $("#phase-badge");
  const text = (phase !== "unknown" && STEP_TEXT[step]) || PHASE_TEXT[phase] || phase;
  if (badge.dataset.phase === phase && badge.textContent === text) return;
  const changed = badge.dataset.phase !== phase;
  badge.dataset.phase = phase;
  badge.dataset.step = step;
  badge.textContent = text;
  if (!changed) return;
  clearTimeout(phaseTimer);
  // Announced once it holds, so a tool resting on the surface does not chatter.
  if (phase !== "unknown") phaseTimer = setTimeout(() => announce(`Phase: ${badge.textContent}.`), PHASE_STABLE_MS);
}

// -- live plots -------------------------------------------------------------------

/** The plot bar's note: the live window, or which ended trial the plots hold. */
function renderPlotHold(held) {
  const note = $("#live-plot-held");
  const key = held ? String(held.trialId) : "";
  if (note.dataset.trial === key) return;
  note.dataset.trial = key;
  $("#live-plot-help").hidden = Boolean(held);
  $("#plot-live").hidden = !held;
  note.hidden = !held;
  if (held) {
    const end = held.t.at(-1) ?? 0;
    note.textContent = `Trial ${held.trialId}, the whole trial (0–${end.toFixed(1)} s). The plots go live again at the next start.`;
  }
}

function startLivePlots() {
  // The felt (tissue) force, and the fracture instant marked on every plot (issue #17).
  // Once a trial ends the plots hold that whole trial (the trainee reads it beside the score
  // card) until the next trial starts or "Show live" is pressed.
  let shown = null; // what the plots show: the live window or the held trial
  let ended = null; // the last trial that ended
  let dismissed = null; // the ended trial left for the live view
  const atFracture = () => ({ x: fractureMark(shown?.fractureT) });
  const atFracturePos = () => ({ x: shown?.fracturePos == null ? [] : [{ value: shown.fracturePos, label: "fracture", color: "#c53030" }] });
  const force = linePlot($("#plot-force"), {
    title: "Force", live: true, xLabel: "t [s]", xUnit: "s", yLabel: "force [N]", yRange: [-2, 8], hooks: markersPlugin(atFracture),
    series: [{ label: "operator force", unit: "N", width: 2 }, { label: "felt (tissue) force", unit: "N", color: "#7c3aed", width: 2.5 },
      { label: "motor u", unit: "N" }],
  });
  const disp = linePlot($("#plot-disp"), {
    title: "Displacement", live: true, xLabel: "t [s]", xUnit: "s", yLabel: "position [mm]", yRange: [-20, 20], hooks: markersPlugin(atFracture),
    series: [{ label: "reference", unit: "mm", color: "#5f6673", dash: [5, 4] }, { label: "actual", unit: "mm", color: "#1e7b45", width: 2 }],
  });
  const fd = xyPlot($("#plot-fd"), {
    title: "Force–displacement", live: true, xLabel: "position [mm]", xUnit: "mm", yLabel: "force [N]",
    xRange: [-20, 20], yRange: [0, 8], hooks: markersPlugin(atFracturePos), series: [{ label: "force", unit: "N", color: "#8e44ad" }],
  });
  plotControls($("#live-plot-controls"), [force, disp, fd]);
  $("#plot-live").addEventListener("click", () => {
    dismissed = ended;
  });
  onWindow((w) => {
    if (w.trialId != null) dismissed = null;
    ended = w.ended;
    const held = w.trialId == null && ended && ended !== dismissed ? ended : null;
    shown = held ?? w.view(WINDOW_S);
    renderPlotHold(held);
    force.nowWord = disp.nowWord = held ? "end" : "now";
    force.setData([shown.t, shown.force, shown.tissue, shown.u]);
    disp.setData([shown.t, shown.ref, shown.pos]);
    fd.setData([null, [shown.pos, shown.force]]);
  });
  onFrame((frame) => {
    renderPhase(frame.fracture ? "fractured" : frame.phase, frame.trial_id != null ? frame.task_phase : "");
    session.onFrame(frame);
  });
}

// -- 3-D scene --------------------------------------------------------------------

function sceneWanted() {
  return $("#scene-toggle").checked;
}

/** Resolve once the viser server answers (a restarted server brings it up after the API). */
async function viserReady(url) {
  for (let i = 0; i < 60; i += 1) {
    try {
      await fetch(url, { mode: "no-cors", cache: "no-store" });
      return true;
    } catch {
      await new Promise((r) => setTimeout(r, SCENE_RETRY_MS));
    }
  }
  return false;
}

async function loadScene() {
  const frame = $("#scene-frame");
  const url = page.sceneUrl;
  $("#scene-missing").hidden = Boolean(url) || !sceneWanted();
  $("#scene-off").hidden = sceneWanted();
  if (!sceneWanted() || !url) {
    page.sceneLoads += 1; // a load still waiting for viser is void
    $("#scene-loading").hidden = true;
    frame.hidden = true;
    if (frame.getAttribute("src") !== "about:blank") frame.src = "about:blank"; // unloads it: no WebGL rendering
    frame.dataset.src = "";
    return;
  }
  const load = (page.sceneLoads += 1);
  $("#scene-loading").hidden = false;
  if (!(await viserReady(url)) || load !== page.sceneLoads || !sceneWanted()) {
    if (load === page.sceneLoads) $("#scene-loading").hidden = true;
    return;
  }
  frame.hidden = false;
  frame.dataset.src = url;
  frame.dataset.load = String(load);
  frame.addEventListener("load", () => {
    if (load === page.sceneLoads) $("#scene-loading").hidden = true;
  }, { once: true });
  frame.src = `${url}/?hideViserLogo&load=${load}`;
}

function wireScene() {
  const toggle = $("#scene-toggle");
  toggle.checked = localStorage.getItem(SCENE_KEY) !== "off";
  toggle.addEventListener("change", () => {
    localStorage.setItem(SCENE_KEY, toggle.checked ? "on" : "off");
    loadScene();
  });
  onHealth((h) => {
    page.deviceKind = h.device.kind;
    if (h.viser_url !== page.sceneUrl) {
      page.sceneUrl = h.viser_url;
      loadScene();
    }
  });
}

// -- entry ------------------------------------------------------------------------

async function main() {
  wireViews();
  session.initSession({
    onStarted: (trial) => showTrialScore(null, trial),
    onFinished: (trial) => {
      showTrialScore(trial);
      openReview(trial);
      page.refreshTrials();
    },
  });
  initAssessment({ currentSubject: session.currentSubject });
  initReview({ currentSubject: session.currentSubject });
  wirePush();
  wireScene();
  startLivePlots();
  startTelemetry();
  onState(() => renderPush());
  onConnection((online, { reconnected, restarted }) => {
    renderPush();
    if (!online) renderPhase("unknown");
    else if (reconnected || restarted) loadScene(); // the scene's own socket died with the server
  });
  startState();
  startStatus();
  const instructor = await initInstructor({
    onAuthChange: (signedIn) => {
      page.signedIn = signedIn;
      onSignedIn(signedIn);
      renderPush();
    },
    onParams: () => renderPush(),
  });
  page.refreshTrials = instructor.refreshTrials;
}

main().catch((error) => {
  $("#status-word").textContent = "fault";
  $("#status-reason").textContent = `The page failed to start: ${errorText(error)}`;
});
