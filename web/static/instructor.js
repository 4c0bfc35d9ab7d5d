// Instructor view: sign-in, subjects and arm calibration, and the wiring of the other instructor cards
// (param_panel.js, presets.js, trials.js, overlay.js).
//
//   initInstructor(ctx) -> { refreshTrials }   ctx: { onAuthChange(signedIn), onParams(allParams) }

import { api, errorText, token } from "./api.js";
import { onConnection } from "./connection.js";
import { initOverlay } from "./overlay.js";
import { initParamPanel } from "./param_panel.js";
import { initPresets } from "./presets.js";
import { initTrials } from "./trials.js";
import { $, checkNumber, confirmDialog, setMessage } from "./ui.js";
import { initLab } from "./lab.js";

/** How often the signed-in console re-reads the subjects and presets, which other stations may change [ms]. */
const CATALOG_EVERY_MS = 10000;

let paramPanel = null;
let signedIn = false;

function cell(text) {
  const td = document.createElement("td");
  td.textContent = text;
  return td;
}

// -- sign-in ----------------------------------------------------------------------

async function validToken(value) {
  try {
    await api("/api/auth/check", { authToken: value });
    return true;
  } catch {
    return false;
  }
}

function showSignedIn(value, ctx) {
  signedIn = value;
  $("#login-card").hidden = value;
  $("#instructor-body").hidden = !value;
  ctx.onAuthChange(value);
}

function wireLogin(ctx) {
  $("#login-form").addEventListener("submit", async (event) => {
    event.preventDefault();
    const value = $("#token-input").value.trim();
    if (!(await validToken(value))) {
      $("#login-error").textContent = "That token was not accepted.";
      return;
    }
    token.set(value);
    $("#login-error").textContent = "";
    $("#token-input").value = "";
    showSignedIn(true, ctx);
    // Keyboard focus stays in the view: on its first control, not lost on <body> with the hidden form.
    $("#btn-signout").focus();
    await refreshAll();
  });
  $("#btn-signout").addEventListener("click", () => {
    token.clear();
    showSignedIn(false, ctx);
    $("#token-input").focus();
  });
}

// -- subjects and arm calibration ---------------------------------------------------

/** The arm fields of eq (33): [key, symbol, unit]. */
const ARM_FIELDS = [
  ["mass_kg", "m", "kg"],
  ["k1_n_per_m", "k1", "N/m"],
  ["k2_n_per_m", "k2", "N/m"],
  ["b1_n_s_per_m", "b1", "N·s/m"],
  ["b2_n_s_per_m", "b2", "N·s/m"],
];
const COUNTDOWN_MS = 250;

const subjectMsgs = new Map(); // subject id -> { text, error } of its last action
let calibrating = null; // { id, durationS, startedAt, timer } while a calibration request is pending
let armSource = "";
let subjects = []; // the last GET /api/subjects items

function subjectMsg(text, error = false) {
  setMessage($("#subject-msg"), text, error);
}

/** Show where the controller's arm comes from (controller.arm_source). */
function renderArmSource(controller) {
  armSource = controller?.arm_source ?? "";
  $("#arm-source").textContent = armSource === "table-3" ? "Table 3 (mean arm)" : armSource || "–";
  $("#arm-source").dataset.source = armSource;
  renderSubjects(); // "applied" follows the arm in use
}

/** True when the controller now assumes this subject's calibrated arm. */
function inUse(subject) {
  return armSource.startsWith(`subject ${subject.name}, calibrated `);
}

function armText(arm) {
  return ARM_FIELDS.map(([key, sym, unit]) => `${sym} ${arm[key].toPrecision(4)} ${unit}`).join(", ");
}

function stdText(value) {
  return typeof value === "number" && value < 1e8 ? `±${(value * 100).toFixed(1)} %` : "±∞";
}

function armTable(cal) {
  const table = document.createElement("table");
  table.className = "arm-table";
  const head = document.createElement("tr");
  head.append(...["", "estimate", "unit", "rel. std"].map((t) => Object.assign(document.createElement("th"), { textContent: t })));
  table.append(head);
  for (const [key, sym, unit] of ARM_FIELDS) {
    const tr = document.createElement("tr");
    tr.dataset.param = key;
    tr.append(cell(sym), cell(cal.arm[key].toPrecision(4)), cell(unit), cell(stdText(cal.relative_std[key])));
    table.append(tr);
  }
  return table;
}

function statusLine(subject) {
  const cal = subject.calibration;
  const p = document.createElement("p");
  p.className = "cal-status";
  p.dataset.calibrated = String(Boolean(cal));
  if (!cal) {
    p.textContent = "not calibrated";
    return p;
  }
  const current = inUse(subject);
  p.dataset.converged = String(cal.converged);
  p.dataset.applied = String(cal.applied && current);
  const chip = (text, level) => Object.assign(document.createElement("span"), { className: `chip ${level}`, textContent: text });
  p.append(
    chip(cal.converged ? "converged" : "not converged", cal.converged ? "ok" : "warn"),
    " ",
    current ? chip("applied", "ok") : chip(cal.applied ? "applied earlier, not in use" : "not applied", "muted"),
  );
  return p;
}

function calibrationDetails(cal) {
  const box = document.createElement("div");
  box.className = "cal-details";
  const summary = document.createElement("small");
  summary.className = "muted";
  summary.textContent = `fit ${cal.fit_percent.toFixed(1)} % · ambiguity ${cal.ambiguity.toFixed(2)} · ${cal.duration_s} s at ${cal.amplitude_n} N · ${new Date(cal.calibrated_at).toLocaleString()}`;
  const detail = document.createElement("p");
  detail.className = "cal-detail";
  detail.textContent = cal.detail;
  box.append(armTable(cal), summary, detail);
  if (cal.alternative) {
    const alt = document.createElement("p");
    alt.className = "muted";
    alt.textContent = `Another arm fits as well: ${armText(cal.alternative)}`;
    box.append(alt);
  }
  return box;
}

/** The progress line of a pending calibration, updated by the countdown. */
function progressLine() {
  const p = document.createElement("p");
  p.className = "cal-progress hint";
  const bar = document.createElement("progress");
  bar.max = calibrating.durationS || 1;
  const text = document.createElement("span");
  p.append(bar, " ", text);
  updateProgress(p);
  return p;
}

function updateProgress(p) {
  const elapsed = (Date.now() - calibrating.startedAt) / 1000;
  const left = Math.max(0, Math.ceil(calibrating.durationS - elapsed));
  p.dataset.remaining = String(left);
  p.querySelector("progress").value = Math.min(elapsed, calibrating.durationS || 1);
  p.querySelector("span").textContent = left > 0
    ? `Calibrating: ${left} s left. The trainee holds the tool loosely and lets it move.`
    : "Identifying the arm and re-designing the controller…";
}

function subjectItem(subject) {
  const li = document.createElement("li");
  li.dataset.subject = subject.name;
  li.dataset.id = subject.id;
  const head = document.createElement("div");
  head.className = "subject-head";
  const name = Object.assign(document.createElement("strong"), { textContent: subject.name });
  const busy = calibrating !== null;
  const mine = calibrating?.id === subject.id;
  const button = (text, cls, action, disabled) => {
    const b = Object.assign(document.createElement("button"), { type: "button", textContent: text, className: `small ${cls}` });
    b.disabled = disabled;
    b.dataset.needsServer = "";
    b.addEventListener("click", action);
    return b;
  };
  head.append(
    name,
    button(mine ? "Calibrating…" : "Calibrate", "calibrate", () => calibrateSubject(subject), busy),
    button("Apply", "secondary apply", () => applySubject(subject), mine || !subject.calibration),
    button("Delete", "danger delete", () => deleteSubject(subject), mine),
  );
  li.append(head, statusLine(subject));
  if (mine) li.append(progressLine());
  const msg = subjectMsgs.get(subject.id);
  const line = document.createElement("p");
  line.className = msg?.error ? "subject-error error" : "subject-result muted";
  line.textContent = msg?.text ?? "";
  li.append(line);
  if (subject.calibration) li.append(calibrationDetails(subject.calibration));
  return li;
}

function renderSubjects() {
  $("#subject-list").replaceChildren(...subjects.map(subjectItem));
}

async function refreshSubjects() {
  try {
    const page = await api("/api/subjects");
    subjects = page.items;
    renderSubjects();
    if (!page.total) subjectMsg("No subjects yet.");
    else if ($("#subject-msg").textContent === "No subjects yet.") subjectMsg("");
  } catch (error) {
    subjectMsg(errorText(error), true);
  }
}

/** Re-read the params after an arm swap: the controller form and the arm source follow. */
async function refreshController() {
  await paramPanel?.refresh({ force: false });
}

async function createSubject(event) {
  event.preventDefault();
  const name = $("#subject-name").value.trim();
  if (!name) {
    subjectMsg("Type the subject's name.", true);
    $("#subject-name").focus();
    return;
  }
  try {
    await api("/api/subjects", { method: "POST", body: { name }, auth: true });
    $("#subject-name").value = "";
    subjectMsg(`Added “${name}”.`);
  } catch (error) {
    subjectMsg(error.status === 409 ? `A subject named “${name}” already exists.` : errorText(error, { name: "Name" }), true);
  }
  await refreshSubjects();
}

/** The calibration form's values, checked against its limits (the server's: docs/API.md); errors for people. */
const CAL_FIELDS = [
  ["duration_s", "#cal-duration", "Duration", { min: 20, max: 120, unit: "s" }],
  ["amplitude_n", "#cal-amplitude", "Amplitude", { exclusiveMin: 0, max: 2, unit: "N" }],
];
const CAL_LABELS = { duration_s: "Duration", amplitude_n: "Amplitude" };

function calibrationBody() {
  const body = { apply: $("#cal-apply").checked };
  const errors = [];
  for (const [key, sel, label, rule] of CAL_FIELDS) {
    const { value, error } = checkNumber($(sel).value, rule);
    $(sel).setAttribute("aria-invalid", String(Boolean(error)));
    if (error) errors.push(`${label}: ${error}`);
    else body[key] = value;
  }
  return { body, errors };
}

async function calibrateSubject(subject) {
  if (calibrating) return;
  const { body, errors } = calibrationBody();
  if (errors.length) {
    subjectMsgs.set(subject.id, { text: `Not started. ${errors.join("; ")}.`, error: true });
    renderSubjects();
    return;
  }
  calibrating = { id: subject.id, durationS: Number.isFinite(body.duration_s) ? body.duration_s : 0, startedAt: Date.now(), timer: null };
  calibrating.timer = setInterval(() => {
    const p = document.querySelector(`#subject-list li[data-id="${subject.id}"] .cal-progress`);
    if (p) updateProgress(p);
  }, COUNTDOWN_MS);
  subjectMsgs.delete(subject.id);
  renderSubjects();
  try {
    const result = await api(`/api/subjects/${subject.id}/calibrate`, { method: "POST", body, auth: true });
    const cal = result.calibration;
    subjectMsgs.set(subject.id, { text: `Calibrated: ${cal.converged ? "converged" : "did not converge"}, ${cal.applied ? "applied" : "not applied"}.` });
  } catch (error) {
    subjectMsgs.set(subject.id, { text: errorText(error, CAL_LABELS), error: true });
  } finally {
    clearInterval(calibrating.timer);
    calibrating = null;
  }
  await refreshController().catch((error) => subjectMsg(errorText(error), true));
  await refreshSubjects();
}

async function applySubject(subject) {
  try {
    const result = await api(`/api/subjects/${subject.id}/apply`, { method: "POST", auth: true });
    subjectMsgs.set(subject.id, { text: result.calibration.detail });
  } catch (error) {
    subjectMsgs.set(subject.id, { text: errorText(error), error: true });
  }
  await refreshController().catch((error) => subjectMsg(errorText(error)));
  await refreshSubjects();
}

async function deleteSubject(subject) {
  if (!(await confirmDialog(`Delete subject “${subject.name}” and its calibration? Its trials keep the arm they recorded.`))) return;
  try {
    await api(`/api/subjects/${subject.id}`, { method: "DELETE", auth: true });
    subjectMsgs.delete(subject.id);
    subjectMsg(`Deleted “${subject.name}”.`);
  } catch (error) {
    subjectMsgs.set(subject.id, { text: errorText(error), error: true });
  }
  await refreshSubjects();
}

// -- entry ------------------------------------------------------------------------

let refreshAll = async () => {};

/** Set up the instructor view; returns `refreshTrials` for the caller to run when a trial changes. */
export async function initInstructor(ctx) {
  wireLogin(ctx);
  $("#subject-form").addEventListener("submit", (event) => createSubject(event));
  $("#calibration-form").addEventListener("submit", (event) => event.preventDefault());
  paramPanel = await initParamPanel({
    onParams: (params) => {
      renderArmSource(params.controller);
      ctx.onParams(params);
    },
  });
  const presets = initPresets({ refreshParams: () => paramPanel.refresh({ force: false }) });
  let overlay = null;
  const trials = initTrials({ onSelection: (ids) => overlay?.show(ids), visible: () => signedIn });
  overlay = initOverlay({ onClear: () => trials.clearSelection() });
  refreshAll = () => Promise.all([paramPanel.refresh(), presets.refresh(), trials.refresh(), refreshSubjects()]);
  onConnection((online) => {
    if (online && signedIn) refreshAll().catch(() => undefined);
  });
  initLab($("#lab-card"));
  setInterval(() => { // what the other stations of a lab add or delete (nothing pushes it here)
    const busy = ["#subject-list", "#preset-list"].some((sel) => $(sel).contains(document.activeElement));
    if (!signedIn || document.hidden || $("#view-instructor").hidden || busy) return;
    refreshSubjects();
    presets.refresh();
  }, CATALOG_EVERY_MS);
  const stored = token.get();
  const valid = Boolean(stored) && (await validToken(stored));
  if (stored && !valid) token.clear();
  showSignedIn(valid, ctx);
  if (valid) await refreshAll();
  return { refreshTrials: () => (signedIn ? trials.refresh() : undefined) };
}
