// Training session (issue #17): the task and its instructions, the phase stepper, the subject picker with
// calibration status, Space/N keyboard flow, fracture cue and sound, and the calibration notice.

import { api, errorText, token } from "./api.js";
import { connection, onConnection } from "./connection.js";
import { onState } from "./state.js";
import { announce } from "./ui.js";

const PHASES = ["ready", "approach", "contact", "loading", "fracture", "stop", "done"];
const PHASE_TEXT = { ready: "Ready", approach: "Approach", contact: "Contact", loading: "Loading", fracture: "Fracture", stop: "Stop & release", done: "Done" };
const NEW_SUBJECT = "__new__";
const SUBJECTS_EVERY_MS = 10000;
const $ = (sel) => document.querySelector(sel);

const state = {
  trial: null, // the trial this page shows: pending, running or just finished
  subjects: [],
  calibrating: false,
  fractureShown: null, // the trial id whose fracture cue was raised
  plungeLimitMm: null, // the plunge threshold in force (the score card's), null: none set
  deepestMm: 0, // the deepest plunge of the shown trial: the frames' so far, then the scored figure
  lastPhase: "",
  onFinished: () => undefined,
  onStarted: () => undefined,
};

// -- task and phases ------------------------------------------------------------------

async function loadTask() {
  try {
    const task = await api("/api/assessment/task");
    $("#task-title").textContent = task.title;
    $("#task-instructions").textContent = task.instructions;
    $("#task-end").textContent = task.params.auto_end
      ? `The trial ends by itself ${task.params.release_hold_s} s after you release (force under ${task.params.release_force_n} N) or pull back ${task.params.retract_mm} mm, or after ${task.params.timeout_s} s.`
      : `The trial ends when you press Space (automatic end is off).`;
  } catch (error) {
    $("#task-instructions").textContent = `The task could not be loaded: ${errorText(error)}`;
  }
}

/** The plunge threshold the score card will judge by, so that the live cue agrees with it. */
async function loadPlungeLimit() {
  try {
    const th = await api("/api/assessment/thresholds");
    state.plungeLimitMm = th.items.find((t) => t.key === "plunge_depth_mm")?.upper ?? null;
  } catch {
    state.plungeLimitMm = null; // the cue then shows the depth without judging it
  }
}

/** The orbit cue: the deepest plunge past the floor, judged against the score card's plunge threshold when there is one. */
function orbitCue(plunge) {
  if (plunge <= 0.05) return { text: "Not past the floor", level: "ok" };
  const depth = `went ${plunge.toFixed(1)} mm past the floor`;
  const limit = state.plungeLimitMm;
  if (limit == null) return { text: `Tool ${depth}`, level: "warn" };
  if (plunge <= limit) return { text: `Tool ${depth} (within the ${limit.toFixed(1)} mm limit)`, level: "warn" };
  return { text: `In the orbit: ${depth} (limit ${limit.toFixed(1)} mm)`, level: "bad" };
}

function renderSteps(phase) {
  const at = PHASES.indexOf(phase);
  for (const li of document.querySelectorAll("#phase-steps li")) {
    const i = PHASES.indexOf(li.dataset.step);
    li.dataset.state = at < 0 ? "" : i < at ? "past" : i === at ? "now" : "";
    if (i === at) li.setAttribute("aria-current", "step");
    else li.removeAttribute("aria-current");
  }
  $("#phase-steps").dataset.phase = phase;
}

// -- fracture cue and sound ----------------------------------------------------------

let audio = null;

function beep() {
  if (!$("#sound-toggle").checked) return;
  audio ??= new AudioContext();
  const osc = audio.createOscillator();
  const gain = audio.createGain();
  osc.frequency.value = 880;
  gain.gain.setValueAtTime(0.25, audio.currentTime);
  gain.gain.exponentialRampToValueAtTime(0.001, audio.currentTime + 0.25);
  osc.connect(gain).connect(audio.destination);
  osc.start();
  osc.stop(audio.currentTime + 0.25);
}

function renderCue(frame) {
  const cue = $("#fracture-cue");
  const phase = frame.task_phase;
  if (frame.trial_id == null) return; // the cue of the last trial stays until the next one starts
  if (frame.fracture_t != null && state.fractureShown !== frame.trial_id) {
    state.fractureShown = frame.trial_id;
    state.deepestMm = 0;
    cue.hidden = false;
    cue.dataset.level = "alarm";
    announce("Fracture: stop and release.");
    beep();
  }
  if (cue.hidden) return;
  state.deepestMm = Math.max(state.deepestMm, frame.plunge_mm ?? 0);
  const released = phase === "stop" || phase === "done";
  cue.dataset.level = released ? "done" : "alarm";
  $("#cue-text").textContent = released ? "Released" : "Fracture — stop and release!";
  renderOrbit();
}

function renderOrbit() {
  const orbit = orbitCue(state.deepestMm);
  $("#cue-orbit").textContent = orbit.text;
  $("#cue-orbit").dataset.level = orbit.level;
}

/** A finished trial's cue shows the plunge it was scored on (the whole record's, not the frames' sample of it). */
function showScoredPlunge(trial) {
  const scored = trial.metrics?.trainee?.plunge_depth_mm;
  if (scored == null || state.fractureShown !== trial.id || $("#fracture-cue").hidden) return;
  state.deepestMm = scored;
  renderOrbit();
}

function clearStale() {
  $("#fracture-cue").hidden = true;
  state.fractureShown = null;
  renderSteps("");
  $("#trial-error").textContent = "";
}

/** Per telemetry frame (from app.js). */
export function onFrame(frame) {
  const phase = frame.trial_id != null ? frame.task_phase : state.trial?.state === "completed" ? "done" : "";
  if (phase !== state.lastPhase) {
    state.lastPhase = phase;
    renderSteps(phase);
  }
  renderCue(frame);
}

// -- subjects ---------------------------------------------------------------------------

function calibrationText(cal) {
  const when = new Date(cal.calibrated_at).toLocaleString([], { dateStyle: "medium", timeStyle: "short" });
  const quality = cal.converged ? (cal.applied ? "converged, applied" : "converged") : "did not converge";
  return `${when} (${quality}${cal.station ? `, ${cal.station}` : ""})`;
}

/** The subject's calibration status and history (GET /api/subjects/{id}/calibrations), newest first. */
async function renderHistory(subject) {
  const info = $("#session-subject-info");
  if (!subject.calibration) {
    info.textContent = "Arm not calibrated: an instructor can calibrate it (Instructor › Subjects).";
    return;
  }
  const history = await api(`/api/subjects/${subject.id}/calibrations`).catch(() => [subject.calibration]);
  if ($("#session-subject").value !== subject.name) return;
  const items = [...history].reverse();
  info.textContent = `Arm calibrated ${items.length}×: ${items.slice(0, 3).map(calibrationText).join(" · ")}${items.length > 3 ? " · …" : ""}`;
}

async function loadSubjects() {
  try {
    state.subjects = (await api("/api/subjects")).items;
  } catch {
    return; // the status bar reports an unreachable server
  }
  renderSubjects();
}

function renderSubjects() {
  const select = $("#session-subject");
  // A refresh (e.g. on reconnection) must not take a trainee out of typing a new subject's name.
  const chosen = select.value || (localStorage.getItem("sinusim.subject") ?? "");
  const names = state.subjects.map((s) => s.name);
  if (chosen && chosen !== NEW_SUBJECT && !names.includes(chosen)) names.push(chosen); // typed in place: created with its first trial
  const options = [["", "— no subject —"], ...names.map((n) => {
    const s = state.subjects.find((x) => x.name === n);
    return [n, s ? `${n} · ${s.calibration ? (s.calibration.converged ? "calibrated" : "calibration not converged") : "not calibrated"}` : `${n} · new`];
  }), [NEW_SUBJECT, "+ New subject…"]];
  select.replaceChildren(...options.map(([value, label]) => new Option(label, value)));
  select.value = chosen;
  renderSubjectInfo();
}

function renderSubjectInfo() {
  const name = $("#session-subject").value;
  $("#new-subject-row").hidden = name !== NEW_SUBJECT;
  const s = state.subjects.find((x) => x.name === name);
  if (s) {
    renderHistory(s);
    return;
  }
  $("#session-subject-info").textContent = name === NEW_SUBJECT ? "" : name ? "New subject: added with the first trial." : "Trials without a subject are not on any learning curve.";
}

async function addSubject() {
  const name = $("#new-subject-name").value.trim();
  if (!name) return;
  try {
    if (token.get()) await api("/api/subjects", { method: "POST", body: { name }, auth: true });
  } catch (error) {
    if (error.status !== 409) {
      $("#trial-error").textContent = errorText(error);
      return;
    }
  }
  localStorage.setItem("sinusim.subject", name);
  $("#new-subject-name").value = "";
  $("#session-subject").value = ""; // out of "new subject": the list re-renders with the stored name chosen
  await loadSubjects();
  $("#session-subject").value = name;
  renderSubjectInfo();
  subjectChanged();
}

function subjectChanged() {
  const name = $("#session-subject").value;
  if (name !== NEW_SUBJECT) {
    localStorage.setItem("sinusim.subject", name);
    document.dispatchEvent(new CustomEvent("sinusim:subject", { detail: { name, subject: state.subjects.find((s) => s.name === name) } }));
  }
  renderSubjectInfo();
}

/** The subject chosen now: { name, subject } (subject is null for a new or empty name). */
export function currentSubject() {
  const name = $("#session-subject").value;
  return { name: name === NEW_SUBJECT ? "" : name, subject: state.subjects.find((s) => s.name === name) ?? null };
}

// -- trial flow -------------------------------------------------------------------------

function renderTrial() {
  const t = state.trial;
  const st = t?.state;
  const online = connection.online;
  const info = $("#trial-info");
  if (!online) {
    info.textContent = t ? `No connection: trial ${t.id} was ${st} when the connection dropped; its state shows again on reconnection.` : "No connection to the rig.";
    info.dataset.state = "unknown";
  } else {
    // The state arrives on changes only: a running trial's count would be stale, so it shows once the trial ends.
    info.textContent = t
      ? `Trial ${t.id} · ${t.subject || "no subject"}${t.condition ? ` · ${t.condition}` : ""} · ${st === "pending" ? "ready: press Space to start" : st}${t.sample_count && st !== "running" ? ` · ${t.sample_count} samples` : ""}`
      : "No trial yet: press Space to start one.";
    info.dataset.state = st ?? "";
  }
  const busy = state.calibrating || !online;
  $("#btn-start").disabled = busy || st === "running";
  $("#btn-stop").disabled = !online || st !== "running";
  $("#btn-next").disabled = busy || st === "running" || st === "pending";
  $("#btn-abort").disabled = !online || (st !== "running" && st !== "pending");
  $("#session-subject").disabled = st === "running" || st === "pending";
  $("#session-condition").disabled = st === "running" || st === "pending";
}

function setTrial(trial) {
  const previous = state.trial;
  state.trial = trial;
  renderTrial();
  const changed = previous?.id !== trial.id || previous?.state !== trial.state;
  if (changed && trial.state === "running") {
    loadPlungeLimit(); // the instructor may have changed it since the last trial
    announce(`Trial ${trial.id} started.`);
    state.onStarted(trial);
  }
  if (changed && (trial.state === "completed" || trial.state === "aborted") && trial.metrics) {
    showScoredPlunge(trial);
    state.onFinished(trial);
  }
}

async function createTrial() {
  const { name } = currentSubject();
  const body = { subject: name, condition: $("#session-condition").value.trim(), notes: "" };
  const trial = await api("/api/trials", { method: "POST", body });
  if (name && !state.subjects.some((s) => s.name === name)) loadSubjects();
  return trial;
}

async function act(action) {
  $("#trial-error").textContent = "";
  try {
    if (action === "start") {
      let trial = state.trial?.state === "pending" ? state.trial : null;
      if (!trial) {
        clearStale();
        trial = await createTrial();
      }
      clearStale();
      setTrial(await api(`/api/trials/${trial.id}/start`, { method: "POST" }));
    } else if (action === "next") {
      clearStale();
      setTrial(await createTrial());
      state.onStarted(null);
    } else {
      setTrial(await api(`/api/trials/${state.trial.id}/${action}`, { method: "POST" }));
    }
  } catch (error) {
    $("#trial-error").textContent = errorText(error);
  }
}

function typing(target) {
  return target.closest?.("input:not([type=range]), textarea, select, [contenteditable]");
}

/** Where the Space shortcut (Start/Stop) applies: nothing focused (the page), the push slider (no Space action of its
 * own), or a Start/Stop button that is disabled while focused. Anywhere else Space is the focused control's own:
 * it presses that button, ticks that checkbox, opens that list. */
function spaceIsShortcut(target) {
  if (!target || target === document.body || target === document.documentElement) return true;
  if (target.id === "push") return true;
  return (target.id === "btn-start" || target.id === "btn-stop") && target.disabled;
}

function wireKeys() {
  document.addEventListener("keydown", (event) => {
    if ($("#view-trainee").hidden || event.defaultPrevented || event.ctrlKey || event.metaKey || event.altKey) return;
    if (event.code === "Space") {
      if (!spaceIsShortcut(event.target)) return;
      event.preventDefault();
      if (event.repeat) return; // a held Space must not start and stop in turn
      // The shortcut is the button's: never more than what a click on it could do (offline, calibrating: nothing).
      if (state.trial?.state === "running") {
        if (!$("#btn-stop").disabled) act("stop");
      } else if (!$("#btn-start").disabled) act("start");
    } else if (event.key === "n" || event.key === "N") {
      if (typing(event.target) || event.repeat) return;
      if (!$("#btn-next").disabled) act("next");
    }
  });
}

/** Per server state (state.js): follow the server's trial and a running calibration. */
async function followState(server) {
  const cal = server.calibration ?? { running: false, progress: 0 };
  if (cal.running && !state.calibrating) announce("Arm calibration running: hold the tool loosely.");
  const calibrationEnded = state.calibrating && !cal.running;
  state.calibrating = cal.running;
  if (calibrationEnded) { // the subject's new calibration at once, not at the next poll
    loadSubjects();
    setTimeout(loadSubjects, 1000);
  }
  $("#calibration-banner").hidden = !cal.running;
  $("#calibration-progress").value = cal.progress;
  $("#calibration-percent").textContent = `${Math.round(cal.progress * 100)} %`;
  const ref = server.trial;
  const ours = state.trial;
  if (ref && (ref.id !== ours?.id || ref.state !== ours?.state)) {
    const trial = await api(`/api/trials/${ref.id}`).catch(() => null);
    if (trial) setTrial(trial);
  } else renderTrial();
}

/** Wire the session card; `onStarted(trial|null)` when a trial starts or a new one is prepared, `onFinished(trial)` when one ends. */
export function initSession({ onStarted, onFinished }) {
  state.onStarted = onStarted;
  state.onFinished = onFinished;
  for (const action of ["start", "stop", "next", "abort"]) $(`#btn-${action}`).addEventListener("click", () => act(action));
  $("#session-subject").addEventListener("change", subjectChanged);
  $("#btn-add-subject").addEventListener("click", addSubject);
  $("#new-subject-name").addEventListener("keydown", (event) => {
    if (event.key === "Enter") {
      event.preventDefault();
      addSubject();
    }
  });
  const sound = $("#sound-toggle");
  sound.checked = localStorage.getItem("sinusim.sound") === "on";
  sound.addEventListener("change", () => localStorage.setItem("sinusim.sound", sound.checked ? "on" : "off"));
  $("#session-condition").value = localStorage.getItem("sinusim.condition") ?? "";
  $("#session-condition").addEventListener("change", (e) => localStorage.setItem("sinusim.condition", e.target.value.trim()));
  wireKeys();
  onState((server) => followState(server));
  onConnection(() => renderTrial());
  loadTask();
  loadPlungeLimit();
  loadSubjects().then(subjectChanged);
  setInterval(loadSubjects, SUBJECTS_EVERY_MS);
  renderSteps("");
  renderTrial();
}
