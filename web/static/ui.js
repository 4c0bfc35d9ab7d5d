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
