// The status bar for people (shared): one overall state in plain words, its reason, the figures.
//
//   startStatus()        poll GET /api/health every HEALTH_PERIOD_MS and render the bar
//   onHealth(fn)         fn(health) after each successful poll (the device kind, the scene URL)
//   overallState(h, ctx) -> { level, word, reason }   (exported for reuse; pure)
//   MISS_RATE_ATTENTION  the documented threshold (README "Status bar")
//
// States: "ready" (nothing runs, all is well), "running" (a trial or an arm calibration),
// "attention" (the force is held at zero for a passing reason, a redesign failed, or more
// than MISS_RATE_ATTENTION of the control ticks of the last MISS_WINDOW_S missed their
// deadline), "fault" (watchdog tripped, device or sensor fault, or no connection to the
// server). The reason shows on hover or focus; a click or tap opens the details panel.
// This bar is not a live region: it would speak every second (see ui.js announce()).

import { api } from "./api.js";
import { connection, onConnection } from "./connection.js";
import { onState, serverState } from "./state.js";
import { onTelemetryStatus } from "./telemetry.js";
import { $, el, fmt } from "./ui.js";

const HEALTH_PERIOD_MS = 1000;
export const MISS_RATE_ATTENTION = 0.02;
const MISS_WINDOW_S = 10;
const SOLVER_OK = new Set(["", "ok", "optimal", "solved"]);
const KIND_TEXT = { sim: "simulated", falcon: "Novint Falcon", serial: "serial load cell", replay: "recorded file" };
const LEVEL = { ready: "ok", running: "ok", attention: "warn", fault: "bad" };

const healthFns = [];
export const onHealth = (fn) => healthFns.push(fn);

const misses = []; // [time s, cumulative misses] of the polls in the window
let lastHealth = null;
let telemetry = { text: "connecting", fps: null };

/** The fraction of ticks that missed their deadline over the polls of the last MISS_WINDOW_S (null: too few). */
function missRate(h) {
  const now = performance.now() / 1000;
  misses.push([now, h.loop.deadline_misses]);
  while (misses.length > 2 && misses[0][0] < now - MISS_WINDOW_S) misses.shift();
  const [t0, m0] = misses[0];
  const span = now - t0;
  if (span < 2 || h.loop.deadline_misses < m0) return null;
  return (h.loop.deadline_misses - m0) / (span * h.loop.rate_hz);
}

/** The force is held at zero: why, in plain words. */
function safetyText(safety) {
  if (!safety) return "";
  if (safety === "starting") return "The rig is starting.";
  if (safety.startsWith("watchdog")) return "The control loop missed too many deadlines in a row; the motor force is held at zero until the next trial starts.";
  if (safety.startsWith("force sensor: no sample")) return "Waiting for the first reading of the force sensor.";
  if (safety.startsWith("force sensor stale")) return "The force sensor's readings arrive late, so the motor force is held at zero.";
  if (safety.startsWith("force sensor")) return "The force sensor has a fault, so the motor force is held at zero.";
  if (safety.startsWith("device")) return `The haptic device is not ready (${safety.replace(/^device /, "")}); the motor force is held at zero.`;
  if (safety === "server stopping") return "The server is stopping.";
  return `The motor force is held at zero: ${safety}.`;
}

function solverText(status) {
  if (SOLVER_OK.has(status)) return status ? "solving normally" : "not run yet";
  if (status.startsWith("relaxed:")) return "outside its certified region: a relaxed, still bounded move";
  // The fallback: offset-free, the closed-form qmm-du-rt move of the current state; paper, its tail law (CONTROLLER.md 9.5).
  if (status.startsWith("fallback")) {
    return status.includes("time_limit")
      ? "its last solve did not finish within its share of the tick; the fallback move was used"
      : "its last solve failed; the fallback move was used";
  }
  if (status === "inaccurate") return "solved, less accurately";
  if (status === "max_iter" || status === "time_limit") return "ran out of time; the fallback move was used";
  return status;
}

/** { level, word, reason } of the rig now. */
export function overallState(h, { online, state, rate }) {
  if (!online) return { word: "fault", reason: "No connection to the rig server: the controls that need it are disabled until the page reconnects (it retries by itself)." };
  if (!h) return { word: "attention", reason: "Waiting for the rig's first status." };
  if (h.loop.watchdog.tripped) return { word: "fault", reason: `The control loop missed too many deadlines in a row (${h.loop.watchdog.reason}); the motor force is held at zero until the next trial starts.` };
  if (["fault", "disconnected"].includes(h.device.state)) return { word: "fault", reason: `The haptic device is ${h.device.state}${h.device.reason ? `: ${h.device.reason}` : ""}.` };
  if (["fault", "disconnected"].includes(h.sensor.state)) return { word: "fault", reason: `The force sensor is ${h.sensor.state}${h.sensor.reason ? `: ${h.sensor.reason}` : ""}.` };
  if (h.storage?.state === "fault") return { word: "fault", reason: `Trials cannot be saved: ${h.storage.reason}. A running trial is stopped; what was saved is kept.` };
  if (h.status === "fault") return { word: "fault", reason: safetyText(h.safety) || "The rig reports a fault." };
  if (h.redesign.state === "failed") return { word: "attention", reason: `The last controller redesign failed; the previous controller stays in use (${h.redesign.error}).` };
  if (h.safety) return { word: "attention", reason: safetyText(h.safety) };
  if (rate != null && rate > MISS_RATE_ATTENTION) {
    return { word: "attention", reason: `${fmt(rate * 100, 1)} % of the control ticks in the last ${MISS_WINDOW_S} s missed their deadline (attention above ${MISS_RATE_ATTENTION * 100} %): the force may feel rough. Close other programs on this computer.` };
  }
  const trial = state?.trial;
  if (h.calibration.running) return { word: "running", reason: `An arm calibration is running (${Math.round(h.calibration.progress * 100)} %): the trainee holds the tool loosely.` };
  if (trial?.state === "running") return { word: "running", reason: `Trial ${trial.id}${trial.subject ? ` of ${trial.subject}` : ""} is running.` };
  if (h.redesign.state === "running") return { word: "running", reason: "The controller is being redesigned; the current one stays in use until the new one is ready." };
  return { word: "ready", reason: "The rig is ready; no trial is running." };
}

function row(term, text, level = "ok") {
  return el("div", { "data-level": level }, el("dt", { text: term }), el("dd", { text }));
}

function renderDetails(h, rate) {
  const rows = [];
  if (h) {
    const loop = h.loop;
    rows.push(row("Control loop", `${fmt(loop.rate_hz, 0)} Hz; 99 % of ticks start within ${fmt(loop.period_p99_ms, 2)} ms of their deadline and compute within ${fmt(loop.compute_p99_ms, 2)} ms.`));
    const rateText = rate == null ? "measuring" : `${fmt(rate * 100, 2)} % of ticks in the last ${MISS_WINDOW_S} s`;
    rows.push(row("Deadline misses", `${rateText} (attention above ${MISS_RATE_ATTENTION * 100} %); ${loop.deadline_misses} since start.`,
      rate != null && rate > MISS_RATE_ATTENTION ? "warn" : "ok"));
    rows.push(row("Watchdog", loop.watchdog.tripped ? `tripped: ${loop.watchdog.reason}` : "armed", loop.watchdog.tripped ? "bad" : "ok"));
    const dev = h.device;
    rows.push(row("Haptic device", `${KIND_TEXT[dev.kind] ?? dev.kind}: ${dev.state}${dev.reason ? ` (${dev.reason})` : ""}`, dev.state === "ok" ? "ok" : "warn"));
    const sen = h.sensor;
    rows.push(row("Force sensor", `${KIND_TEXT[sen.kind] ?? sen.kind}: ${sen.state}${sen.age_ms == null ? "" : `, last reading ${fmt(sen.age_ms, 0)} ms ago`}`, sen.state === "ok" ? "ok" : "warn"));
    const c = h.controller;
    rows.push(row("Controller", `${c.name} on the ${c.model} model: ${solverText(c.last_status)}; 99 % of solves within ${fmt(c.solve_ms_p99, 2)} ms; ${c.fallbacks} fallbacks in ${c.solves} solves.`,
      SOLVER_OK.has(c.last_status) || c.last_status.startsWith("relaxed:") ? "ok" : "warn"));
    const r = h.redesign;
    const redesign = { idle: "none since the server started", running: `running (${Math.round(r.progress * 100)} %)`, done: `done: ${r.detail}`, failed: `failed: ${r.error}` }[r.state] ?? r.state;
    rows.push(row("Controller redesign", redesign, r.state === "failed" ? "warn" : "ok"));
    if (h.storage) rows.push(row("Trial storage", `${h.storage.engine}${h.storage.station ? `, station ${h.storage.station}` : ""}: ${h.storage.state === "ok" ? "ok" : h.storage.reason}`, h.storage.state === "ok" ? "ok" : "bad"));
    if (h.safety) rows.push(row("Motor force", safetyText(h.safety), "warn"));
  }
  rows.push(row("Live data", liveDataText(telemetry), telemetry.text === "connected" && telemetry.fps !== 0 ? "ok" : "warn"));
  $("#status-figures").replaceChildren(...rows);
}

/** The telemetry row: frames/s once a second has been counted; no frame in a whole second is a stalled rig. */
function liveDataText({ text, fps }) {
  if (text !== "connected") return text;
  if (fps == null) return "connected";
  return fps === 0 ? "connected, but no frame in the last second" : `connected, ${fps} frames/s`;
}

let lastRate = null;

function render() {
  const { word, reason } = overallState(lastHealth, { online: connection.online, state: serverState.current, rate: lastRate });
  const button = $("#status-state");
  button.dataset.level = LEVEL[word];
  $("#status-word").textContent = word;
  $("#status-reason").textContent = reason;
  $("#status-details-reason").textContent = reason;
  renderDetails(lastHealth, lastRate);
}

async function poll() {
  try {
    const h = await api("/api/health");
    lastHealth = h;
    lastRate = missRate(h);
    for (const fn of healthFns) fn(h);
  } catch {
    // api() put the page offline; the state socket brings it back
  }
  render();
  setTimeout(poll, HEALTH_PERIOD_MS);
}

function wireDetails() {
  const button = $("#status-state");
  const panel = $("#status-details");
  const toggle = (open) => {
    panel.hidden = !open;
    button.setAttribute("aria-expanded", String(open));
  };
  button.addEventListener("click", () => toggle(panel.hidden));
  $("#status-close").addEventListener("click", () => {
    toggle(false);
    button.focus();
  });
  document.addEventListener("keydown", (event) => {
    if (event.key === "Escape" && !panel.hidden) {
      toggle(false);
      button.focus();
    }
  });
}

export function startStatus() {
  wireDetails();
  onConnection(render);
  onState(render);
  onTelemetryStatus((text, fps) => {
    telemetry = { text, fps };
  });
  render();
  poll();
}
