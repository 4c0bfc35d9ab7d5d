// Trial review (issue #17): the whole trial's curves with the fracture and the task phases marked, and a
// replay (0.25-2x) that drives the 3-D scene from the stored samples through PUT /api/replay.

import { api, errorText, query } from "./api.js";
import { fractureMark, markersPlugin } from "./markers.js";
import { linePlot } from "./plots.js";

const MAX_POINTS = 3000;
const SEEK_EVERY_MS = 100;
const BAND_COLORS = {
  approach: "rgba(138,143,152,0.10)", contact: "rgba(234,179,8,0.14)", loading: "rgba(234,138,8,0.14)",
  fracture: "rgba(197,48,48,0.16)", stop: "rgba(31,138,76,0.14)",
};
const $ = (sel) => document.querySelector(sel);

const view = { trial: null, t: [], duration: 0, cursor: 0, playing: false, speed: 1, t0: 0, from: 0, plots: null, lastSeek: 0 };

function marks() {
  const trainee = view.trial?.metrics?.trainee;
  const phases = trainee?.phases ?? [];
  const bands = phases
    // The fracture marker already names the fracture band's start: one label, not two on top of each other.
    .map((p, i) => ({ from: p.t_s, to: phases[i + 1]?.t_s ?? view.duration, color: BAND_COLORS[p.phase],
      label: p.phase === "fracture" && trainee?.fracture_t_s != null ? "" : p.phase }))
    .filter((b) => b.color);
  const cursor = [{ value: view.cursor, color: "#1d2330", width: 1.5, dash: [4, 3] }];
  return { bands, x: [...fractureMark(trainee?.fracture_t_s), ...cursor] };
}

function orbitLine() {
  const trainee = view.trial?.metrics?.trainee;
  const k = trainee?.fracture_t_s == null ? -1 : view.t.findIndex((t) => t >= trainee.fracture_t_s);
  return k < 0 ? [] : [{ value: view.pos[k], label: "orbit (fracture point)", color: "#c53030", dash: [6, 4] }];
}

function plots() {
  view.plots ??= {
    force: linePlot($("#review-force"), {
      title: "Review: force", xLabel: "t [s]", xUnit: "s", yLabel: "force [N]", yRange: [0, 8], height: 180,
      hooks: markersPlugin(marks),
      series: [{ label: "operator force", unit: "N", width: 2 }, { label: "felt (tissue) force", unit: "N", color: "#7c3aed", width: 2.5 }],
    }),
    disp: linePlot($("#review-disp"), {
      title: "Review: position", xLabel: "t [s]", xUnit: "s", yLabel: "position [mm]", yRange: [-20, 20], height: 180,
      hooks: markersPlugin(() => ({ ...marks(), y: orbitLine() })),
      series: [{ label: "tool", unit: "mm", color: "#1e7b45", width: 2 }],
    }),
  };
  return view.plots;
}

function phaseText(trainee) {
  if (!trainee) return "No task phases were recorded for this trial.";
  const list = trainee.phases.map((p) => `${p.phase} ${p.t_s.toFixed(2)} s`).join(" · ");
  const status = { complete: "", no_contact: " No contact: not scored.", no_fracture: " No fracture: not scored as complete." }[trainee.status];
  return `${list}.${status}${trainee.end_reason ? ` Ended: ${trainee.end_reason}.` : ""}`;
}

function renderCursor() {
  $("#review-scrub").value = String(view.cursor);
  $("#review-time").textContent = `${view.cursor.toFixed(2)} / ${view.duration.toFixed(2)} s`;
  $("#review-play").textContent = view.playing ? "Pause" : "Play";
  $("#review-play").setAttribute("aria-pressed", String(view.playing));
  for (const p of Object.values(view.plots ?? {})) p.plot.redraw(false, false);
}

let sending = Promise.resolve();

/** Steer the server's replay; the requests go one after another, so the last one set wins. */
function sendReplay(playing) {
  if (!view.trial) return sending;
  const body = { trial_id: view.trial.id, t_s: view.cursor, speed: view.speed, playing };
  sending = sending.then(async () => {
    try {
      await api("/api/replay", { method: "PUT", body });
      $("#review-msg").textContent = "";
    } catch (error) {
      $("#review-msg").textContent = `3-D replay: ${errorText(error)}`;
    }
  });
  return sending;
}

function tick(now) {
  if (!view.playing) return;
  view.cursor = Math.min(view.from + ((now - view.t0) / 1000) * view.speed, view.duration);
  if (view.cursor >= view.duration) view.playing = false;
  renderCursor();
  if (view.playing) requestAnimationFrame(tick);
}

function play() {
  if (view.cursor >= view.duration) view.cursor = 0;
  view.playing = true;
  view.from = view.cursor;
  view.t0 = performance.now();
  sendReplay(true);
  renderCursor();
  requestAnimationFrame(tick);
}

function pause() {
  view.playing = false;
  sendReplay(false);
  renderCursor();
}

/** Show the review of `trial` (a trial object or id): its whole curves, phases and the replay controls. */
export async function openReview(trial, { picked = false } = {}) {
  try {
    const t = typeof trial === "object" ? trial : await api(`/api/trials/${trial}`);
    const every = Math.max(1, Math.ceil((t.sample_count || 1) / MAX_POINTS));
    const samples = await api(`/api/trials/${t.id}/samples${query({ every })}`);
    const col = (name) => samples.rows.map((r) => r[samples.fields.indexOf(name)]);
    view.trial = t;
    view.t = col("t");
    view.pos = col("position_m").map((x) => (x == null ? null : x * 1000));
    view.duration = view.t.length ? view.t[view.t.length - 1] : 0;
    view.cursor = 0;
    view.playing = false;
    $("#review-card").hidden = false;
    $("#review-empty").hidden = true;
    $("#review-title").textContent = `trial ${t.id} · ${t.subject || "no subject"}${t.condition ? ` · ${t.condition}` : ""}`;
    $("#review-phases").textContent = phaseText(t.metrics?.trainee);
    const scrub = $("#review-scrub");
    scrub.max = String(view.duration);
    scrub.disabled = !view.t.length;
    $("#review-play").disabled = !view.t.length;
    const p = plots();
    p.force.setData([view.t, col("force_n"), col("tissue_force_n")]);
    p.disp.setData([view.t, view.pos]);
    renderCursor();
    document.dispatchEvent(new CustomEvent("sinusim:review", { detail: { trialId: t.id, trial: t, picked } }));
  } catch (error) {
    $("#review-msg").textContent = `Cannot review: ${errorText(error)}`;
  }
}

async function refreshPicker(name) {
  const pick = $("#review-pick");
  const page = await api(`/api/trials${query({ subject: name || undefined, state: "completed", limit: 50 })}`).catch(() => ({ items: [] }));
  const keep = pick.value;
  pick.replaceChildren(new Option("Review a past trial…", ""), ...page.items.map((t) => new Option(
    `trial ${t.id} · ${new Date(t.created_at).toLocaleString([], { dateStyle: "short", timeStyle: "short" })}${t.condition ? ` · ${t.condition}` : ""}`, String(t.id))));
  pick.value = [...pick.options].some((o) => o.value === keep) ? keep : "";
}

export function initReview({ currentSubject }) {
  $("#review-play").addEventListener("click", () => (view.playing ? pause() : play()));
  $("#review-speed").addEventListener("change", (e) => {
    view.speed = Number(e.target.value);
    if (view.playing) play();
  });
  $("#review-scrub").addEventListener("input", (e) => {
    view.playing = false;
    view.cursor = Number(e.target.value);
    renderCursor();
    const now = performance.now();
    if (now - view.lastSeek > SEEK_EVERY_MS) {
      view.lastSeek = now;
      sendReplay(false);
    }
  });
  $("#review-scrub").addEventListener("change", () => sendReplay(false));
  $("#review-live").addEventListener("click", async () => {
    view.playing = false;
    renderCursor();
    await sending; // after any PUT still on its way, which would otherwise bring the replay back
    await api("/api/replay", { method: "DELETE" }).catch(() => undefined);
    $("#review-msg").textContent = "The 3-D scene shows the live rig again.";
  });
  $("#review-pick").addEventListener("change", (e) => e.target.value && openReview(Number(e.target.value), { picked: true }));
  document.addEventListener("click", (e) => {
    const button = e.target.closest("[data-review-trial]");
    if (!button) return;
    openReview(Number(button.dataset.reviewTrial), { picked: true });
    document.querySelector("#tab-trainee")?.click();
    $("#review-card").scrollIntoView({ behavior: "smooth", block: "start" });
  });
  const pickFor = () => refreshPicker(currentSubject().name);
  document.addEventListener("sinusim:subject", pickFor);
  document.addEventListener("sinusim:trial-finished", pickFor);
  pickFor();
}
