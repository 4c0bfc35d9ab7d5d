// Parameter forms generated from GET /api/params/schema (the pydantic JSON schema of RigParams).
//
//   groupForm(schema, group, defaults) -> <form data-group>   labelled fields, basic first, expert folded
//   fillForm(form, params)             show one group's values (converted to the display unit)
//   readForm(form) -> object           the group as the API wants it (stored units)
//   markDiffs(form, { values, defaults, preset, presetName }) -> number of fields that differ from the defaults
//   showErrors(form, detail) / clearErrors(form)   FastAPI 422 detail next to the fields it names
//
// Labels and explanations come from the schema (`title`, `description`); the presentation
// keys (`x-order`, `x-level`, `x-section`, `x-unit`, `x-display-unit`, `x-display-factor`,
// `x-source`, `x-terms`, `x-preview`, `x-read-only`) are described in controller/schema_ui.py.
// A value shown in a display unit (gram-force shown in newtons) is converted back on apply;
// a value the user did not touch is sent exactly as the server gave it.

import { humanMsg } from "./api.js";
import { checkNumber, el, fmtSig, parseDecimal } from "./ui.js";

const SECTION_TITLES = { feel: "Tissue feel", fracture: "Fracture and cutting" };
let fieldIds = 0;

/** The schema node that `node` refers to, resolving `$ref` (also inside allOf) into `$defs`. */
function resolve(schema, node) {
  const ref = node.$ref ?? node.allOf?.[0]?.$ref;
  if (!ref) return node;
  const target = schema.$defs[ref.split("/").pop()];
  const { $ref, allOf, ...own } = node;
  return { ...target, ...own, properties: target.properties };
}

/** The description without its trailing "[unit]" and table reference (the unit is shown once, by the input). */
function plainDescription(f) {
  return (f.description ?? "").replace(/\s*\[[^\]]+\]\s*(\([^)]*\))?\.?$/, (m, ref) => (ref ? ` ${ref}.` : ".")).trim();
}

/** The description as nodes: `code` in backticks as <code>, the rest as text. */
function richText(text) {
  return String(text).split(/`([^`]*)`/).map((part, i) => (i % 2 ? el("code", { text: part }) : document.createTextNode(part)));
}

/** A group's name for people: "VirtualToolParams" -> "virtual tool". */
export function groupWord(node, group) {
  return (node.title ?? group).replace(/Params$/, "").replace(/([a-z])([A-Z])/g, "$1 $2").replace(/_/g, " ").toLowerCase();
}

function storedUnit(f) {
  if (f["x-unit"]) return f["x-unit"];
  // Only a number (or a list of numbers) has a unit; a choice's description may quote one of another field.
  if (!["number", "integer", "array"].includes(f.type) || f.enum) return "";
  const match = (f.description ?? "").match(/\[([^\]]+)\][^[]*$/);
  return match ? match[1] : "";
}

const displayUnit = (f) => f["x-display-unit"] ?? storedUnit(f);
const factorOf = (f) => f["x-display-factor"] ?? 1;
/** The unit of a polynomial's value: "N/(mm/min)^k" -> "N". */
const valueUnit = (unit) => unit.replace(/\/\(?[^/()]*(\/[^/()]*)?\)?\^k$/, "");

/** The allowed range in the display unit, e.g. "0 to 20" ("above 0" for an exclusive bound). */
function rangeText(f, factor) {
  const lo = f.minimum ?? f.exclusiveMinimum;
  const hi = f.maximum ?? f.exclusiveMaximum;
  if (lo === undefined && hi === undefined) return "";
  const show = (v) => fmtSig(v * factor);
  if (lo !== undefined && hi !== undefined) return `${f.exclusiveMinimum !== undefined ? "above" : "from"} ${show(lo)} ${f.exclusiveMaximum !== undefined ? "to below" : "to"} ${show(hi)}`;
  return lo !== undefined ? `at least ${show(lo)}` : `at most ${show(hi)}`;
}

function scalarInput(path, f, factor, label, unit = "") {
  const attrs = { "data-path": path, "data-factor": String(factor), "aria-label": label };
  if (f["x-read-only"]) attrs.readonly = true;
  if (f.enum) return el("select", { ...attrs, "data-kind": "str" }, ...f.enum.map((v) => el("option", { value: v, text: v })));
  if (f.type === "integer" || f.type === "number") {
    const lo = f.minimum ?? f.exclusiveMinimum;
    const hi = f.maximum ?? f.exclusiveMaximum;
    // A text box with our own parsing: a number box would drop a decimal comma ("0,5" read as 5) without a word.
    const shown = (v) => (v === undefined ? undefined : String(v * factor));
    return el("input", { ...attrs, type: "text", inputmode: "decimal", autocomplete: "off", spellcheck: "false",
      "data-min": shown(f.minimum), "data-max": shown(f.maximum), "data-xmin": shown(f.exclusiveMinimum),
      "data-xmax": shown(f.exclusiveMaximum), "data-unit": unit, "data-kind": f.type === "integer" ? "int" : "num",
      "data-bounded": lo !== undefined || hi !== undefined ? "true" : undefined });
  }
  if (f.type === "boolean") return el("input", { ...attrs, type: "checkbox", "data-kind": "bool" });
  return el("input", { ...attrs, type: "text", "data-kind": "str", maxlength: f.maxLength });
}

function paperText(f, defaults) {
  const source = f["x-source"];
  if (!source || defaults === undefined) return "";
  const unit = storedUnit(f);
  const values = Array.isArray(defaults) ? defaults.map(fmtSig).join(", ") : fmtSig(defaults);
  const inDisplay = factorOf(f) !== 1 && !Array.isArray(defaults) ? ` = ${fmtSig(defaults * factorOf(f))} ${displayUnit(f)}` : "";
  return `Paper (${source}): ${values}${unit ? ` ${unit}` : ""}${inDisplay}`;
}

function fieldRow(path, f, defaults) {
  const id = `f${(fieldIds += 1)}`;
  const factor = factorOf(f);
  const unit = displayUnit(f);
  const title = f.title ?? path;
  const isArray = f.type === "array";
  let control;
  if (isArray) {
    const items = f.prefixItems ?? Array.from({ length: f.minItems ?? 1 }, () => f.items ?? { type: "number" });
    const terms = f["x-terms"] ?? items.map((_, i) => `#${i + 1}`);
    control = el("div", { class: "array", role: "group", "aria-labelledby": `${id}-label` },
      ...items.map((item, i) => el("label", { class: "term" }, el("span", { text: terms[i] }),
        scalarInput(`${path}.${i}`, item, factor, `${title}, ${terms[i]} term`, unit))));
  } else {
    control = scalarInput(path, f, factor, undefined, unit);
    control.id = id;
    control.removeAttribute("aria-label");
  }
  const describedBy = [`${id}-desc`, `${id}-diff`, `${id}-error`].join(" ");
  for (const input of isArray ? control.querySelectorAll("[data-path]") : [control]) input.setAttribute("aria-describedby", describedBy);
  const range = ["number", "integer"].includes(f.type) ? rangeText(f, factor) : "";
  const preview = f["x-preview"];
  return el(
    "div",
    { class: `field${isArray ? " wide" : ""}`, "data-field": path, "data-level": f["x-level"] ?? "expert", "data-title": title,
      "data-read-only": f["x-read-only"] ? "true" : undefined },
    el("label", { id: `${id}-label`, for: isArray ? undefined : id, class: "flabel" },
      el("span", { class: "fname", text: title }),
      unit || range ? el("span", { class: "fmeta", text: [unit && (isArray ? `in ${unit}` : unit), range].filter(Boolean).join(" · ") }) : null),
    el("div", { class: "finput" }, control, unit && !isArray ? el("span", { class: "funit", "aria-hidden": "true", text: unit }) : null),
    el("small", { class: "fdesc", id: `${id}-desc` }, ...richText(plainDescription(f))),
    preview ? el("small", { class: "fpreview", "data-preview": JSON.stringify(preview), "data-value-unit": valueUnit(unit) }) : null,
    f["x-source"] ? el("small", { class: "fpaper", text: paperText(f, defaults) }) : null,
    el("small", { class: "fdiff", id: `${id}-diff` }),
    el("span", { class: "ferror", id: `${id}-error` }),
  );
}

function ordered(schema, node) {
  return Object.entries(node.properties)
    .map(([name, raw], i) => [name, resolve(schema, raw), i])
    .sort((a, b) => (a[1]["x-order"] ?? 1000 + a[2]) - (b[1]["x-order"] ?? 1000 + b[2]));
}

function fields(schema, node, prefix, defaults) {
  return ordered(schema, node).map(([name, f]) => {
    const path = prefix ? `${prefix}.${name}` : name;
    const dflt = defaults?.[name];
    if (f.type === "object" && f.properties) {
      return el("fieldset", { "data-field": path, "data-level": f["x-level"] ?? "expert", class: "nested" },
        el("legend", { text: f.title ?? name }), el("small", { class: "fdesc" }, ...richText(plainDescription(f))),
        ...fields(schema, f, path, dflt));
    }
    return fieldRow(path, f, dflt);
  });
}

/** A `<form data-group>` for one parameter group: sections of basic fields, then the expert ones folded. */
export function groupForm(schema, group, defaults) {
  const node = resolve(schema, schema.properties[group]);
  const form = el("form", { class: "param-form", "data-group": group, novalidate: true });
  const all = fields(schema, node, "", defaults);
  const basic = all.filter((n) => n.dataset.level === "basic");
  const expert = all.filter((n) => n.dataset.level !== "basic");
  const sections = new Map();
  for (const [name, f] of ordered(schema, node)) {
    if ((f["x-level"] ?? "expert") !== "basic") continue;
    const key = f["x-section"] ?? "";
    if (!sections.has(key)) sections.set(key, []);
    sections.get(key).push(basic.find((n) => n.dataset.field === name));
  }
  form.append(el("p", { class: "group-desc muted" }, ...richText(node.description ?? "")));
  for (const [key, nodes] of sections) {
    form.append(el("section", { class: "param-section" }, key ? el("h3", { text: SECTION_TITLES[key] ?? key }) : null,
      el("div", { class: "param-fields" }, ...nodes)));
  }
  if (expert.length) {
    form.append(el("details", { class: "expert" }, el("summary", { text: `Expert settings (${expert.length})` }),
      el("div", { class: "param-fields" }, ...expert)));
  }
  form.append(
    el("div", { class: "buttons" }, el("button", { type: "submit", "data-needs-server": true, text: `Apply ${groupWord(node, group)}` })),
    el("p", { class: "form-msg", "data-stale-error": true }),
  );
  form.addEventListener("input", (event) => {
    const field = event.target.closest(".field");
    if (field) field.classList.add("dirty");
    updatePreviews(form);
  });
  return form;
}

function getPath(value, parts) {
  return parts.reduce((v, k) => (v == null ? v : v[k]), value);
}

function setPath(target, parts, value) {
  const [head, ...rest] = parts;
  if (!rest.length) {
    target[head] = value;
    return;
  }
  target[head] ??= /^\d+$/.test(rest[0]) ? [] : {};
  setPath(target[head], rest, value);
}

function shownNumber(raw, factor) {
  return factor === 1 ? String(raw) : String(Number((raw * factor).toPrecision(6)));
}

/** Put one group's values into its form; fields being edited keep the user's text unless `force`. */
export function fillForm(form, params, { force = true } = {}) {
  for (const input of form.querySelectorAll("[data-path]")) {
    const field = input.closest(".field");
    if (!force && field?.classList.contains("dirty")) continue;
    const value = getPath(params, input.dataset.path.split("."));
    if (input.dataset.kind === "bool") input.checked = Boolean(value);
    else if (input.dataset.kind === "num" || input.dataset.kind === "int") {
      input.dataset.raw = value == null ? "" : String(value);
      input.value = value == null ? "" : shownNumber(value, Number(input.dataset.factor));
      input.dataset.shown = input.value;
    } else input.value = value ?? "";
    field?.classList.remove("dirty");
  }
  updatePreviews(form);
}

function readControl(input) {
  if (input.dataset.kind === "bool") return input.checked;
  if (input.dataset.kind === "str") return input.value;
  const shown = parseDecimal(input.value);
  if (shown === null) return null;
  if (input.value === input.dataset.shown && input.dataset.raw !== "") return Number(input.dataset.raw);
  return shown / Number(input.dataset.factor);
}

/** The group object the form holds, in stored units (an empty number is null, so the server names it). */
export function readForm(form) {
  const out = {};
  for (const input of form.querySelectorAll("[data-path]")) setPath(out, input.dataset.path.split("."), readControl(input));
  return out;
}

/** Evaluate each polynomial field at its preview points (what an instructor can feel). */
function updatePreviews(form) {
  for (const small of form.querySelectorAll(".fpreview")) {
    const field = small.closest(".field");
    const { var: v, unit, at } = JSON.parse(small.dataset.preview);
    const inputs = [...field.querySelectorAll("[data-path]")];
    const coeffs = inputs.map((i) => parseDecimal(i.value));
    if (coeffs.some((c) => c === null || !Number.isFinite(c))) { // an empty or invalid coefficient: no made-up value
      small.textContent = "";
      continue;
    }
    const values = at.map((x) => coeffs.reduce((acc, c) => acc * x + c, 0));
    small.textContent = `At ${v} = ${at.join(" / ")} ${unit}: ${values.map((y) => fmtSig(Number(y.toPrecision(3)))).join(" / ")} ${small.dataset.valueUnit}`;
  }
}

const same = (a, b) => JSON.stringify(a) === JSON.stringify(b);

function showValue(value, field) {
  const input = field.querySelector("[data-path]");
  const factor = Number(input?.dataset.factor ?? 1);
  const unit = field.querySelector(".funit")?.textContent ?? "";
  if (Array.isArray(value)) return value.map((v) => fmtSig(v * factor)).join(", ");
  if (typeof value === "number") return `${fmtSig(value * factor)}${unit ? ` ${unit}` : ""}`;
  if (value && typeof value === "object") return "another arm";
  return String(value);
}

/** Mark the fields whose applied value differs from the defaults and from the active preset; returns how many
 * top-level fields differ from the defaults (a nested group such as an arm counts once). */
export function markDiffs(form, { values, defaults, preset, presetName }) {
  const changedTop = new Set();
  for (const field of form.querySelectorAll(".field")) {
    const parts = field.dataset.field.split(".");
    const now = getPath(values, parts);
    const dflt = getPath(defaults, parts);
    const pre = preset ? getPath(preset, parts) : undefined;
    const offDefault = dflt !== undefined && !same(now, dflt) && field.dataset.readOnly !== "true";
    const offPreset = pre !== undefined && !same(now, pre);
    field.classList.toggle("changed", offDefault);
    field.classList.toggle("off-preset", offPreset);
    const notes = [];
    if (offDefault) notes.push(`changed; default ${showValue(dflt, field)}`);
    if (offPreset) notes.push(`preset “${presetName}”: ${showValue(pre, field)}`);
    field.querySelector(".fdiff").textContent = notes.join(" · ");
    if (offDefault) changedTop.add(parts[0]);
  }
  return changedTop.size;
}

/** Clear the inline errors and the message of a form. */
export function clearErrors(form) {
  form.querySelectorAll(".field.invalid").forEach((f) => f.classList.remove("invalid"));
  form.querySelectorAll("[aria-invalid]").forEach((i) => i.removeAttribute("aria-invalid"));
  form.querySelectorAll(".ferror").forEach((e) => (e.textContent = ""));
  const msg = form.querySelector(".form-msg");
  msg.textContent = "";
  msg.classList.remove("error");
}

/** The field path of a 422 `loc`, without "body" and the group name. */
function locPath(loc, group) {
  const parts = loc.map(String);
  if (parts[0] === "body") parts.shift();
  if (parts[0] === group) parts.shift();
  return parts;
}

/** The `.field` that the longest prefix of a path names, and the rest of the path (e.g. an array index). */
function fieldFor(form, parts) {
  for (let n = parts.length; n > 0; n -= 1) {
    const path = parts.slice(0, n).join(".");
    const field = form.querySelector(`.field[data-field="${CSS.escape(path)}"]`);
    if (field) return { field, rest: parts.slice(n) };
  }
  return { field: null, rest: parts };
}

/** Mark `field` invalid with `text` (added to what it already shows). */
function fieldError(field, text) {
  field.classList.add("invalid");
  field.closest("details")?.setAttribute("open", "");
  field.querySelectorAll("[data-path]").forEach((i) => i.setAttribute("aria-invalid", "true"));
  const error = field.querySelector(".ferror");
  if (!error.textContent.split("; ").includes(text)) error.textContent = [error.textContent, text].filter(Boolean).join("; ");
}

/** A message that names fields by their API names ("rate_min_mm_min must be below rate_max_mm_min"), with their
 * titles instead, and those fields. */
function namedFields(form, msg) {
  const fieldsNamed = [];
  let text = msg;
  for (const field of form.querySelectorAll(".field[data-field]")) {
    const name = field.dataset.field.split(".").at(-1);
    const re = new RegExp(`\\b${name}\\b`, "g"); // API names are [a-z0-9_]
    if (!re.test(text)) continue;
    fieldsNamed.push(field);
    text = text.replace(re, `“${field.dataset.title}”`);
  }
  return { fields: fieldsNamed, text };
}

/** The term's name of an array input ("constant term") for its index. */
function termName(field, index) {
  const term = field.querySelectorAll(".array .term > span")[Number(index)];
  return term ? `${term.textContent} term` : `item ${Number(index) + 1}`;
}

/** Show FastAPI 422 `detail[]` next to the fields it names (expert ones unfolded), in the unit shown; the rest in
 * the form message, styled as an error. */
export function showErrors(form, detail) {
  const unplaced = [];
  for (const item of Array.isArray(detail) ? detail : [{ loc: [], msg: String(detail) }]) {
    const parts = locPath(item.loc ?? [], form.dataset.group);
    const { field, rest } = fieldFor(form, parts);
    if (!field) {
      const msg = humanMsg(item.msg);
      const named = namedFields(form, msg);
      if (named.fields.length) {
        const text = named.text[0].toUpperCase() + named.text.slice(1);
        for (const f of named.fields) fieldError(f, text);
      } else unplaced.push(`${parts.length ? `${parts.join(" ").replace(/_/g, " ")}: ` : ""}${msg}`);
      continue;
    }
    const input = field.querySelector("[data-path]");
    const msg = humanMsg(item.msg, { factor: Number(input?.dataset.factor ?? 1), unit: input?.dataset.unit ?? "" });
    fieldError(field, rest.length ? `${termName(field, rest[0])}: ${msg}` : msg[0].toUpperCase() + msg.slice(1));
  }
  const formMsg = form.querySelector(".form-msg");
  formMsg.textContent = unplaced.join("; ");
  formMsg.classList.toggle("error", unplaced.length > 0);
  form.querySelector(".field.invalid [data-path]")?.focus();
}

/** Check the form before it is sent: every number parses (a decimal comma is fine), lies within the schema's
 * range in the unit shown, and a field's "min" is below its "max" partner. Shows the errors; true when all is well. */
export function checkForm(form) {
  let ok = true;
  for (const input of form.querySelectorAll('[data-path][data-kind="num"], [data-path][data-kind="int"]')) {
    if (input.readOnly) continue;
    const field = input.closest(".field");
    const bound = (k) => (input.dataset[k] === undefined ? undefined : Number(input.dataset[k]));
    const { error } = checkNumber(input.value, {
      integer: input.dataset.kind === "int", min: bound("min"), max: bound("max"), exclusiveMin: bound("xmin"),
      exclusiveMax: bound("xmax"), unit: input.dataset.unit ?? "",
    });
    if (!error) continue;
    ok = false;
    const index = input.dataset.path.split(".").at(-1);
    const inArray = input.closest(".array");
    fieldError(field, inArray ? `${termName(field, index)}: ${error}` : error[0].toUpperCase() + error.slice(1));
  }
  // Pairs such as rate_min_mm_min / rate_max_mm_min: the lower bound must stay below the upper one.
  for (const low of form.querySelectorAll(".field[data-field*='_min']")) {
    const path = low.dataset.field;
    const high = form.querySelector(`.field[data-field="${CSS.escape(path.replace(/_min(?=_|$)/, "_max"))}"]`);
    if (!high || high === low) continue;
    const a = parseDecimal(low.querySelector("[data-path]")?.value);
    const b = parseDecimal(high.querySelector("[data-path]")?.value);
    if (a === null || b === null || !Number.isFinite(a) || !Number.isFinite(b) || a < b) continue;
    ok = false;
    const text = `“${low.dataset.title}” must be below “${high.dataset.title}”`;
    fieldError(low, text);
    fieldError(high, text);
  }
  if (!ok) {
    const msg = form.querySelector(".form-msg");
    msg.textContent = "Not applied: correct the marked fields.";
    msg.classList.add("error");
    form.querySelector(".field.invalid [data-path]")?.focus();
  }
  return ok;
}
