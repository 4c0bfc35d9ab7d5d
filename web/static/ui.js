// Shared page helpers (any module may use them).
//
//   $(selector), $$(selector)         querySelector / querySelectorAll as an array
//   el(tag, attrs, ...children)       create an element; attrs with null/undefined are skipped
//   confirmDialog(text, okLabel)      the page's modal <dialog>; resolves true on OK
//   announce(text)                    THE live region: only for phase changes and trial outcomes
//   fmt(value, digits), fmtSig(value) numbers for people ("–" when not a finite number)

export const $ = (sel, root = document) => root.querySelector(sel);
export const $$ = (sel, root = document) => [...root.querySelectorAll(sel)];

export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "text") node.textContent = v;
    else node.setAttribute(k, v === true ? "" : v);
  }
  node.append(...children.filter((c) => c !== null && c !== undefined));
  return node;
}

/** Ask in the page's <dialog>; resolves true on OK. */
export function confirmDialog(text, okLabel = "Delete") {
  const dialog = $("#confirm-dialog");
  $("#confirm-text").textContent = text;
  $("#confirm-ok").textContent = okLabel;
  dialog.showModal();
  return new Promise((resolve) => dialog.addEventListener("close", () => resolve(dialog.returnValue === "ok"), { once: true }));
}

let lastAnnounced = "";

/** Say `text` to screen readers (the page's only aria-live region: phase changes and trial outcomes). */
export function announce(text) {
  if (text === lastAnnounced) return;
  lastAnnounced = text;
  $("#announcer").textContent = text;
}

export function fmt(value, digits = 1) {
  return typeof value === "number" && Number.isFinite(value) ? value.toFixed(digits) : "–";
}

/** Up to 4 significant digits, without trailing zeros. */
export function fmtSig(value) {
  if (typeof value !== "number" || !Number.isFinite(value)) return "–";
  return String(Number(value.toPrecision(4)));
}

/** A number typed by a person: "0.5", "0,5" (decimal comma), "-3", "1e3"; null for an empty text, NaN for anything else. */
export function parseDecimal(text) {
  const s = String(text ?? "").trim();
  if (s === "") return null;
  if (!/^[+-]?(\d+([.,]\d*)?|[.,]\d+)([eE][+-]?\d+)?$/.test(s)) return NaN;
  return Number(s.replace(",", "."));
}

/** "at most 98.07 N/mm" and friends: a bound in words, in the unit shown. */
export function boundText(kind, value, unit = "") {
  const words = { max: "at most", min: "at least", xmax: "below", xmin: "above" }[kind];
  return `${words} ${fmtSig(value)}${unit && unit !== "-" ? ` ${unit}` : ""}`;
}

/** Check a typed number against a rule; returns { value } or { error } (a short phrase, without the field name).
 * rule: { required, integer, min, max, exclusiveMin, exclusiveMax, unit } (bounds in the unit shown). */
export function checkNumber(text, rule = {}) {
  const value = parseDecimal(text);
  const { unit = "" } = rule;
  const range = () => {
    const lo = rule.min ?? rule.exclusiveMin;
    const hi = rule.max ?? rule.exclusiveMax;
    const u = unit && unit !== "-" ? ` ${unit}` : "";
    if (rule.min !== undefined && rule.max !== undefined) return `from ${fmtSig(rule.min)} to ${fmtSig(rule.max)}${u}`;
    const parts = [];
    if (lo !== undefined) parts.push(boundText(rule.exclusiveMin !== undefined ? "xmin" : "min", lo, hi === undefined ? unit : ""));
    if (hi !== undefined) parts.push(boundText(rule.exclusiveMax !== undefined ? "xmax" : "max", hi, unit));
    return parts.join(" and ");
  };
  if (value === null) return rule.required === false ? { value: null } : { error: `required${range() ? ` (${range()})` : ""}` };
  if (!Number.isFinite(value)) return { error: `not a number${range() ? `: type a number ${range()}` : ""}` };
  if (rule.integer && !Number.isInteger(value)) return { error: "must be a whole number" };
  const out = (rule.min !== undefined && value < rule.min) || (rule.max !== undefined && value > rule.max)
    || (rule.exclusiveMin !== undefined && value <= rule.exclusiveMin) || (rule.exclusiveMax !== undefined && value >= rule.exclusiveMax);
  return out ? { error: `must be ${range()}` } : { value };
}

/** Show `text` in a message line, styled as an error when `error`. */
export function setMessage(node, text, error = false) {
  node.textContent = text;
  node.classList.toggle("error", Boolean(error) && Boolean(text));
  node.classList.toggle("muted", !error);
}
