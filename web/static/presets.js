// Instructor: the presets card (save the current params, load, delete, reset to the paper's defaults).
//
//   initPresets({ refreshParams }) -> { refresh }
//
// The active preset is the server's (state.preset); it is marked in the list and named in the
// parameters card, with whether the params changed since.

import { api, errorText } from "./api.js";
import { onState } from "./state.js";
import { $, confirmDialog, el, setMessage } from "./ui.js";

let refreshParams = async () => undefined;
let presets = [];
let active = null;

const msg = (text, error = false) => setMessage($("#preset-msg"), text, error);
const NAME_RULE = /^[A-Za-z0-9 _.\-]+$/;
const NAME_HELP = "letters, digits, spaces, _ . and -, at most 100 characters";

function render() {
  $("#preset-list").replaceChildren(...presets.map(({ name, created_at: created }) => {
    const isActive = active?.name === name;
    const load = el("button", { type: "button", class: "small", "data-needs-server": true, text: "Load", "aria-label": `Load preset ${name}` });
    load.addEventListener("click", () => action(name, "load"));
    const del = el("button", { type: "button", class: "small danger", "data-needs-server": true, text: "Delete", "aria-label": `Delete preset ${name}` });
    del.addEventListener("click", () => action(name, "delete"));
    return el("li", { "data-preset": name, "data-active": isActive ? "true" : undefined },
      el("span", {}, el("span", { class: "preset-name", text: name }), isActive ? el("span", { class: "chip ok", text: active.modified ? "active, changed" : "active" }) : null,
        " ", el("small", { class: "muted", text: new Date(created).toLocaleString() })),
      load, del);
  }));
}

async function refresh() {
  try {
    presets = await api("/api/presets");
  } catch (error) {
    msg(errorText(error), true);
  }
  render();
}

async function action(name, kind) {
  try {
    if (kind === "load") {
      const result = await api(`/api/presets/${encodeURIComponent(name)}/load`, { method: "POST", auth: true });
      msg(`Loaded “${name}”${result.applied === "redesigning" ? "; the controller is being redesigned" : ""}.`);
      await refreshParams();
    } else if (await confirmDialog(`Delete preset “${name}”? The trials that used it keep their parameters.`)) {
      await api(`/api/presets/${encodeURIComponent(name)}`, { method: "DELETE", auth: true });
      msg(`Deleted “${name}”.`);
    }
  } catch (error) {
    msg(errorText(error), true);
  }
  await refresh();
}

async function save(event) {
  event.preventDefault();
  const input = $("#preset-name");
  const name = input.value.trim();
  const problem = !name ? `Type a name for the preset (${NAME_HELP}).`
    : !NAME_RULE.test(name) || name.length > 100 ? `The preset name can use only ${NAME_HELP}.` : "";
  input.setAttribute("aria-invalid", String(Boolean(problem)));
  if (problem) {
    msg(problem, true);
    input.focus();
    return; // nothing is sent
  }
  try {
    await api(`/api/presets/${encodeURIComponent(name)}`, { method: "PUT", auth: true });
    msg(`Saved “${name}”.`);
    $("#preset-name").value = "";
  } catch (error) {
    msg(errorText(error, { name: "Preset name" }), true);
  }
  await refresh();
}

/** PUT the paper defaults for every group that differs from the current params. */
async function resetDefaults() {
  try {
    const [defaults, current] = await Promise.all([api("/api/params/defaults"), api("/api/params")]);
    const changed = Object.keys(defaults).filter((g) => JSON.stringify(defaults[g]) !== JSON.stringify(current[g]));
    for (const group of changed) await api(`/api/params/${group}`, { method: "PUT", body: defaults[group], auth: true });
    await refreshParams();
    msg(changed.length ? `Reset ${changed.map((g) => g.replace("_", " ")).join(", ")} to the paper's defaults.` : "Already at the paper's defaults.");
  } catch (error) {
    msg(errorText(error), true);
  }
}

export function initPresets(ctx) {
  refreshParams = ctx.refreshParams;
  $("#preset-form").addEventListener("submit", save);
  $("#btn-defaults").addEventListener("click", resetDefaults);
  onState((state) => {
    // A load's "being redesigned" note follows the redesign to its end.
    const note = $("#preset-msg").textContent;
    if (note.includes("; the controller is being redesigned") && state.redesign?.state !== "running") {
      msg(note.replace("; the controller is being redesigned", state.redesign?.state === "failed"
        ? `; the redesign failed, the old controller stays: ${state.redesign.error ?? ""}` : "; the controller is redesigned and in use"));
    }
    if (JSON.stringify(state.preset) === JSON.stringify(active)) return;
    const reload = state.preset?.name !== active?.name;
    active = state.preset;
    if (reload) refresh();
    else render();
  });
  return { refresh };
}
