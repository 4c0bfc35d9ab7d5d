// Instructor: compare N trials (up to trials.js MAX_SELECTED), aligned at first contact, at the fracture
// or at the start: force over time, tool position over time, and force against indentation.
//
//   initOverlay() -> { show(ids) }
//
// Aligned at contact, time 0 is the first sample in contact and the indentation is measured from
// where the tool touched; aligned at fracture, both are measured from the fracture. A trial
// without that event is left out, and the page says which.

import { api, errorText } from "./api.js";
import { PALETTE, plotControls, xyPlot } from "./plots.js";
import { $ } from "./ui.js";

const OVERLAY_POINTS = 1500;
const cache = new Map(); // trial id -> curves
let ids = [];
let views = [];
let drawn = "";

/** Columns of one trial's decimated samples and its events' indices. */
async function curves(id) {
  if (cache.has(id)) return cache.get(id);
  const trial = await api(`/api/trials/${id}`);
  const every = Math.max(1, Math.ceil((trial.sample_count || 1) / OVERLAY_POINTS));
  const { fields, rows } = await api(`/api/trials/${id}/samples?every=${every}`);
  const col = (name) => rows.map((r) => r[fields.indexOf(name)]);
  const phase = col("phase");
  const c = {
    id, subject: trial.subject, t: col("t"), force: col("force_n"), tissue: col("tissue_force_n"),
    pos: col("position_m").map((x) => (x == null ? null : x * 1000)),
    contact: phase.findIndex((p) => p && p !== "no_contact"), fracture: phase.findIndex((p) => p === "fractured"),
  };
  if (trial.state === "completed" || trial.state === "aborted") cache.set(id, c);
  return c;
}

function aligned(c, at, forceKey) {
  const k = at === "start" ? 0 : c[at];
  if (k < 0) return null;
  const t0 = c.t[k];
  const ref = at === "start" ? (c.contact >= 0 ? c.pos[c.contact] : c.pos[0]) : c.pos[k];
  return {
    t: c.t.map((t) => t - t0), force: c[forceKey], pos: c.pos,
    indent: c.pos.map((p) => (p == null || ref == null ? null : p - ref)),
  };
}

function build(series) {
  for (const v of views) v.destroy();
  const mk = (sel, xLabel, xUnit, yLabel, yUnit, xRange, yRange) => xyPlot($(sel), {
    title: $(sel).closest("figure").querySelector("figcaption").textContent,
    xLabel, xUnit, yLabel, xRange, yRange, series: series.map((s) => ({ ...s, unit: yUnit })),
  });
  views = [
    mk("#plot-ov-force", "t [s]", "s", "force [N]", "N", null, [0, 8]),
    mk("#plot-ov-disp", "t [s]", "s", "position [mm]", "mm", null, [-20, 20]),
    mk("#plot-ov-fd", "indentation [mm]", "mm", "force [N]", "N", [-5, 20], [0, 8]),
  ];
  plotControls($("#overlay-controls"), views, { pause: false });
}

async function draw() {
  const at = $("#overlay-align").value;
  const forceKey = $("#overlay-force").value;
  const msg = $("#overlay-msg");
  $("#overlay-ids").closest(".overlay").dataset.count = String(ids.length);
  $("#overlay-ids").textContent = ids.length ? `${ids.length} trial${ids.length === 1 ? "" : "s"}: ${ids.join(", ")}` : "tick trials in the table (up to 10)";
  if (!ids.length) {
    for (const v of views) v.destroy();
    views = [];
    $("#overlay-controls").replaceChildren();
    msg.textContent = "";
    drawn = "";
    return;
  }
  try {
    const all = await Promise.all(ids.map(curves));
    const kept = [];
    const left = [];
    for (const c of all) {
      const a = aligned(c, at, forceKey);
      if (a) kept.push([c, a]);
      else left.push(c.id);
    }
    const key = `${at}|${forceKey}|${kept.map(([c]) => c.id).join(",")}`;
    if (key !== drawn) build(kept.map(([c], i) => ({ label: `trial ${c.id}${c.subject ? ` (${c.subject})` : ""}`, color: PALETTE[i % PALETTE.length] })));
    drawn = key;
    views[0].setData([null, ...kept.map(([, a]) => [a.t, a.force])]);
    views[1].setData([null, ...kept.map(([, a]) => [a.t, a.pos])]);
    views[2].setData([null, ...kept.map(([, a]) => [a.indent, a.force])]);
    const words = { contact: "first contact", fracture: "the fracture", start: "the trial start" };
    msg.textContent = `Time 0 is ${words[at]}.` + (left.length ? ` Left out (no ${at === "fracture" ? "fracture" : "contact"}): trial ${left.join(", ")}.` : "");
  } catch (error) {
    msg.textContent = errorText(error);
  }
}

export function initOverlay({ onClear }) {
  $("#overlay-align").addEventListener("change", draw);
  $("#overlay-force").addEventListener("change", draw);
  $("#overlay-clear").addEventListener("click", onClear);
  return {
    show(next) {
      ids = [...next];
      draw();
    },
  };
}
