// SinuSim dashboard: the trainee view and the wiring of the shared modules (uses only docs/API.md).
//
// Shared modules, each with its API at its top: ui.js (helpers, announce), api.js (HTTP),
// connection.js (online/offline), state.js (the server's state), telemetry.js (live frames),
// plots.js (plot factory), status.js (status bar). Instructor cards: instructor.js and the
// modules it wires. Every control here shows the server's state (state.js): the push, the
// trial, the phase; nothing is assumed from what this page sent.

import { api, errorText, query } from "./api.js";
import { connection, onConnection } from "./connection.js";
import { initInstructor } from "./instructor.js";
import { linePlot, plotControls, xyPlot } from "./plots.js";
import { onState, serverState, startState } from "./state.js";
import { onHealth, startStatus } from "./status.js";
import { onFrame, onWindow, startTelemetry } from "./telemetry.js";
import { $, $$, announce } from "./ui.js";

const PUSH_STEP_KEYS_N = 0.25;
/** At most one push request per this interval [ms]. */
const PUSH_SEND_MS = 50;
/** After a local push change the slider follows this page, not the server, for this long [ms]. */
const PUSH_LOCAL_MS = 800;
const TREND_TRIALS = 10;
const PHASE_TEXT = { no_contact: "no contact", loading: "loading", fractured: "fractured", unknown: "no data" };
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

// -- trial ------------------------------------------------------------------------

let shownTrial = null; // the TrialSummary last rendered

function renderTrial() {
  const t = serverState.current?.trial ?? null;
  const online = connection.online;
  const info = $("#trial-info");
  const st = t?.state;
  if (!online) {
    info.textContent = t ? `No connection: trial ${t.id} was ${st} when the connection dropped; its state shows again on reconnection.` : "No connection to the rig.";
    info.dataset.state = "unknown";
  } else {
    info.textContent = t ? `Trial ${t.id} · ${t.subject || "no subject"}${t.condition ? ` · ${t.condition}` : ""} · ${st}${t.sample_count ? ` · ${t.sample_count} samples` : ""}` : "No trial yet.";
    info.dataset.state = st ?? "";
  }
  $("#btn-create").disabled = !online || st === "pending" || st === "running";
  $("#btn-start").disabled = !online || st !== "pending";
  $("#btn-stop").disabled = !online || st !== "running";
  $("#btn-abort").disabled = !online || (st !== "running" && st !== "pending");
}

async function followTrial(state, previous) {
  const t = state.trial;
  const before = shownTrial;
  shownTrial = t;
  renderTrial();
  if (!t || (before?.id === t.id && before?.state === t.state)) return;
  const ended = t.state === "completed" || t.state === "aborted";
  if (!ended) {
    if (t.state === "running" && before?.id === t.id) announce(`Trial ${t.id} started.`);
    return;
  }
  const trial = await api(`/api/trials/${t.id}`).catch(() => null);
  if (!trial) return;
  if (trial.metrics) renderScore(trial);
  if (previous && before?.id === t.id && before?.state === "running") {
    const m = trial.metrics;
    announce(`Trial ${t.id} ${t.state}. ${m ? `Peak force ${m.peak_force_n.toFixed(1)} newtons${m.fracture_detected ? `, fracture at ${m.fracture_force_n?.toFixed(1)} newtons` : ", no fracture"}.` : ""}`);
    refreshTrend(trial.subject);
  }
  page.refreshTrials();
}

async function trialAction(action) {
  $("#trial-error").textContent = "";
  try {
    if (action === "create") {
      const form = $("#trial-form");
      const body = { subject: form.subject.value.trim(), condition: form.condition.value.trim(), notes: form.notes.value.trim() };
      localStorage.setItem("sinusim.subject", body.subject);
      await api("/api/trials", { method: "POST", body });
      refreshTrend(body.subject);
    } else {
      const id = serverState.current?.trial?.id;
      await api(`/api/trials/${id}/${action}`, { method: "POST" });
    }
  } catch (error) {
    $("#trial-error").textContent = errorText(error);
  }
}

function wireTrial() {
  $("#trial-form").addEventListener("submit", (event) => {
    event.preventDefault();
    trialAction("create");
  });
  for (const action of ["start", "stop", "abort"]) $(`#btn-${action}`).addEventListener("click", () => trialAction(action));
  $("#trial-subject").value = localStorage.getItem("sinusim.subject") ?? "";
}

// -- score card and trend ----------------------------------------------------------

function renderScore(trial) {
  $("#score-trial").textContent = `trial ${trial.id}`;
  for (const dd of $$("#score [data-metric]")) {
    const value = trial.metrics?.[dd.dataset.metric];
    dd.textContent = typeof value === "number" ? `${value.toFixed(2)} ${dd.dataset.unit}` : "–";
  }
}

let trendPlot = null;

async function refreshTrend(subject) {
  $("#trend-subject").textContent = subject ? `of ${subject}` : "(all subjects)";
  const trials = (await api(`/api/trials${query({ subject, state: "completed", limit: TREND_TRIALS })}`).catch(() => ({ items: [] })))
    .items.filter((t) => t.metrics).sort((a, b) => a.id - b.id);
  trendPlot ??= linePlot($("#plot-trend"), {
    title: "Recent trials", xLabel: "trial", yLabel: "N · % · mm", integerX: true,
    series: [
      { label: "peak force", unit: "N", points: true },
      { label: "fracture force", unit: "N", points: true },
      { label: "RMSD", unit: "%", points: true },
      { label: "plunge", unit: "mm", points: true },
    ],
  });
  $("#trend-empty").hidden = trials.length > 0;
  const m = (key) => trials.map((t) => t.metrics[key] ?? null);
  trendPlot.setData([trials.map((t) => t.id), m("peak_force_n"), m("fracture_force_n"), m("rmsd_percent"), m("plunge_depth_mm")]);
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

function typingInField(target) {
  return target !== $("#push") && target.closest("input, textarea, select, [contenteditable]");
}

function wirePush() {
  $("#push").addEventListener("input", (event) => setPush(Number(event.target.value)));
  document.addEventListener("keydown", (event) => {
    if (!["ArrowUp", "ArrowDown"].includes(event.key) || typingInField(event.target) || $("#view-trainee").hidden) return;
    if ($("#push").disabled) return;
    event.preventDefault();
    setPush(Number($("#push").value) + (event.key === "ArrowUp" ? PUSH_STEP_KEYS_N : -PUSH_STEP_KEYS_N));
  });
  $("#btn-interactive").addEventListener("click", switchInteractive);
}

function renderPush() {
  const state = serverState.current;
  const sim = state ? state.push_n !== null : true;
  const interactive = state?.operator_mode === "interactive";
  if (state && state.push_n !== null && !pushInFlight && performance.now() > localPushUntil) showPush(state.push_n);
  $("#push").disabled = !connection.online || !sim;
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

function renderPhase(phase) {
  const badge = $("#phase-badge");
  if (badge.dataset.phase === phase) return;
  badge.dataset.phase = phase;
  badge.textContent = PHASE_TEXT[phase] ?? phase;
  clearTimeout(phaseTimer);
  // Announced once it holds, so a tool resting on the surface does not chatter.
  if (phase !== "unknown") phaseTimer = setTimeout(() => announce(`Phase: ${PHASE_TEXT[phase] ?? phase}.`), PHASE_STABLE_MS);
}

// -- live plots -------------------------------------------------------------------

function startLivePlots() {
  const force = linePlot($("#plot-force"), {
    title: "Force", live: true, xLabel: "t [s]", xUnit: "s", yLabel: "force [N]", yRange: [-2, 8],
    series: [{ label: "operator force", unit: "N", width: 2 }, { label: "motor u", unit: "N" }],
  });
  const disp = linePlot($("#plot-disp"), {
    title: "Displacement", live: true, xLabel: "t [s]", xUnit: "s", yLabel: "position [mm]", yRange: [-20, 20],
    series: [{ label: "reference", unit: "mm", color: "#5f6673", dash: [5, 4] }, { label: "actual", unit: "mm", color: "#1e7b45", width: 2 }],
  });
  const fd = xyPlot($("#plot-fd"), {
    title: "Force–displacement", live: true, xLabel: "position [mm]", xUnit: "mm", yLabel: "force [N]",
    xRange: [-20, 20], yRange: [0, 8], series: [{ label: "force", unit: "N", color: "#8e44ad" }],
  });
  plotControls($("#live-plot-controls"), [force, disp, fd]);
  onWindow((w) => {
    force.setData([w.t, w.force, w.u]);
    disp.setData([w.t, w.ref, w.pos]);
    fd.setData([null, [w.pos, w.force]]);
  });
  onFrame((frame) => renderPhase(frame.fracture ? "fractured" : frame.phase));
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
    frame.hidden = true;
    if (frame.getAttribute("src") !== "about:blank") frame.src = "about:blank"; // unloads it: no WebGL rendering
    frame.dataset.src = "";
    return;
  }
  const load = (page.sceneLoads += 1);
  if (!(await viserReady(url)) || load !== page.sceneLoads || !sceneWanted()) return;
  frame.hidden = false;
  frame.dataset.src = url;
  frame.dataset.load = String(load);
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
  wireTrial();
  wirePush();
  wireScene();
  startLivePlots();
  startTelemetry();
  onState((state, previous) => {
    followTrial(state, previous);
    renderPush();
  });
  onConnection((online, { reconnected, restarted }) => {
    renderTrial();
    renderPush();
    if (!online) renderPhase("unknown");
    else if (reconnected || restarted) loadScene(); // the scene's own socket died with the server
  });
  startState();
  startStatus();
  const instructor = await initInstructor({
    onAuthChange: (signedIn) => {
      page.signedIn = signedIn;
      renderPush();
    },
    onParams: () => renderPush(),
  });
  page.refreshTrials = instructor.refreshTrials;
  refreshTrend($("#trial-subject").value.trim());
}

main().catch((error) => {
  $("#status-word").textContent = "fault";
  $("#status-reason").textContent = `The page failed to start: ${errorText(error)}`;
});
