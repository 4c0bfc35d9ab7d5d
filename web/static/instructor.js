// Instructor view: sign-in, parameter panels, presets, subjects and arm calibration, trial table, overlays.

import { api, errorText, query, token } from "./api.js";
import { clearErrors, fillForm, groupForm, readForm, showErrors } from "./params.js";
import { xyPlot } from "./plots.js";
import { initLab } from "./lab.js";

const GROUPS = ["tissue", "controller", "observer", "operator", "virtual_tool"];
const EXPORT_FORMATS = ["csv", "json", "mcap", "zip"];
const OVERLAY_POINTS = 2000;

const $ = (sel) => document.querySelector(sel);

/** Ask for confirmation in the page's <dialog>; resolves true on "ok". */
function confirmDialog(text) {
  const dialog = $("#confirm-dialog");
  $("#confirm-text").textContent = text;
  dialog.showModal();
  return new Promise((resolve) => dialog.addEventListener("close", () => resolve(dialog.returnValue === "ok"), { once: true }));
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

function showSignedIn(signedIn, ctx) {
  $("#login-card").hidden = signedIn;
  $("#instructor-body").hidden = !signedIn;
  ctx.onAuthChange(signedIn);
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
    await refreshAll();
  });
  $("#btn-signout").addEventListener("click", () => {
    token.clear();
    showSignedIn(false, ctx);
  });
}

// -- parameters -------------------------------------------------------------------

const forms = {};

function selectGroup(group) {
  for (const [name, form] of Object.entries(forms)) form.hidden = name !== group;
  document.querySelectorAll("#param-tabs button").forEach((b) => b.setAttribute("aria-selected", String(b.dataset.group === group)));
}

async function submitGroup(event, ctx) {
  event.preventDefault();
  const form = event.currentTarget;
  const group = form.dataset.group;
  clearErrors(form);
  try {
    const result = await api(`/api/params/${group}`, { method: "PUT", body: readForm(form), auth: true });
    fillForm(form, result.params);
    form.querySelector(".form-msg").textContent = result.applied === "now" ? "Applied." : "Applied; the controller is being redesigned.";
    if (group === "controller") renderArmSource(result.params);
    ctx.onParams(group, result.params);
  } catch (error) {
    if (error.status === 422) showErrors(form, error.detail);
    else form.querySelector(".form-msg").textContent = errorText(error);
  }
}

async function buildParamForms(ctx) {
  const schema = await api("/api/params/schema");
  const tabs = $("#param-tabs");
  for (const group of GROUPS.filter((g) => schema.properties[g])) {
    const form = groupForm(schema, group);
    form.addEventListener("submit", (event) => submitGroup(event, ctx));
    forms[group] = form;
    $("#param-forms").append(form);
    const tab = document.createElement("button");
    tab.type = "button";
    tab.role = "tab";
    tab.dataset.group = group;
    tab.textContent = group.replace("_", " ");
    tab.addEventListener("click", () => selectGroup(group));
    tabs.append(tab);
  }
  selectGroup(GROUPS[0]);
}

async function refreshParams() {
  const params = await api("/api/params");
  for (const [group, form] of Object.entries(forms)) {
    clearErrors(form);
    fillForm(form, params[group]);
  }
  renderArmSource(params.controller);
  return params;
}

// -- presets ----------------------------------------------------------------------

function presetMsg(text) {
  $("#preset-msg").textContent = text;
}

async function presetAction(name, action, ctx) {
  try {
    if (action === "load") {
      await api(`/api/presets/${encodeURIComponent(name)}/load`, { method: "POST", auth: true });
      ctx.onParamsReplaced(await refreshParams());
      presetMsg(`Loaded “${name}”.`);
    } else if (await confirmDialog(`Delete preset “${name}”?`)) {
      await api(`/api/presets/${encodeURIComponent(name)}`, { method: "DELETE", auth: true });
      presetMsg(`Deleted “${name}”.`);
    }
  } catch (error) {
    presetMsg(errorText(error));
  }
  await refreshPresets(ctx);
}

async function refreshPresets(ctx) {
  const list = $("#preset-list");
  const presets = await api("/api/presets");
  list.replaceChildren(
    ...presets.map(({ name, created_at: created }) => {
      const li = document.createElement("li");
      li.dataset.preset = name;
      const label = document.createElement("span");
      label.textContent = `${name} `;
      const when = document.createElement("small");
      when.className = "muted";
      when.textContent = new Date(created).toLocaleString();
      label.append(when);
      const load = Object.assign(document.createElement("button"), { type: "button", textContent: "Load", className: "small" });
      load.addEventListener("click", () => presetAction(name, "load", ctx));
      const del = Object.assign(document.createElement("button"), { type: "button", textContent: "Delete", className: "small danger" });
      del.addEventListener("click", () => presetAction(name, "delete", ctx));
      li.append(label, load, del);
      return li;
    }),
  );
}

async function savePreset(event, ctx) {
  event.preventDefault();
  const name = $("#preset-name").value.trim();
  try {
    await api(`/api/presets/${encodeURIComponent(name)}`, { method: "PUT", auth: true });
    presetMsg(`Saved “${name}”.`);
  } catch (error) {
    presetMsg(errorText(error));
  }
  await refreshPresets(ctx);
}

/** PUT the paper defaults for every group that differs from the current params. */
async function resetDefaults(ctx) {
  try {
    const [defaults, current] = await Promise.all([api("/api/params/defaults"), api("/api/params")]);
    const changed = GROUPS.filter((g) => JSON.stringify(defaults[g]) !== JSON.stringify(current[g]));
    for (const group of changed) await api(`/api/params/${group}`, { method: "PUT", body: defaults[group], auth: true });
    ctx.onParamsReplaced(await refreshParams());
    presetMsg(changed.length ? `Reset ${changed.join(", ")} to the paper defaults.` : "Already at the paper defaults.");
  } catch (error) {
    presetMsg(errorText(error));
  }
}

// -- trials -----------------------------------------------------------------------

const selected = new Set();
let overlayPlots = null;

function cell(text) {
  const td = document.createElement("td");
  td.textContent = text;
  return td;
}

function exportCell(id) {
  const td = document.createElement("td");
  td.className = "exports";
  for (const format of EXPORT_FORMATS) {
    const a = document.createElement("a");
    a.href = `/api/trials/${id}/export?format=${format}`;
    a.download = ""; // keep the server's file name
    a.textContent = format;
    a.dataset.format = format;
    td.append(a);
  }
  return td;
}

function overlayCell(trial) {
  const td = document.createElement("td");
  const box = Object.assign(document.createElement("input"), { type: "checkbox", checked: selected.has(trial.id) });
  box.setAttribute("aria-label", `overlay trial ${trial.id}`);
  box.addEventListener("change", () => toggleOverlay(trial.id, box.checked));
  td.append(box);
  return td;
}

function deleteCell(trial) {
  const td = document.createElement("td");
  const button = Object.assign(document.createElement("button"), { type: "button", textContent: "Delete", className: "small danger" });
  button.disabled = trial.state === "running";
  button.addEventListener("click", () => deleteTrial(trial.id));
  td.append(button);
  return td;
}

function trialRow(trial) {
  const tr = document.createElement("tr");
  tr.dataset.trial = trial.id;
  tr.append(
    overlayCell(trial),
    cell(trial.id),
    cell(trial.station),
    cell(trial.subject),
    cell(trial.condition),
    cell(trial.state),
    cell(new Date(trial.created_at).toLocaleString()),
    cell(trial.sample_count),
    cell(trial.metrics?.peak_force_n?.toFixed(2) ?? "–"),
    exportCell(trial.id),
    deleteCell(trial),
  );
  return tr;
}

async function refreshTrials() {
  const form = $("#filter-form");
  const filters = { subject: form.subject.value.trim(), state: form.state.value, station: form.station.value.trim(),
                    limit: 100 };
  try {
    const page = await api(`/api/trials${query(filters)}`);
    $("#trial-table tbody").replaceChildren(...page.items.map(trialRow));
    const unreadable = page.unreadable?.length ? `; ${page.unreadable.length} unreadable (ids ${page.unreadable.join(", ")})` : "";
    $("#table-msg").textContent = `${page.items.length} of ${page.total} trials, all stations${unreadable}`;
  } catch (error) {
    $("#table-msg").textContent = errorText(error);
  }
}

async function deleteTrial(id) {
  if (!(await confirmDialog(`Delete trial ${id} and its samples?`))) return;
  try {
    await api(`/api/trials/${id}`, { method: "DELETE", auth: true });
    selected.delete(id);
    $("#table-msg").textContent = `Deleted trial ${id}.`;
  } catch (error) {
    $("#table-msg").textContent = errorText(error);
  }
  await refreshTrials();
}

// -- overlay ----------------------------------------------------------------------

function toggleOverlay(id, on) {
  if (on) selected.add(id);
  else selected.delete(id);
  while (selected.size > 2) selected.delete(selected.values().next().value);
  refreshTrials();
  drawOverlay();
}

/** [time, force, position mm] columns of one trial's decimated samples. */
async function trialCurves(id) {
  const trial = await api(`/api/trials/${id}`);
  const every = Math.max(1, Math.ceil((trial.sample_count || 1) / OVERLAY_POINTS));
  const { fields, rows } = await api(`/api/trials/${id}/samples?every=${every}`);
  const col = (name) => rows.map((r) => r[fields.indexOf(name)]);
  return { t: col("t"), force: col("force_n"), pos: col("position_m").map((x) => (x == null ? null : x * 1000)) };
}

/** (Re)build the two overlay plots with one series per trial (uPlot cannot relabel a series). */
function overlayPlotsFor(ids) {
  overlayPlots?.force.destroy();
  overlayPlots?.disp.destroy();
  const series = ids.map((id) => ({ label: `trial ${id}` }));
  overlayPlots = {
    force: xyPlot($("#plot-ov-force"), { xLabel: "t [s]", yLabel: "force [N]", series }),
    disp: xyPlot($("#plot-ov-disp"), { xLabel: "t [s]", yLabel: "position [mm]", series }),
  };
  return overlayPlots;
}

async function drawOverlay() {
  const ids = [...selected];
  $("#overlay-ids").textContent = ids.length === 2 ? `trials ${ids[0]} and ${ids[1]}` : "tick two trials";
  if (ids.length !== 2) return;
  try {
    const [a, b] = await Promise.all(ids.map(trialCurves));
    const plots = overlayPlotsFor(ids);
    plots.force.setData([null, [a.t, a.force], [b.t, b.force]]);
    plots.disp.setData([null, [a.t, a.pos], [b.t, b.pos]]);
  } catch (error) {
    $("#overlay-ids").textContent = errorText(error);
  }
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
let subjectsCtx = null; // initInstructor's argument, told about the controller group after an arm swap

function subjectMsg(text) {
  $("#subject-msg").textContent = text;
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
  p.setAttribute("role", "status");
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
  line.setAttribute("role", msg?.error ? "alert" : "status");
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
    $("#subject-names").replaceChildren(...page.items.map((s) => Object.assign(document.createElement("option"), { value: s.name })));
    if (!page.total) subjectMsg("No subjects yet.");
    else if ($("#subject-msg").textContent === "No subjects yet.") subjectMsg("");
  } catch (error) {
    subjectMsg(errorText(error));
  }
}

/** Re-read the controller group after an arm swap: its form and the arm source follow. */
async function refreshController() {
  const params = await api("/api/params");
  if (forms.controller) fillForm(forms.controller, params.controller);
  renderArmSource(params.controller);
  subjectsCtx?.onParams("controller", params.controller);
}

async function createSubject(event) {
  event.preventDefault();
  const name = $("#subject-name").value.trim();
  try {
    await api("/api/subjects", { method: "POST", body: { name }, auth: true });
    $("#subject-name").value = "";
    subjectMsg(`Added “${name}”.`);
  } catch (error) {
    subjectMsg(errorText(error));
  }
  await refreshSubjects();
}

function numberOrNull(input) {
  return input.value.trim() === "" ? null : Number(input.value);
}

async function calibrateSubject(subject) {
  if (calibrating) return;
  const body = { duration_s: numberOrNull($("#cal-duration")), amplitude_n: numberOrNull($("#cal-amplitude")), apply: $("#cal-apply").checked };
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
    subjectMsgs.set(subject.id, { text: errorText(error), error: true });
  } finally {
    clearInterval(calibrating.timer);
    calibrating = null;
  }
  await refreshController().catch((error) => subjectMsg(errorText(error)));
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

/**
 * Set up the instructor view. `ctx` has onAuthChange(signedIn), onParams(group, params)
 * and onParamsReplaced(allParams), so the trainee view can follow the changes.
 * Returns `refreshTrials` for the caller to run when a trial changes.
 */
export async function initInstructor(ctx) {
  wireLogin(ctx);
  $("#preset-form").addEventListener("submit", (event) => savePreset(event, ctx));
  $("#btn-defaults").addEventListener("click", () => resetDefaults(ctx));
  $("#subject-form").addEventListener("submit", (event) => createSubject(event));
  $("#calibration-form").addEventListener("submit", (event) => event.preventDefault());
  $("#filter-form").addEventListener("submit", (event) => {
    event.preventDefault();
    refreshTrials();
  });
  await buildParamForms(ctx);
  initLab($("#lab-card"));
  subjectsCtx = ctx;
  refreshAll = () => Promise.all([refreshParams(), refreshPresets(ctx), refreshTrials(), refreshSubjects()]);
  const stored = token.get();
  const signedIn = Boolean(stored) && (await validToken(stored));
  if (stored && !signedIn) token.clear();
  showSignedIn(signedIn, ctx);
  if (signedIn) await refreshAll();
  return () => (token.get() ? refreshTrials() : undefined);
}
