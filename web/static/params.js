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

import { el, fmtSig } from "./ui.js";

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

function storedUnit(f) {
  if (f["x-unit"]) return f["x-unit"];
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

function scalarInput(path, f, factor, label) {
  const attrs = { "data-path": path, "data-factor": String(factor), "aria-label": label };
  if (f["x-read-only"]) attrs.readonly = true;
  if (f.enum) return el("select", { ...attrs, "data-kind": "str" }, ...f.enum.map((v) => el("option", { value: v, text: v })));
  if (f.type === "integer" || f.type === "number") {
    const lo = f.minimum ?? f.exclusiveMinimum;
    const hi = f.maximum ?? f.exclusiveMaximum;
    return el("input", { ...attrs, type: "number", step: f.type === "integer" ? "1" : "any", inputmode: "decimal",
      min: lo === undefined ? undefined : lo * factor, max: hi === undefined ? undefined : hi * factor,
      "data-kind": f.type === "integer" ? "int" : "num" });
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
        scalarInput(`${path}.${i}`, item, factor, `${title}, ${terms[i]} term`))));
  } else {
    control = scalarInput(path, f, factor, undefined);
    control.id = id;
    control.removeAttribute("aria-label");
  }
  const describedBy = [`${id}-desc`, `${id}-diff`, `${id}-error`].join(" ");
  for (const input of isArray ? control.querySelectorAll("[data-path]") : [control]) input.setAttribute("aria-describedby", describedBy);
  const range = ["number", "integer"].includes(f.type) ? rangeText(f, factor) : "";
  const preview = f["x-preview"];
  return el(
    "div",
    { class: `field${isArray ? " wide" : ""}`, "data-field": path, "data-level": f["x-level"] ?? "expert",
      "data-read-only": f["x-read-only"] ? "true" : undefined },
    el("label", { id: `${id}-label`, for: isArray ? undefined : id, class: "flabel" },
      el("span", { class: "fname", text: title }),
      unit || range ? el("span", { class: "fmeta", text: [unit && (isArray ? `in ${unit}` : unit), range].filter(Boolean).join(" · ") }) : null),
    el("div", { class: "finput" }, control, unit && !isArray ? el("span", { class: "funit", "aria-hidden": "true", text: unit }) : null),
    el("small", { class: "fdesc", id: `${id}-desc`, text: plainDescription(f) }),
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
        el("legend", { text: f.title ?? name }), el("small", { class: "fdesc", text: plainDescription(f) }),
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
  form.append(el("p", { class: "group-desc muted", text: node.description ?? "" }));
  for (const [key, nodes] of sections) {
    form.append(el("section", { class: "param-section" }, key ? el("h3", { text: SECTION_TITLES[key] ?? key }) : null,
      el("div", { class: "param-fields" }, ...nodes)));
  }
  if (expert.length) {
    form.append(el("details", { class: "expert" }, el("summary", { text: `Expert settings (${expert.length})` }),
      el("div", { class: "param-fields" }, ...expert)));
  }
  form.append(
    el("div", { class: "buttons" }, el("button", { type: "submit", "data-needs-server": true, text: `Apply ${(node.title ?? group).replace(/Params$/, "").toLowerCase()}` })),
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
  if (input.value.trim() === "") return null;
  if (input.value === input.dataset.shown && input.dataset.raw !== "") return Number(input.dataset.raw);
  return Number(input.value) / Number(input.dataset.factor);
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
    const coeffs = inputs.map((i) => Number(i.value));
    if (coeffs.some((c) => !Number.isFinite(c))) {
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
  form.querySelector(".form-msg").textContent = "";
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

/** Show FastAPI 422 `detail[]` next to the fields it names (expert ones unfolded); the rest in the form message. */
export function showErrors(form, detail) {
  const unplaced = [];
  for (const item of Array.isArray(detail) ? detail : [{ loc: [], msg: String(detail) }]) {
    const parts = locPath(item.loc ?? [], form.dataset.group);
    const { field, rest } = fieldFor(form, parts);
    if (!field) {
      unplaced.push(`${parts.join(".") || "error"}: ${item.msg}`);
      continue;
    }
    field.classList.add("invalid");
    field.closest("details")?.setAttribute("open", "");
    field.querySelectorAll("[data-path]").forEach((i) => i.setAttribute("aria-invalid", "true"));
    const error = field.querySelector(".ferror");
    const text = rest.length ? `[${rest.join(".")}] ${item.msg}` : item.msg;
    error.textContent = [error.textContent, text].filter(Boolean).join("; ");
  }
  form.querySelector(".form-msg").textContent = unplaced.join("; ");
  form.querySelector(".field.invalid [data-path]")?.focus();
}
