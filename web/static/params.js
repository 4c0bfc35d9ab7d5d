// Parameter forms generated from GET /api/params/schema (pydantic JSON schema of RigParams).

/** The schema node that `node` refers to, resolving `$ref` into `$defs`. */
function resolve(schema, node) {
  if (!node.$ref) return node;
  const target = schema.$defs[node.$ref.split("/").pop()];
  return { ...target, description: node.description ?? target.description };
}

/** The unit in the last `[...]` of a field description, or "". */
export function unitOf(description = "") {
  const match = description.match(/\[([^\]]+)\][^[]*$/);
  return match ? match[1] : "";
}

/** The allowed range of a numeric field as text, e.g. "(0, 20]". */
export function rangeText(f) {
  const lo = f.exclusiveMinimum ?? f.minimum;
  const hi = f.exclusiveMaximum ?? f.maximum;
  if (lo === undefined && hi === undefined) return "";
  const left = f.exclusiveMinimum !== undefined ? "(" : "[";
  const right = f.exclusiveMaximum !== undefined ? ")" : "]";
  return `${left}${lo ?? "−∞"}, ${hi ?? "∞"}${right}`;
}

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) if (v !== undefined && v !== null) node.setAttribute(k, v);
  node.append(...children);
  return node;
}

function numberInput(path, f, integer) {
  const lo = f.minimum ?? f.exclusiveMinimum;
  const hi = f.maximum ?? f.exclusiveMaximum;
  return el("input", { type: "number", step: integer ? "1" : "any", min: lo, max: hi, "data-path": path, "data-kind": integer ? "int" : "num" });
}

function scalarInput(path, f) {
  if (f.enum) return el("select", { "data-path": path, "data-kind": "str" }, ...f.enum.map((v) => el("option", { value: v }, v)));
  if (f.type === "integer") return numberInput(path, f, true);
  if (f.type === "number") return numberInput(path, f, false);
  if (f.type === "boolean") return el("input", { type: "checkbox", "data-path": path, "data-kind": "bool" });
  return el("input", { type: "text", "data-path": path, "data-kind": "str", maxlength: f.maxLength });
}

function fieldRow(path, name, f, control) {
  const unit = ["number", "integer", "array"].includes(f.type) ? unitOf(f.description) : "";
  const range = rangeText(f);
  const meta = [unit && `[${unit}]`, range].filter(Boolean).join(" ");
  return el(
    "div",
    { class: "field", "data-field": path },
    el("label", { title: f.description ?? "" }, el("span", { class: "fname" }, name), el("span", { class: "fmeta" }, meta)),
    control,
    el("small", { class: "fdesc" }, f.description ?? ""),
    el("span", { class: "ferror", role: "alert" }),
  );
}

function arrayControl(path, f) {
  const items = f.prefixItems ?? Array.from({ length: f.minItems ?? 1 }, () => f.items ?? { type: "number" });
  return el("div", { class: "array" }, ...items.map((item, i) => scalarInput(`${path}.${i}`, item)));
}

function fields(schema, node, prefix) {
  return Object.entries(node.properties).map(([name, raw]) => {
    const f = resolve(schema, raw);
    const path = prefix ? `${prefix}.${name}` : name;
    if (f.type === "object" && f.properties) {
      return el("fieldset", { "data-field": path }, el("legend", { title: f.description ?? "" }, name), ...fields(schema, f, path));
    }
    return fieldRow(path, name, f, f.type === "array" ? arrayControl(path, f) : scalarInput(path, f));
  });
}

/** A `<form data-group>` for one parameter group, with Apply and a message line. */
export function groupForm(schema, group) {
  const node = resolve(schema, schema.properties[group]);
  const form = el("form", { class: "param-form", "data-group": group, novalidate: "" });
  form.append(
    el("p", { class: "muted" }, node.description ?? ""),
    ...fields(schema, node, ""),
    el("div", { class: "buttons" }, el("button", { type: "submit" }, `Apply ${group}`)),
    el("p", { class: "form-msg", role: "status" }),
  );
  return form;
}

function readControl(input) {
  if (input.dataset.kind === "bool") return input.checked;
  if (input.dataset.kind === "str") return input.value;
  return input.value.trim() === "" ? null : Number(input.value);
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

/** The group object the form holds (numbers empty → null, so the server reports them). */
export function readForm(form) {
  const out = {};
  for (const input of form.querySelectorAll("[data-path]")) setPath(out, input.dataset.path.split("."), readControl(input));
  return out;
}

function getPath(value, parts) {
  return parts.reduce((v, k) => (v == null ? v : v[k]), value);
}

/** Put the values of `params` (one group) into its form. */
export function fillForm(form, params) {
  for (const input of form.querySelectorAll("[data-path]")) {
    const value = getPath(params, input.dataset.path.split("."));
    if (input.dataset.kind === "bool") input.checked = Boolean(value);
    else input.value = value ?? "";
  }
}

/** Clear the inline errors and the message of a form. */
export function clearErrors(form) {
  form.querySelectorAll(".field.invalid").forEach((f) => f.classList.remove("invalid"));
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

/** Show FastAPI 422 `detail[]` next to the fields it names; the rest in the form message. */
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
    const error = field.querySelector(".ferror");
    const text = rest.length ? `[${rest.join(".")}] ${item.msg}` : item.msg;
    error.textContent = [error.textContent, text].filter(Boolean).join("; ");
  }
  form.querySelector(".form-msg").textContent = unplaced.join("; ");
  form.querySelector(".field.invalid [data-path]")?.focus();
}
