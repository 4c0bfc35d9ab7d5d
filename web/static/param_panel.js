// Instructor: the parameters card (tabs of group forms, diffs, redesign progress, confirmation).
//
//   initParamPanel({ onParams }) -> { refresh }   build the forms from the schema; onParams(allParams)
//                                                 after every change (another tab's included)
//
// Every form shows the server's values: re-read on sign-in, on reconnection and whenever the
// state's `params_version` changes (an apply here, in another tab, a preset, a calibration).
// Fields being edited keep the user's text until applied. A change while a trial runs asks for
// confirmation first (it is recorded as a `params` event of the trial, by the server).

import { api, errorText } from "./api.js";
import { connection, onConnection } from "./connection.js";
import { checkForm, clearErrors, fillForm, groupForm, markDiffs, readForm, showErrors } from "./params.js";
import { onState, serverState } from "./state.js";
import { $, $$, confirmDialog, el } from "./ui.js";

/** Tabs in the order an instructor tunes them; each holds one or more groups (one form each). */
const TABS = [
  { id: "tissue", label: "Tissue", groups: ["tissue"] },
  { id: "controller", label: "Controller", groups: ["controller", "observer"] },
  { id: "virtual_tool", label: "Virtual tool", groups: ["virtual_tool"] },
  { id: "operator", label: "Simulated operator", groups: ["operator"] },
  { id: "task", label: "Task", groups: ["task"] },
];
const GROUP_WORDS = { tissue: "the tissue", controller: "the controller", observer: "the observer", virtual_tool: "the virtual tool", operator: "the simulated operator", task: "the task" };
const REDESIGN_GROUPS = new Set(["controller", "observer"]);

const forms = {};
let defaults = null;
let current = null;
let presetParams = null; // { name, params } of the active preset
let onParamsFn = () => undefined;
let seenVersion = null;
let redesignSince = null;

function selectTab(id) {
  for (const tab of TABS) $(`#param-panel-${tab.id}`).hidden = tab.id !== id;
  $$("#param-tabs button").forEach((b) => b.setAttribute("aria-selected", String(b.dataset.tab === id)));
}

function buildTabs(schema) {
  const known = new Set(TABS.flatMap((t) => t.groups));
  for (const group of Object.keys(schema.properties)) {
    if (!known.has(group)) TABS.push({ id: group, label: group.replace(/_/g, " "), groups: [group] });
  }
  for (const tab of TABS) {
    const panel = el("div", { id: `param-panel-${tab.id}`, role: "tabpanel", "aria-labelledby": `param-tab-${tab.id}` });
    for (const group of tab.groups.filter((g) => schema.properties[g])) {
      const form = groupForm(schema, group, defaults[group]);
      if (tab.groups.length > 1) form.prepend(el("h3", { class: "group-title", text: group === "observer" ? "Observer" : tab.label }));
      if (REDESIGN_GROUPS.has(group)) form.querySelector(".buttons").after(el("p", { class: "redesign-status", hidden: true }));
      form.addEventListener("submit", (event) => submitGroup(event));
      forms[group] = form;
      panel.append(form);
    }
    $("#param-forms").append(panel);
    const button = el("button", { type: "button", role: "tab", id: `param-tab-${tab.id}`, "data-tab": tab.id, "aria-controls": `param-panel-${tab.id}` },
      el("span", { text: tab.label }), el("span", { class: "tab-count" }));
    button.addEventListener("click", () => selectTab(tab.id));
    button.addEventListener("keydown", (event) => {
      if (!["ArrowLeft", "ArrowRight"].includes(event.key)) return;
      const i = TABS.findIndex((t) => t.id === tab.id);
      const next = TABS[(i + (event.key === "ArrowRight" ? 1 : TABS.length - 1)) % TABS.length];
      selectTab(next.id);
      $(`#param-tab-${next.id}`).focus();
    });
    $("#param-tabs").append(button);
  }
  selectTab(TABS[0].id);
}

async function submitGroup(event) {
  event.preventDefault();
  const form = event.currentTarget;
  const group = form.dataset.group;
  clearErrors(form);
  if (!checkForm(form)) return; // nothing is sent with a value out of range, empty or unreadable
  const trial = serverState.current?.trial;
  if (trial?.state === "running" && group !== "task") { // the task applies from the next start: nothing changes now
    const ok = await confirmDialog(`Trial ${trial.id} is running. Change ${GROUP_WORDS[group] ?? group} now? The trainee feels it at once, and the change is recorded in the trial's events.`, "Apply now");
    if (!ok) {
      form.querySelector(".form-msg").textContent = "Not applied.";
      return;
    }
  }
  try {
    const result = await api(`/api/params/${group}`, { method: "PUT", body: readForm(form), auth: true });
    fillForm(form, result.params);
    if (result.applied === "redesigning") redesignSince = Date.now();
    form.querySelector(".form-msg").textContent = {
      now: "Applied.",
      next_trial: "Saved: it applies from the next trial (the running one keeps its task).",
    }[result.applied] ?? "Applied; the controller is being redesigned (see below).";
    await refresh({ force: false });
  } catch (error) {
    if (error.status === 422) showErrors(form, error.detail);
    else {
      form.querySelector(".form-msg").textContent = errorText(error);
      form.querySelector(".form-msg").classList.add("error");
    }
  }
}

async function loadPreset(name) {
  if (!name) return null;
  if (presetParams?.name === name) return presetParams;
  try {
    presetParams = { name, params: await api(`/api/presets/${encodeURIComponent(name)}`) };
  } catch {
    presetParams = null;
  }
  return presetParams;
}

function renderSummary(changedTotal) {
  const preset = serverState.current?.preset;
  $("#preset-active").textContent = preset ? `“${preset.name}”${preset.modified ? " (changed since)" : ""}` : "none";
  const parts = [preset ? `Active preset: “${preset.name}”${preset.modified ? ", with changes since it was loaded or saved" : ""}.` : "No preset loaded."];
  parts.push(changedTotal ? `${changedTotal} value${changedTotal === 1 ? "" : "s"} differ${changedTotal === 1 ? "s" : ""} from the paper's defaults (marked).` : "All values are the paper's defaults.");
  $("#params-summary").textContent = parts.join(" ");
}

/** Re-read the applied params and mark what differs from the defaults and the active preset. */
async function refresh({ force = true } = {}) {
  current = await api("/api/params");
  const preset = await loadPreset(serverState.current?.preset?.name);
  let total = 0;
  for (const tab of TABS) {
    let count = 0;
    for (const group of tab.groups) {
      const form = forms[group];
      if (!form) continue;
      fillForm(form, current[group], { force });
      count += markDiffs(form, { values: current[group], defaults: defaults[group], preset: preset?.params[group], presetName: preset?.name });
    }
    $(`#param-tab-${tab.id} .tab-count`).textContent = count ? ` · ${count} changed` : "";
    total += count;
  }
  renderSummary(total);
  onParamsFn(current);
  return current;
}

function renderRedesign(redesign) {
  if (redesign.state === "running" && redesignSince === null) redesignSince = Date.now();
  for (const group of REDESIGN_GROUPS) {
    const line = forms[group]?.querySelector(".redesign-status");
    if (!line) continue;
    line.hidden = redesign.state === "idle";
    line.dataset.state = redesign.state;
    if (redesign.state === "running") {
      const seconds = Math.round((Date.now() - (redesignSince ?? Date.now())) / 1000);
      line.replaceChildren(el("progress", { max: "1", value: String(redesign.progress) }),
        ` Redesigning the controller (${seconds} s so far); the current one stays in use until it is ready.`);
    } else if (redesign.state === "done") {
      line.textContent = `Done: ${redesign.detail}; the new controller is in use.`;
    } else if (redesign.state === "failed") {
      line.textContent = `The redesign failed; the previous controller stays in use. ${redesign.error}`;
    }
  }
  if (redesign.state !== "running") redesignSince = null;
}

export async function initParamPanel({ onParams }) {
  onParamsFn = onParams;
  const [schema, dflts] = await Promise.all([api("/api/params/schema"), api("/api/params/defaults")]);
  defaults = dflts;
  buildTabs(schema);
  onState((state, previous) => {
    renderRedesign(state.redesign);
    const presetChanged = JSON.stringify(state.preset) !== JSON.stringify(previous?.preset);
    if (presetChanged || state.preset?.name !== presetParams?.name) presetParams = null;
    if (state.params_version !== seenVersion || presetChanged) {
      seenVersion = state.params_version;
      if (current !== null && connection.online) refresh({ force: false }).catch(() => undefined);
    }
  });
  onConnection((online) => {
    if (online && current !== null) refresh({ force: false }).catch(() => undefined);
  });
  setInterval(() => serverState.current && renderRedesign(serverState.current.redesign), 1000);
  return { refresh };
}
