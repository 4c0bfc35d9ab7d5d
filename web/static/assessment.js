// Assessment (issue #17): the trainee's score card with pass/fail, the learning curves (one chart per metric,
// in its own unit, with its threshold), and the instructor's proficiency settings and cohort table.

import { api, errorText, token } from "./api.js";
import { markersPlugin } from "./markers.js";
import { linePlot } from "./plots.js";
import { announce, checkNumber, setMessage } from "./ui.js";

const $ = (sel) => document.querySelector(sel);
const VERDICT_TEXT = {
  pass: "PASS", fail: "FAIL", incomplete: "Incomplete: no fracture, not scored", skipped: "No contact: not scored",
  not_assessed: "Not assessed yet: your instructor has not set pass thresholds.",
};
const ctx = { currentSubject: () => ({ name: "", subject: null }), specs: [], curvePlots: new Map(), cohort: null, sort: { key: "name", dir: 1 } };

function num(value, unit, digits = 2) {
  if (value == null || !Number.isFinite(value)) return "–";
  return `${value.toFixed(digits)}${unit && unit !== "-" ? ` ${unit}` : ""}`;
}

/** The value with enough digits (2 to 5) that it never reads the same as a bound it fails or passes against. */
function valueText(value, spec) {
  let digits = 2;
  const bounds = [spec.lower, spec.upper].filter((b) => b != null && Number.isFinite(b) && b !== value);
  while (digits < 5 && Number.isFinite(value) && bounds.some((b) => value.toFixed(digits) === b.toFixed(digits))) digits += 1;
  return num(value, spec.unit, digits);
}

function rangeText(t) {
  if (t.lower == null && t.upper == null) return "no threshold";
  if (t.lower == null) return `≤ ${num(t.upper, t.unit)}`;
  return `${num(t.lower, "")}–${num(t.upper, t.unit)}`;
}

async function specs() {
  if (!ctx.specs.length) ctx.specs = (await api("/api/assessment/thresholds")).items;
  return ctx.specs;
}

// -- score card -----------------------------------------------------------------------------

/** The score card of a finished `trial`, or cleared for `running` (a trial just started or prepared). */
export async function showTrialScore(trial, running = null, { reviewed = false } = {}) {
  const card = $("#score");
  if (!reviewed) ctx.runningId = !trial && running?.state === "running" ? running.id : null;
  if (!trial) {
    $("#score-trial").textContent = running ? `trial ${running.id} ${running.state === "running" ? "running" : "ready"}` : "";
    $("#verdict").dataset.verdict = "";
    $("#verdict").textContent = "The score appears when the trial ends.";
    card.replaceChildren();
    $("#rig-quality").textContent = "";
    $("#score-legend").hidden = true;
    delete $("#score-trial").dataset.trial;
    return;
  }
  try {
    const [judged, th] = await Promise.all([api(`/api/assessment/trials/${trial.id}`), api("/api/assessment/thresholds")]);
    ctx.specs = th.items;
    $("#score-trial").textContent = `trial ${trial.id}${trial.subject ? ` · ${trial.subject}` : ""}${reviewed ? " (reviewed)" : ""}`;
    $("#score-trial").dataset.trial = String(trial.id);
    $("#verdict").dataset.verdict = judged.verdict;
    // The verdict is on the safety metrics (⚠); a pass with skill metrics outside their range says so.
    const skillMisses = judged.metrics.filter((m) => m.passed === false && th.items.find((s) => s.key === m.key)?.category !== "safety");
    const detail = judged.failed_safety.length
      ? `: ${judged.failed_safety.map((k) => th.items.find((s) => s.key === k).label.toLowerCase()).join(", ")}`
      : judged.verdict === "pass" && skillMisses.length
        ? ` on safety; to work on: ${skillMisses.map((m) => th.items.find((s) => s.key === m.key).label.toLowerCase()).join(", ")}` : "";
    $("#verdict").textContent = VERDICT_TEXT[judged.verdict].replace(/\.$/, detail ? "" : ".") + detail;
    const rows = th.items.map((spec) => {
      const m = judged.metrics.find((x) => x.key === spec.key);
      const row = document.createElement("div");
      row.className = "metric";
      row.dataset.metric = spec.key;
      row.dataset.passed = m.passed == null ? "" : String(m.passed);
      const chip = m.passed == null ? "" : m.passed ? "pass" : "fail";
      row.innerHTML = `<dt></dt><dd><span class="value"></span> <span class="chip ${chip === "pass" ? "ok" : chip === "fail" ? "bad" : ""}"></span></dd><dd class="limit"></dd>`;
      row.querySelector("dt").textContent = `${spec.label}${spec.category === "safety" ? " ⚠" : ""}`;
      row.querySelector("dt").title = `${spec.category}: ${spec.why}`;
      row.querySelector(".value").textContent = valueText(m.value, spec);
      row.querySelector(".chip").textContent = chip;
      row.querySelector(".chip").hidden = !chip;
      row.querySelector(".limit").textContent = rangeText(spec);
      return row;
    });
    card.replaceChildren(...rows);
    $("#score-legend").hidden = !th.items.some((spec) => spec.category === "safety");
    if (!reviewed) announce(`Trial ${trial.id} ${trial.state}. ${$("#verdict").textContent.replace(/\.$/, "")}.`);
    $("#rig-quality").textContent = `Rig quality (not the trainee's score): tracking RMSD ${num(judged.rmsd_percent, "%")}`;
  } catch (error) {
    $("#verdict").textContent = `No score: ${errorText(error)}`;
  }
  if (reviewed) return; // a past trial: the curve and the cohort have it already
  document.dispatchEvent(new CustomEvent("sinusim:trial-finished", { detail: { trial } }));
  refreshCurve();
}

// -- learning curves -------------------------------------------------------------------------

function curvePlot(spec) {
  let entry = ctx.curvePlots.get(spec.key);
  if (entry) return entry;
  const box = document.createElement("figure");
  box.className = "curve";
  box.dataset.metric = spec.key;
  box.innerHTML = `<figcaption></figcaption><div class="curve-plot"></div>`;
  box.querySelector("figcaption").textContent = `${spec.label}${spec.unit !== "-" ? ` [${spec.unit}]` : ""}`;
  $("#curve-grid").append(box);
  entry = { box, threshold: spec };
  entry.plot = linePlot(box.querySelector(".curve-plot"), {
    title: spec.label, xLabel: "trial", yLabel: spec.unit === "-" ? "" : spec.unit, height: 130, integerX: true,
    yInclude: () => [entry.threshold.lower, entry.threshold.upper], // the threshold stays in view beside the values
    hooks: markersPlugin(() => {
      const t = entry.threshold;
      const y = [];
      if (t.upper != null) y.push({ value: t.upper, color: "#b7791f", dash: [5, 3], width: 1.5, label: t.lower != null ? "" : "threshold" });
      if (t.lower != null) y.push({ value: t.lower, color: "#b7791f", dash: [5, 3], width: 1.5 });
      return { y };
    }),
    series: [{ label: "value", unit: spec.unit === "-" ? "" : spec.unit, color: "#5f6673", points: true }, { label: "pass", color: "#1e7b45", points: true, width: 0, mark: true },
      { label: "fail", color: "#c0392b", points: true, width: 0, mark: true }],
  });
  entry.plot.nowWord = "last";
  ctx.curvePlots.set(spec.key, entry);
  return entry;
}

export async function refreshCurve() {
  const { name, subject } = ctx.currentSubject();
  $("#curve-subject").textContent = name ? `of ${name}` : "";
  const empty = $("#curve-empty");
  if (!subject) {
    empty.hidden = false;
    empty.textContent = name ? "No trials of this subject yet." : "Choose a subject to see the learning curve.";
    $("#curve-grid").hidden = true;
    $("#proficiency").textContent = "";
    return;
  }
  let curve;
  try {
    curve = await api(`/api/assessment/subjects/${subject.id}/curve`);
  } catch (error) {
    empty.hidden = false;
    empty.textContent = errorText(error);
    return;
  }
  const p = curve.proficiency;
  $("#proficiency").dataset.proficient = String(p.proficient);
  $("#proficiency").textContent = p.proficient
    ? `Proficient: ${p.k_consecutive} passing trials in a row (reached at trial ${p.proficient_at_trial}). ${p.passes} of ${p.attempts} passed.`
    : `Not yet proficient: ${p.current_streak} of ${p.k_consecutive} passing trials in a row. ${p.passes} of ${p.attempts} passed.`;
  const scored = curve.trials.filter((t) => t.status === "complete");
  empty.hidden = scored.length > 0;
  empty.textContent = "No complete trials yet (with contact and fracture).";
  $("#curve-grid").hidden = scored.length === 0;
  if (!scored.length) return;
  const x = scored.map((_, i) => i + 1);
  for (const spec of curve.thresholds) {
    const entry = curvePlot(spec);
    entry.threshold = spec;
    const values = scored.map((t) => t.metrics.find((m) => m.key === spec.key).value);
    const passed = scored.map((t) => t.metrics.find((m) => m.key === spec.key).passed);
    entry.plot.setData([x, values, values.map((v, i) => (passed[i] === true ? v : null)), values.map((v, i) => (passed[i] === false ? v : null))]);
    entry.box.querySelector(".curve-plot").setAttribute("aria-label",
      `${spec.label}: ${values.map((v) => num(v, spec.unit)).join(", ")}; threshold ${rangeText(spec)}`);
  }
}

// -- instructor: proficiency settings ---------------------------------------------------------

async function refreshProficiency() {
  if (!token.get()) return;
  const [th, subjects] = await Promise.all([api("/api/assessment/thresholds"), api("/api/subjects")]);
  ctx.specs = th.items;
  const rules = th.rules;
  $("#rule-k").value = rules.mad_factor;
  for (const [, sel] of RULE_FIELDS) $(sel).removeAttribute("aria-invalid");
  $("#rule-min").value = rules.min_expert_trials;
  $("#rule-consecutive").value = rules.k_consecutive;
  const experts = new Set(th.experts.map((e) => e.subject_id));
  $("#expert-list").replaceChildren(...subjects.items.map((s) => {
    const li = document.createElement("li");
    const label = document.createElement("label");
    const box = Object.assign(document.createElement("input"), { type: "checkbox", checked: experts.has(s.id) });
    box.dataset.subject = s.id;
    box.addEventListener("change", () => setExpert(s.id, box.checked));
    label.append(box, ` ${s.name}`);
    li.append(label);
    return li;
  }));
  $("#threshold-table tbody").replaceChildren(...th.items.map((t) => {
    const tr = document.createElement("tr");
    tr.dataset.metric = t.key;
    const manual = rules.manual[t.key];
    tr.innerHTML = `<td></td><td></td><td></td><td class="num"></td><td class="num"></td><td class="rng"></td><td></td>
      <td><input class="man-lo" type="text" inputmode="decimal" autocomplete="off" aria-label="lowest passing value"> – <input class="man-hi" type="text" inputmode="decimal" autocomplete="off" aria-label="highest passing value">
        <small class="man-note muted" hidden></small><small class="man-error error"></small></td>`;
    const td = tr.querySelectorAll("td");
    td[0].textContent = t.label;
    td[0].title = t.why;
    td[1].textContent = t.unit;
    td[2].textContent = t.category;
    td[3].textContent = num(t.median, "");
    td[4].textContent = num(t.mad, "");
    td[5].textContent = rangeText(t);
    td[6].textContent = `${t.source}: ${t.rule}`;
    tr.querySelector(".man-lo").value = manual?.lower ?? "";
    tr.querySelector(".man-hi").value = manual?.upper ?? "";
    const lowerIsBetter = t.direction === "lower";
    tr.querySelector(".man-lo").disabled = lowerIsBetter;
    const note = tr.querySelector(".man-note");
    note.hidden = !lowerIsBetter;
    note.id = `man-note-${t.key}`;
    note.textContent = "Lower is better: only a highest passing value.";
    if (lowerIsBetter) tr.querySelector(".man-lo").setAttribute("aria-describedby", note.id);
    tr.dataset.direction = t.direction;
    tr.dataset.label = t.label;
    tr.dataset.unit = t.unit;
    return tr;
  }));
}

async function setExpert(id, expert) {
  try {
    await api(`/api/assessment/experts/${id}`, { method: "PUT", body: { expert }, auth: true });
    setMessage($("#prof-msg"), expert ? "Marked as expert: the thresholds follow their trials." : "No longer an expert.");
  } catch (error) {
    setMessage($("#prof-msg"), errorText(error), true);
  }
  await Promise.all([refreshProficiency(), refreshCohort(), refreshCurve()]);
}

/** The rules form's fields: [body key, input, label, rule]. */
const RULE_FIELDS = [
  ["mad_factor", "#rule-k", "k of median + k MAD", { exclusiveMin: 0, max: 10 }],
  ["min_expert_trials", "#rule-min", "Expert trials needed", { integer: true, min: 1, max: 1000 }],
  ["k_consecutive", "#rule-consecutive", "Passes in a row for proficient (K)", { integer: true, min: 1, max: 100 }],
];
const RULE_LABELS = Object.fromEntries(RULE_FIELDS.map(([key, , label]) => [key, label]));
/** Every metric scored is a size, a time or a rate of a push: none can be negative. */
const NON_NEGATIVE = new Set(["plunge_depth_mm", "reaction_time_s", "overshoot_n", "peak_force_n", "fracture_force_n",
  "indentation_rate_mm_s", "indentation_rate_cv", "time_in_contact_s", "time_to_fracture_s"]);

/** One metric row's hand-set threshold: { value: {lower, upper} | null } or { error }. */
function manualThreshold(tr) {
  const lo = tr.querySelector(".man-lo");
  const hi = tr.querySelector(".man-hi");
  const min = NON_NEGATIVE.has(tr.dataset.metric) ? 0 : undefined;
  const unit = tr.dataset.unit;
  const a = lo.disabled ? { value: null } : checkNumber(lo.value, { required: false, min, unit });
  const b = checkNumber(hi.value, { required: false, min, unit });
  lo.setAttribute("aria-invalid", String(Boolean(a.error)));
  hi.setAttribute("aria-invalid", String(Boolean(b.error)));
  if (a.error) return { error: `lowest passing value ${a.error}` };
  if (b.error) return { error: `highest passing value ${b.error}` };
  if (a.value === null && b.value === null) return { value: null };
  if (a.value !== null && b.value !== null && a.value > b.value) {
    lo.setAttribute("aria-invalid", "true");
    hi.setAttribute("aria-invalid", "true");
    return { error: "the lowest passing value must not be above the highest" };
  }
  return { value: { lower: a.value, upper: b.value } };
}

async function saveRules(event) {
  event.preventDefault();
  const msg = $("#prof-msg");
  const errors = [];
  const manual = {};
  for (const tr of document.querySelectorAll("#threshold-table tbody tr")) {
    const { value, error } = manualThreshold(tr);
    tr.querySelector(".man-error").textContent = error ? `${error[0].toUpperCase()}${error.slice(1)}.` : "";
    if (error) errors.push(`${tr.dataset.label}: ${error}`);
    else if (value) manual[tr.dataset.metric] = value;
  }
  const body = { manual };
  for (const [key, sel, label, rule] of RULE_FIELDS) {
    const { value, error } = checkNumber($(sel).value, rule);
    $(sel).setAttribute("aria-invalid", String(Boolean(error)));
    if (error) errors.push(`${label}: ${error}`);
    body[key] = value;
  }
  if (errors.length) {
    setMessage(msg, `Not saved. ${errors.join("; ")}.`, true);
    return; // nothing is sent
  }
  try {
    await api("/api/assessment/rules", { method: "PUT", body, auth: true });
    setMessage(msg, "Saved: every trial is judged against these thresholds now.");
  } catch (error) {
    setMessage(msg, errorText(error, RULE_LABELS), true);
  }
  await Promise.all([refreshProficiency(), refreshCohort(), refreshCurve()]);
}

// -- instructor: cohort table -----------------------------------------------------------------

function sortValue(row, key) {
  if (key === "name") return row.name.toLowerCase();
  if (key === "trials") return row.trials;
  if (key === "passes") return row.proficiency.passes;
  if (key === "proficient") return Number(row.proficiency.proficient) * 1000 + row.proficiency.current_streak;
  return row.metrics[key]?.last ?? null;
}

function renderCohort() {
  const cohort = ctx.cohort;
  if (!cohort) return;
  const { key, dir } = ctx.sort;
  const head = $("#cohort-table thead tr");
  const cols = [["name", "Trainee"], ["trials", "Trials"], ["passes", "Passes"], ["proficient", "Proficient"],
    ...cohort.metrics.map((m) => [m.key, `${m.label}${m.unit !== "-" ? ` [${m.unit}]` : ""}`])];
  head.replaceChildren(...cols.map(([k, label]) => {
    const th = document.createElement("th");
    const b = Object.assign(document.createElement("button"), { type: "button", className: "sort", textContent: label });
    b.dataset.sort = k;
    th.setAttribute("aria-sort", k === key ? (dir > 0 ? "ascending" : "descending") : "none");
    b.addEventListener("click", () => {
      ctx.sort = { key: k, dir: k === key ? -dir : 1 };
      renderCohort();
    });
    th.append(b);
    return th;
  }));
  const rows = [...cohort.items].sort((a, b) => {
    const va = sortValue(a, key);
    const vb = sortValue(b, key);
    if (va == null) return 1;
    if (vb == null) return -1;
    return (va < vb ? -1 : va > vb ? 1 : 0) * dir;
  });
  $("#cohort-table tbody").replaceChildren(...rows.map((r) => {
    const tr = document.createElement("tr");
    tr.dataset.subject = r.name;
    const p = r.proficiency;
    const cells = [
      `${r.name}${r.expert ? " (expert)" : ""}`, String(r.trials), `${p.passes} / ${p.attempts}`,
      p.proficient ? `yes (trial ${p.proficient_at_trial})` : `no · streak ${p.current_streak}/${p.k_consecutive}`,
    ];
    for (const c of cells) tr.append(Object.assign(document.createElement("td"), { textContent: c }));
    tr.children[3].dataset.proficient = String(p.proficient);
    for (const m of cohort.metrics) {
      const s = r.metrics[m.key];
      const td = document.createElement("td");
      td.className = "num";
      td.dataset.metric = m.key;
      if (!s.n) td.textContent = "–";
      else {
        // improving is null for one value or a change below the metric's meaningful difference
        const arrow = s.trend_per_trial == null ? "" : s.improving == null ? "→ steady" : s.improving ? "▲ better" : "▼ worse";
        td.innerHTML = `<span class="last"></span> <span class="best muted"></span> <span class="trend-arrow"></span>`;
        td.querySelector(".last").textContent = num(s.last, "");
        td.querySelector(".best").textContent = `best ${num(s.best, "")}`;
        td.querySelector(".trend-arrow").textContent = arrow;
        td.querySelector(".trend-arrow").dataset.improving = String(s.improving);
        td.title = `last ${num(s.last, m.unit)}, best ${num(s.best, m.unit)}, trend ${num(s.trend_per_trial, m.unit, 3)} per trial over the last 5`;
      }
      tr.append(td);
    }
    return tr;
  }));
}

async function refreshCohort() {
  try {
    ctx.cohort = await api("/api/assessment/cohort");
    renderCohort();
  } catch (error) {
    $("#cohort-msg").textContent = errorText(error);
  }
}

/** The instructor signed in or out (from app.js). */
export function onSignedIn(signedIn) {
  if (signedIn) refreshProficiency().catch((error) => ($("#prof-msg").textContent = errorText(error)));
}

export function initAssessment({ currentSubject }) {
  ctx.currentSubject = currentSubject;
  $("#rules-form").addEventListener("submit", saveRules);
  $("#tab-instructor").addEventListener("click", () => {
    refreshProficiency().catch(() => undefined);
    refreshCohort();
  });
  document.addEventListener("sinusim:subject", () => refreshCurve());
  // A past trial picked for review: the score card shows that trial too, unless one runs now (L13).
  document.addEventListener("sinusim:review", (e) => {
    const { trial, picked } = e.detail ?? {};
    if (picked && trial && ctx.runningId == null) showTrialScore(trial, null, { reviewed: true });
  });
  document.addEventListener("sinusim:trial-finished", () => refreshCohort());
  specs().catch(() => undefined);
  refreshCohort();
}
