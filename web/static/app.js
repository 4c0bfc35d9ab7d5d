// SinuSim dashboard: trainee view, status bar and wiring (uses only docs/API.md).

import { api, errorText } from "./api.js";
import { initAssessment, onSignedIn, showTrialScore } from "./assessment.js";
import { initInstructor } from "./instructor.js";
import { fractureMark, markersPlugin } from "./markers.js";
import { linePlot, xyPlot } from "./plots.js";
import { initReview, openReview } from "./review.js";
import * as session from "./session.js";
import { startTelemetry } from "./telemetry.js";

const HEALTH_PERIOD_MS = 1000;
const PARAMS_EVERY_POLLS = 5;
const PUSH_STEP_KEYS_N = 0.25;
const PUSH_SEND_MS = 50;
const SOLVER_OK = new Set(["", "ok", "optimal", "solved"]);
const PHASE_TEXT = { no_contact: "no contact", loading: "loading", fractured: "fractured" };

const $ = (sel) => document.querySelector(sel);

const state = {
  operator: null, // current operator params, when known
  deviceKind: null,
  signedIn: false,
  refreshTrials: () => undefined,
};

// -- views ------------------------------------------------------------------------

function selectView(view) {
  for (const name of ["trainee", "instructor"]) {
    $(`#view-${name}`).hidden = name !== view;
    $(`#tab-${name}`).setAttribute("aria-selected", String(name === view));
  }
  // uPlot cannot measure a hidden container; re-fit after showing.
  window.dispatchEvent(new Event("resize"));
}

// -- status bar -------------------------------------------------------------------

function setStatus(key, text, level = "ok") {
  const dd = $(`#statusbar [data-key="${key}"]`);
  dd.textContent = text;
  dd.dataset.level = level;
}

function fmt(value, digits = 1) {
  return typeof value === "number" && Number.isFinite(value) ? value.toFixed(digits) : "–";
}

function renderHealth(h) {
  setStatus("status", h.status + (h.safety ? ` · ${h.safety}` : ""), { ok: "ok", degraded: "warn" }[h.status] ?? "bad");
  setStatus("rate", `${fmt(h.loop.rate_hz, 0)} Hz`);
  setStatus("p99", `${fmt(h.loop.period_p99_ms, 2)} ms`);
  setStatus("misses", `${h.loop.deadline_misses}`, h.loop.consecutive_misses > 0 ? "warn" : "ok");
  setStatus("watchdog", h.loop.watchdog.tripped ? `tripped: ${h.loop.watchdog.reason}` : "ok", h.loop.watchdog.tripped ? "bad" : "ok");
  setStatus("device", `${h.device.kind} ${h.device.state}`, h.device.state === "ok" ? "ok" : "warn");
  setStatus("sensor", `${h.sensor.kind} ${h.sensor.state}${h.sensor.age_ms == null ? "" : ` (${fmt(h.sensor.age_ms, 0)} ms)`}`, h.sensor.state === "ok" ? "ok" : "warn");
  const c = h.controller;
  const redesign = {
    running: ` · redesign ${Math.round(h.redesign.progress * 100)}%`,
    failed: ` · redesign failed: ${h.redesign.error}`,
  }[h.redesign.state] ?? "";
  const solverOk = SOLVER_OK.has(c.last_status) && h.redesign.state !== "failed";
  setStatus("solver", `${c.name} ${c.last_status} · p99 ${fmt(c.solve_ms_p99, 2)} ms · fb ${c.fallbacks}${redesign}`, solverOk ? "ok" : "warn");
}

function renderScene(url) {
  const frame = $("#scene-frame");
  $("#scene-missing").hidden = Boolean(url);
  frame.hidden = !url;
  if (url && frame.dataset.src !== url) {
    frame.dataset.src = url;
    frame.src = url;
  }
}

let polls = 0;

async function pollHealth() {
  try {
    if (polls++ % PARAMS_EVERY_POLLS === 0) state.operator = (await api("/api/params")).operator;
    const h = await api("/api/health");
    renderHealth(h);
    renderScene(h.viser_url);
    state.deviceKind = h.device.kind;
    await session.onHealth(h);
    renderPush();
  } catch (error) {
    setStatus("status", `unreachable (${errorText(error)})`, "bad");
  }
  setTimeout(pollHealth, HEALTH_PERIOD_MS);
}

// -- push -------------------------------------------------------------------------

let pushTimer = null;

function sendPush() {
  pushTimer = null;
  const push_n = Number($("#push").value);
  api("/api/sim/push", { method: "POST", body: { push_n } }).catch((error) => ($("#push-hint").textContent = errorText(error)));
}

function setPush(value) {
  const slider = $("#push");
  slider.value = String(Math.min(Number(slider.max), Math.max(0, value)));
  $("#push-value").textContent = `${Number(slider.value).toFixed(2)} N`;
  pushTimer ??= setTimeout(sendPush, PUSH_SEND_MS);
}

function resetPush() {
  if (state.deviceKind === "sim" && Number($("#push").value) !== 0) setPush(0);
}

function typingInField(target) {
  return target !== $("#push") && target.closest("input, textarea, select, [contenteditable]");
}

function wirePush() {
  $("#push").addEventListener("input", (event) => setPush(Number(event.target.value)));
  document.addEventListener("keydown", (event) => {
    if (!["ArrowUp", "ArrowDown", "0"].includes(event.key) || typingInField(event.target) || $("#view-trainee").hidden) return;
    event.preventDefault();
    if (event.key === "0") setPush(0); // let go of the tool at once
    else setPush(Number($("#push").value) + (event.key === "ArrowUp" ? PUSH_STEP_KEYS_N : -PUSH_STEP_KEYS_N));
  });
  $("#btn-interactive").addEventListener("click", switchInteractive);
}

function renderPush() {
  const sim = state.deviceKind === "sim";
  const interactive = state.operator?.mode === "interactive";
  $("#push").disabled = !sim;
  const hint = $("#push-hint");
  hint.hidden = sim && interactive;
  $("#btn-interactive").hidden = !sim || interactive || !state.signedIn;
  if (!sim) hint.textContent = `The push is for the simulated device; this rig uses “${state.deviceKind ?? "?"}”.`;
  else if (!interactive) {
    hint.textContent = state.signedIn
      ? `The simulated operator follows the “${state.operator?.profile ?? "?"}” profile; switch it to interactive to push from here.`
      : `The simulated operator follows the “${state.operator?.profile ?? "?"}” profile; an instructor must switch it to interactive for the push to act.`;
  }
}

async function switchInteractive() {
  try {
    const body = { ...(await api("/api/params")).operator, mode: "interactive" };
    state.operator = (await api("/api/params/operator", { method: "PUT", body, auth: true })).params;
  } catch (error) {
    $("#push-hint").textContent = errorText(error);
  }
  renderPush();
}

// -- live plots -------------------------------------------------------------------

function livePlots(win) {
  // The fracture instant is marked on every plot (issue #17): at its time, and at its position on force-displacement.
  const atFracture = () => ({ x: fractureMark(win.fractureT) });
  const atFracturePos = () => ({ x: win.fracturePos == null ? [] : [{ value: win.fracturePos, label: "fracture", color: "#c53030" }] });
  return {
    force: linePlot($("#plot-force"), {
      xLabel: "t [s]",
      yLabel: "force [N]",
      plugins: [markersPlugin(atFracture)],
      series: [{ label: "operator force", width: 2 }, { label: "felt (tissue) force", color: "#7c3aed", width: 2.5 }, { label: "motor u", color: "#3b7dd8" }],
    }),
    disp: linePlot($("#plot-disp"), {
      xLabel: "t [s]",
      yLabel: "position [mm]",
      plugins: [markersPlugin(atFracture)],
      series: [{ label: "reference", color: "#8a8f98", dash: [5, 4] }, { label: "actual", color: "#2a9d5b", width: 2 }],
    }),
    fd: xyPlot($("#plot-fd"), { xLabel: "position [mm]", yLabel: "force [N]", plugins: [markersPlugin(atFracturePos)], series: [{ label: "force vs position", color: "#b25ec9" }] }),
  };
}

function renderPhase(frame) {
  const badge = $("#phase-badge");
  const phase = frame.fracture ? "fractured" : frame.phase;
  if (badge.dataset.phase === phase) return;
  badge.dataset.phase = phase;
  badge.textContent = PHASE_TEXT[phase] ?? phase;
}

function startLive() {
  let plots = null;
  startTelemetry({
    onFrame: (frame) => {
      renderPhase(frame);
      session.onFrame(frame);
    },
    draw: (w) => {
      plots ??= livePlots(w);
      plots.force.setData([w.t, w.force, w.felt, w.u]);
      plots.disp.setData([w.t, w.ref, w.pos]);
      plots.fd.setData([null, [w.pos, w.force]]);
    },
    onStatus: (text) => setStatus("ws", text, text === "connected" ? "ok" : "warn"),
  });
}

// -- entry ------------------------------------------------------------------------

async function main() {
  document.querySelectorAll("[data-view]").forEach((tab) => tab.addEventListener("click", () => selectView(tab.dataset.view)));
  session.initSession({
    onStarted: (trial) => {
      resetPush();
      showTrialScore(null, trial);
    },
    onFinished: (trial) => {
      resetPush();
      showTrialScore(trial);
      openReview(trial);
      state.refreshTrials();
    },
  });
  initAssessment({ currentSubject: session.currentSubject });
  initReview({ currentSubject: session.currentSubject });
  wirePush();
  startLive();
  state.refreshTrials = await initInstructor({
    onAuthChange: (signedIn) => {
      state.signedIn = signedIn;
      onSignedIn(signedIn);
      renderPush();
    },
    onParams: (group, params) => {
      if (group === "operator") state.operator = params;
      renderPush();
    },
    onParamsReplaced: (all) => {
      state.operator = all.operator;
      renderPush();
    },
  });
  pollHealth();
}

main().catch((error) => setStatus("status", `failed to start: ${errorText(error)}`, "bad"));
