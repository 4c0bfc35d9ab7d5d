// SinuSim dashboard: trainee view, status bar and wiring (uses only docs/API.md).

import { api, errorText, query } from "./api.js";
import { initInstructor } from "./instructor.js";
import { linePlot, xyPlot } from "./plots.js";
import { startTelemetry } from "./telemetry.js";

const HEALTH_PERIOD_MS = 1000;
const PARAMS_EVERY_POLLS = 5;
const PUSH_STEP_KEYS_N = 0.25;
const PUSH_SEND_MS = 50;
const TREND_TRIALS = 10;
const SOLVER_OK = new Set(["", "ok", "optimal", "solved"]);
const PHASE_TEXT = { no_contact: "no contact", loading: "loading", fractured: "fractured" };

const $ = (sel) => document.querySelector(sel);

const state = {
  trial: null, // the trial this page created or the server reports as current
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
    await followServerTrial(h.trial);
    renderPush();
  } catch (error) {
    setStatus("status", `unreachable (${errorText(error)})`, "bad");
  }
  setTimeout(pollHealth, HEALTH_PERIOD_MS);
}

// -- trial ------------------------------------------------------------------------

/** Adopt the server's running trial; refresh ours when it stopped running elsewhere. */
async function followServerTrial(ref) {
  const ours = state.trial;
  if (ref && (ref.id !== ours?.id || ref.state !== ours?.state)) setTrial(await api(`/api/trials/${ref.id}`));
  else if (!ref && ours?.state === "running") setTrial(await api(`/api/trials/${ours.id}`));
}

function setTrial(trial) {
  const previous = state.trial;
  state.trial = trial;
  renderTrial();
  if (trial.metrics && (previous?.id !== trial.id || previous?.state !== trial.state)) {
    renderScore(trial);
    refreshTrend(trial.subject);
  }
  if (previous?.state !== trial.state) state.refreshTrials();
}

function renderTrial() {
  const t = state.trial;
  const st = t?.state;
  $("#trial-info").textContent = t ? `Trial ${t.id} · ${t.subject || "no subject"} · ${st}${t.sample_count ? ` · ${t.sample_count} samples` : ""}` : "No trial yet.";
  $("#trial-info").dataset.state = st ?? "";
  $("#btn-create").disabled = st === "pending" || st === "running";
  $("#btn-start").disabled = st !== "pending";
  $("#btn-stop").disabled = st !== "running";
  $("#btn-abort").disabled = st !== "running" && st !== "pending";
}

async function trialAction(action) {
  $("#trial-error").textContent = "";
  try {
    if (action === "create") {
      const form = $("#trial-form");
      const body = { subject: form.subject.value.trim(), condition: form.condition.value.trim(), notes: form.notes.value.trim() };
      localStorage.setItem("sinusim.subject", body.subject);
      setTrial(await api("/api/trials", { method: "POST", body }));
      refreshTrend(body.subject);
    } else {
      setTrial(await api(`/api/trials/${state.trial.id}/${action}`, { method: "POST" }));
    }
    if (action === "start" || action === "stop") resetPush();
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
  for (const dd of document.querySelectorAll("#score [data-metric]")) {
    const value = trial.metrics?.[dd.dataset.metric];
    dd.textContent = typeof value === "number" ? `${value.toFixed(2)} ${dd.dataset.unit}` : "–";
  }
}

let trendPlot = null;

async function refreshTrend(subject) {
  $("#trend-subject").textContent = subject ? `of ${subject}` : "(all subjects)";
  const page = await api(`/api/trials${query({ subject, state: "completed", limit: TREND_TRIALS })}`);
  const trials = page.items.filter((t) => t.metrics).sort((a, b) => new Date(a.created_at) - new Date(b.created_at));
  trendPlot ??= linePlot($("#plot-trend"), {
    xLabel: "trial id",
    yLabel: "N · % · mm",
    integerX: true,
    series: [
      { label: "peak force [N]", points: true },
      { label: "fracture force [N]", points: true },
      { label: "RMSD [%]", points: true },
      { label: "plunge [mm]", points: true },
    ],
  });
  $("#trend-empty").hidden = trials.length > 0;
  const m = (key) => trials.map((t) => t.metrics[key] ?? null);
  trendPlot.setData([trials.map((t) => t.id), m("peak_force_n"), m("fracture_force_n"), m("rmsd_percent"), m("plunge_depth_mm")]);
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
    if (!["ArrowUp", "ArrowDown"].includes(event.key) || typingInField(event.target) || $("#view-trainee").hidden) return;
    event.preventDefault();
    setPush(Number($("#push").value) + (event.key === "ArrowUp" ? PUSH_STEP_KEYS_N : -PUSH_STEP_KEYS_N));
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

function livePlots() {
  return {
    force: linePlot($("#plot-force"), {
      xLabel: "t [s]",
      yLabel: "force [N]",
      series: [{ label: "operator force", width: 2 }, { label: "motor u" }],
    }),
    disp: linePlot($("#plot-disp"), {
      xLabel: "t [s]",
      yLabel: "position [mm]",
      series: [{ label: "reference", color: "#8a8f98", dash: [5, 4] }, { label: "actual", color: "#2a9d5b", width: 2 }],
    }),
    fd: xyPlot($("#plot-fd"), { xLabel: "position [mm]", yLabel: "force [N]", series: [{ label: "force vs position", color: "#b25ec9" }] }),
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
  const plots = livePlots();
  startTelemetry({
    onFrame: renderPhase,
    draw: (w) => {
      plots.force.setData([w.t, w.force, w.u]);
      plots.disp.setData([w.t, w.ref, w.pos]);
      plots.fd.setData([null, [w.pos, w.force]]);
    },
    onStatus: (text) => setStatus("ws", text, text === "connected" ? "ok" : "warn"),
  });
}

// -- entry ------------------------------------------------------------------------

async function main() {
  document.querySelectorAll("[data-view]").forEach((tab) => tab.addEventListener("click", () => selectView(tab.dataset.view)));
  wireTrial();
  wirePush();
  startLive();
  state.refreshTrials = await initInstructor({
    onAuthChange: (signedIn) => {
      state.signedIn = signedIn;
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
  renderTrial();
  refreshTrend($("#trial-subject").value.trim());
  pollHealth();
}

main().catch((error) => setStatus("status", `failed to start: ${errorText(error)}`, "bad"));
