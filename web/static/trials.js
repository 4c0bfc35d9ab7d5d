// Instructor: the trials table (filters, sorting, key metrics, pagination, exports, delete, overlay picks).
//
//   initTrials({ onSelection }) -> { refresh, selected }
//     onSelection(ids) when the set of trials ticked for the comparison changes (at most MAX_SELECTED)
//
// Sorting is done by the server (GET /api/trials?sort=&order=) when its OpenAPI schema offers
// `sort` with that column's key; otherwise the table sorts the newest CLIENT_SORT_LIMIT trials itself
// and says so. A column is always sorted by the very value it shows.

import { api, errorText, query } from "./api.js";
import { onState } from "./state.js";
import { $, confirmDialog, el, fmt, setMessage } from "./ui.js";

const EXPORT_FORMATS = ["csv", "json", "mcap", "zip"];
export const MAX_SELECTED = 10;
const CLIENT_SORT_LIMIT = 500;

/** The plunge the trainee was scored on (the score card's "Plunge past the fracture": the whole trial after the
 * fracture). The column sorts by it (the server's `trainee_plunge_depth_mm`, trials without it last). */
const traineePlunge = (t) => t.metrics?.trainee?.plunge_depth_mm ?? null;

/** The plunge cell: the trainee's figure; a trial without the trainee's metrics shows the rig's, marked as such
 * (it is another figure: the first 0.3 s after the fracture, and it sorts with the trials without a value). */
function plungeCell(t) {
  if (traineePlunge(t) != null) return fmt(traineePlunge(t), 1);
  return t.metrics?.plunge_depth_mm == null ? "–" : `${fmt(t.metrics.plunge_depth_mm, 1)} (rig)`;
}

/** [key, header, sort key or null, cell text, header title] */
const COLUMNS = [
  ["id", "Trial", "id", (t) => String(t.id)],
  ["subject", "Subject", "subject", (t) => t.subject || "–"],
  ["station", "Station", "station", (t) => t.station || "–"],
  ["condition", "Condition", null, (t) => t.condition || "–"],
  ["state", "State", "state", (t) => t.state],
  ["created", "Created", "created_at", (t) => new Date(t.created_at).toLocaleString()],
  ["duration", "Duration [s]", "duration", (t) => fmt(duration(t), 1)],
  ["peak", "Peak force [N]", "peak_force_n", (t) => fmt(t.metrics?.peak_force_n, 2)],
  ["fracture", "Fracture force [N]", "fracture_force_n", (t) => fmt(t.metrics?.fracture_force_n, 2)],
  ["plunge", "Plunge past the fracture [mm]", "trainee_plunge_depth_mm", plungeCell,
    "As on the score card: the deepest tool position past the fracture point after the fracture."],
  ["ttf", "Fracture at [s from start]", "fracture_time_s", (t) => fmt(t.metrics?.fracture_time_s, 2),
    "Trial time of the fracture, from the trial's start (the score card's “Contact to fracture” counts from the first contact)."],
  ["rmsd", "Tracking RMSD [%]", "rmsd_percent", (t) => fmt(t.metrics?.rmsd_percent, 2)],
];

const selected = new Set();
const view = { sort: "created_at", order: "desc", offset: 0, limit: 25, total: 0 };
let serverSorts = null; // the sort keys the server accepts (a Set, empty if none) once the OpenAPI schema was read
let onSelection = () => undefined;

function duration(t) {
  if (!t.started_at || !t.ended_at) return null;
  return (new Date(t.ended_at) - new Date(t.started_at)) / 1000;
}

function sortValue(t, key) {
  if (key === "id") return t.id;
  if (key === "created_at") return new Date(t.created_at).getTime();
  if (key === "duration") return duration(t);
  if (key === "subject" || key === "state" || key === "station") return t[key] ?? "";
  if (key === "trainee_plunge_depth_mm") return traineePlunge(t);
  return t.metrics?.[key] ?? null;
}

function compare(a, b, key, order) {
  const va = sortValue(a, key);
  const vb = sortValue(b, key);
  if (va == null && vb == null) return b.id - a.id;
  if (va == null) return 1; // missing values last, whatever the order
  if (vb == null) return -1;
  const c = typeof va === "string" ? va.localeCompare(vb) : va - vb;
  return (order === "asc" ? c : -c) || b.id - a.id;
}

async function detectServerSort() {
  if (serverSorts !== null) return serverSorts;
  try {
    const openapi = await api("/openapi.json");
    const params = openapi.paths?.["/api/trials"]?.get?.parameters ?? [];
    const sort = params.find((p) => p.name === "sort");
    const schema = sort?.schema ?? {};
    const keys = schema.enum ?? schema.anyOf?.flatMap((s) => s.enum ?? []) ?? [];
    // A `sort` without a list of keys takes any of the columns' keys.
    serverSorts = new Set(sort && !keys.length ? COLUMNS.map((c) => c[2]).filter(Boolean) : keys);
  } catch {
    serverSorts = new Set();
  }
  return serverSorts;
}

function renderHead() {
  const row = $("#trial-table thead tr");
  const headers = [el("th", { scope: "col" }, el("span", { class: "visually-hidden", text: "Compare" }), "✓")];
  const focused = document.activeElement?.closest?.("#trial-table thead button.sort")?.dataset.sort ?? view.focusSort;
  view.focusSort = null;
  for (const [key, label, sortKey, , title] of COLUMNS) {
    if (!sortKey) {
      headers.push(el("th", { scope: "col", text: label, title }));
      continue;
    }
    const active = view.sort === sortKey;
    const button = el("button", { type: "button", class: "sort", "data-sort": sortKey },
      label, el("span", { class: "sort-mark", "aria-hidden": "true", text: active ? (view.order === "asc" ? " ▲" : " ▼") : "" }));
    button.addEventListener("click", () => {
      view.focusSort = sortKey; // the header keeps the keyboard focus through the re-render
      view.order = active && view.order === "desc" ? "asc" : active ? "desc" : ["subject", "state"].includes(sortKey) ? "asc" : "desc";
      view.sort = sortKey;
      view.offset = 0;
      refresh();
    });
    headers.push(el("th", { scope: "col", "data-col": key, title, "aria-sort": active ? (view.order === "asc" ? "ascending" : "descending") : "none" }, button));
  }
  headers.push(el("th", { scope: "col", class: "actions", text: "Export · review · delete" }));
  row.replaceChildren(...headers);
  if (focused) row.querySelector(`button.sort[data-sort="${focused}"]`)?.focus();
}

function row(trial) {
  const box = el("input", { type: "checkbox", "aria-label": `compare trial ${trial.id}`, checked: selected.has(trial.id) });
  box.disabled = trial.state === "pending" || (!selected.has(trial.id) && selected.size >= MAX_SELECTED);
  box.addEventListener("change", () => toggle(trial.id, box.checked));
  // No file to offer for a trial without samples (a pending one): its export would be a header alone.
  const exports = el("span", { class: "exports" }, ...(trial.sample_count > 0 ? EXPORT_FORMATS.map((format) => el("a", {
    href: `/api/trials/${trial.id}/export?format=${format}`, download: "", "data-format": format,
    "aria-label": `trial ${trial.id} as ${format}`, text: format })) : [el("span", { class: "muted no-export", text: "no samples yet" })]));
  const del = el("button", { type: "button", class: "small danger", "data-needs-server": true, text: "Delete", "aria-label": `Delete trial ${trial.id}` });
  del.disabled = trial.state === "running";
  del.addEventListener("click", () => remove(trial.id));
  // review.js opens the review of any [data-review-trial] button (issue #17).
  const review = el("button", { type: "button", class: "small secondary", text: "Review", "data-review-trial": trial.id,
    "aria-label": `Review trial ${trial.id}` });
  review.disabled = trial.state === "running" || trial.state === "pending";
  return el("tr", { "data-trial": trial.id, "data-state": trial.state },
    el("td", {}, box), ...COLUMNS.map(([key, , , text]) => el("td", { "data-col": key, text: text(trial) })),
    el("td", { class: "actions" }, exports, review, " ", del));
}

async function fetchPage(filters) {
  if ((await detectServerSort()).has(view.sort)) {
    const page = await api(`/api/trials${query({ ...filters, sort: view.sort, order: view.order, offset: view.offset, limit: view.limit })}`);
    return { items: page.items, total: page.total, note: "" };
  }
  const page = await api(`/api/trials${query({ ...filters, limit: CLIENT_SORT_LIMIT })}`);
  const items = [...page.items].sort((a, b) => compare(a, b, view.sort, view.order));
  const note = page.total > CLIENT_SORT_LIMIT ? ` (sorted among the newest ${CLIENT_SORT_LIMIT})` : "";
  return { items: items.slice(view.offset, view.offset + view.limit), total: Math.min(page.total, CLIENT_SORT_LIMIT), realTotal: page.total, note };
}

let latestRefresh = 0;

export async function refresh() {
  const form = $("#filter-form");
  view.limit = Number(form.limit.value);
  // the subject box searches (any part of the name, any case); the station is one exact name
  const filters = { subject_contains: form.subject.value.trim(), state: form.state.value, station: form.station.value.trim() };
  const mine = ++latestRefresh; // a slower, older refresh (e.g. from a state event) must not overwrite a newer one
  try {
    const page = await fetchPage(filters);
    if (mine !== latestRefresh) return undefined;
    renderHead(); // with the rows, so the marked column always matches their order
    view.total = page.total;
    if (view.offset >= page.total && page.total > 0) {
      view.offset = Math.max(0, Math.floor((page.total - 1) / view.limit) * view.limit);
      return refresh();
    }
    $("#trial-table tbody").replaceChildren(...page.items.map(row));
    const first = page.total ? view.offset + 1 : 0;
    const last = view.offset + page.items.length;
    $("#table-msg").textContent = page.total ? `${first}–${last} of ${page.realTotal ?? page.total} trials${page.note}` : "No trials match.";
    $("#page-prev").disabled = view.offset === 0;
    $("#page-next").disabled = last >= page.total;
    scrollHint();
  } catch (error) {
    if (mine !== latestRefresh) return undefined;
    renderHead();
    $("#table-msg").textContent = errorText(error);
  }
  return undefined;
}

function toggle(id, on) {
  if (on && selected.size < MAX_SELECTED) selected.add(id);
  else selected.delete(id);
  onSelection([...selected]);
  refresh();
}

async function remove(id) {
  if (!(await confirmDialog(`Delete trial ${id} and its samples? This cannot be undone.`))) return;
  try {
    await api(`/api/trials/${id}`, { method: "DELETE", auth: true });
    if (selected.delete(id)) onSelection([...selected]);
    setMessage($("#table-status"), `Deleted trial ${id}.`); // apart from the count line, which the refresh rewrites
  } catch (error) {
    setMessage($("#table-status"), errorText(error), true);
  }
  await refresh();
}

/** Say so when the table is wider than its box (the action column stays in view, pinned on the right). */
function scrollHint() {
  const wrap = $("#trial-table").closest(".table-wrap");
  $("#trial-scroll-hint").hidden = wrap.scrollWidth <= wrap.clientWidth + 1;
}

export function initTrials(ctx) {
  onSelection = ctx.onSelection;
  new ResizeObserver(scrollHint).observe($("#trial-table").closest(".table-wrap"));
  $("#filter-form [name=limit]").addEventListener("change", () => {
    view.offset = 0;
    refresh();
  });
  $("#filter-form").addEventListener("submit", (event) => {
    event.preventDefault();
    view.offset = 0;
    refresh();
  });
  $("#page-prev").addEventListener("click", () => {
    view.offset = Math.max(0, view.offset - view.limit);
    refresh();
  });
  $("#page-next").addEventListener("click", () => {
    view.offset += view.limit;
    refresh();
  });
  let seen = "";
  onState((state) => {
    const key = state.trial ? `${state.trial.id}:${state.trial.state}` : "";
    if (key !== seen && ctx.visible()) refresh();
    seen = key;
  });
  return {
    refresh,
    selected,
    clearSelection: () => {
      selected.clear();
      onSelection([]);
      refresh();
    },
  };
}
