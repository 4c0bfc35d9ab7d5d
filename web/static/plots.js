// Plot factory on uPlot (vendored at /static/vendor/uplot, global `uPlot`), shared by every plot of the page.
//
//   linePlot(el, opts) -> PlotView    series against one x: data = [x, y1, y2, ...]
//   xyPlot(el, opts)   -> PlotView    each series its own x (uPlot mode 2): data = [null, [xs, ys], ...]
//   plotControls(bar, views)          Pause/Resume and Reset-zoom buttons for a set of views
//   PALETTE                           colours for N series (distinct, readable on white)
//
// opts: { title, xLabel, yLabel, series: [{ label, unit, color, width, dash, points, mark }],
//         xRange: [lo, hi], yRange: [lo, hi], yInclude, integerX, height, hooks }
// xRange / yRange are the fixed default ranges: the axis shows at least that span and grows
// (autoscale) only when the data leave it, so sensor noise at rest is not blown up to full scale.
// yInclude() returns values the y axis must also show (a threshold line beside the data).
// A `mark` series re-draws points of another in its colour (pass / fail): its readout item is its label alone,
// shown only where it has a point ("value 6.01 mm · pass", not "pass 6.01 mm · fail –").
// PlotView: { plot, setData(data), pause(), resume(), paused, zoomed, resetZoom(), destroy(), el,
//   nowWord (the readout's word for the latest x, "now" unless set) }.
// Each view shows its legend as a readout line: the values under the cursor (mouse, or the
// arrow keys when the plot has focus), else the latest values; that line is also the plot's
// text alternative (aria-describedby). Drag to zoom (that pauses a live plot); keys + / - zoom,
// 0 or Escape resets. Axis sizes follow the widest tick label, so tick labels never run into
// the axis titles.

export const PALETTE = ["#c0392b", "#1f5fbf", "#1e7b45", "#8e44ad", "#b35900", "#0f7c8c", "#6b4f2a", "#c2185b", "#455a64", "#7a7a00"];
const PLOT_HEIGHT = 210;
const FONT = "12px system-ui, sans-serif";
const LABEL_FONT = "600 12px system-ui, sans-serif";
const AXIS_COLOR = "#1d2330";
const GRID_COLOR = "#e3e6ea";
const INTEGER_INCRS = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000];
let nextId = 0;

/** Axis size (px) that fits its widest tick label: the y tick labels never overlap the title. */
function axisSize(self, values, axisIdx, cycleNum) {
  const axis = self.axes[axisIdx];
  if (cycleNum > 1) return axis._size;
  const ticks = axis.ticks?.size ?? 10;
  if (axis.side % 2 === 0) return ticks + 22; // horizontal axis: one line of text
  const ctx = self.ctx;
  ctx.save();
  ctx.font = FONT;
  const widest = Math.max(0, ...(values ?? []).map((v) => ctx.measureText(String(v)).width));
  ctx.restore();
  return Math.ceil(widest + ticks + 10);
}

function axis(label, extra = {}) {
  return { label, font: FONT, labelFont: LABEL_FONT, labelSize: 20, labelGap: 2, stroke: AXIS_COLOR,
    grid: { stroke: GRID_COLOR, width: 1 }, ticks: { stroke: GRID_COLOR, size: 6 }, size: axisSize, ...extra };
}

/** A range that never shows less than [lo, hi]; it widens, padded, only when the data leave it. */
function floorRange(view, lo, hi, include = null) {
  return (u, min, max) => {
    if (view.zoomed && min != null && max != null && min < max) return [min, max];
    for (const w of include?.() ?? []) {
      if (!Number.isFinite(w)) continue;
      min = min == null || !Number.isFinite(min) ? w : Math.min(min, w);
      max = max == null || !Number.isFinite(max) ? w : Math.max(max, w);
    }
    if (min == null || max == null || !Number.isFinite(min) || !Number.isFinite(max)) return [lo ?? 0, hi ?? 1];
    if (lo == null || hi == null) return min === max ? [min - 1, max + 1] : uPlot.rangeNum(min, max, 0.05, true);
    let a = Math.min(min, lo);
    let b = Math.max(max, hi);
    const pad = 0.05 * (b - a);
    if (min < lo) a -= pad;
    if (max > hi) b += pad;
    return [a, b];
  };
}

function seriesOpts(s, i) {
  return { label: s.label, stroke: s.color ?? PALETTE[i % PALETTE.length], width: s.width ?? 1.5, dash: s.dash,
    points: { show: s.points ?? false } };
}

function valueText(value, unit) {
  if (value == null || !Number.isFinite(value)) return "–";
  const digits = Math.abs(value) >= 100 ? 0 : Math.abs(value) >= 10 ? 1 : 2;
  return `${value.toFixed(digits)}${unit ? ` ${unit}` : ""}`;
}

/** The readout line under a plot: one item per series (its swatch is the legend). */
function buildReadout(view, series, xLabel, xUnit) {
  const line = document.createElement("p");
  line.className = "readout";
  line.id = `readout-${(nextId += 1)}`;
  const where = document.createElement("span");
  where.className = "readout-x";
  line.append(where);
  const values = series.map((s, i) => {
    const item = document.createElement("span");
    item.className = "readout-item";
    const swatch = document.createElement("i");
    swatch.className = "swatch";
    swatch.style.background = s.color ?? PALETTE[i % PALETTE.length];
    if (s.dash) swatch.classList.add("dashed");
    const value = document.createElement("b");
    item.append(swatch, s.mark ? s.label : `${s.label} `, value);
    line.append(item);
    return value;
  });
  view.readout = { line, where, values, series, xLabel, xUnit };
  return line;
}

function lastFinite(arr) {
  for (let i = (arr?.length ?? 0) - 1; i >= 0; i -= 1) if (arr[i] != null && Number.isFinite(arr[i])) return i;
  return -1;
}

/** Shared behaviour of both kinds of plot. */
function makeView(el, opts, build) {
  el.classList.add("plot-view");
  el.replaceChildren();
  const canvasBox = document.createElement("div");
  canvasBox.className = "plot-canvas";
  el.append(canvasBox);
  const view = { el, paused: false, zoomed: false, data: null, cursorIdx: null, onChange: null };
  el.plotView = view; // reachable from the element (other modules, tests)
  el.append(buildReadout(view, opts.series, opts.xLabel, opts.xUnit));
  el.tabIndex = 0;
  el.setAttribute("role", "group");
  el.setAttribute("aria-label", `${opts.title ?? opts.yLabel} plot. Arrow keys move the cursor, plus and minus zoom, 0 resets.`);
  el.setAttribute("aria-describedby", view.readout.line.id);
  const height = opts.height ?? PLOT_HEIGHT;
  const uopts = build(view, height);
  uopts.width = Math.max(200, el.clientWidth || 400);
  uopts.height = height;
  uopts.legend = { show: false };
  uopts.hooks = {
    ...(opts.hooks ?? {}),
    setCursor: [...(opts.hooks?.setCursor ?? []), () => view.updateReadout?.()],
    setSelect: [...(opts.hooks?.setSelect ?? []), (u) => {
      if (u.select.width > 4 || u.select.height > 4) view.markZoomed();
    }],
  };
  const { empty, ...config } = uopts;
  view.plot = new uPlot(config, empty, canvasBox);
  canvasBox.querySelector("canvas")?.setAttribute("aria-hidden", "true");

  view.setData = (data) => {
    view.latest = data;
    if (view.paused) return;
    view.data = data;
    view.plot.setData(data, !view.zoomed);
    view.updateReadout();
  };
  view.pause = () => {
    // The telemetry window grows its arrays in place: freeze a copy, or a redraw would show new data.
    const copy = (d) => (Array.isArray(d) ? d.map(copy) : d);
    if (view.data && !view.paused) {
      view.data = copy(view.data);
      view.plot.setData(view.data, false);
    }
    view.paused = true;
    view.onChange?.();
  };
  view.resume = () => {
    view.paused = false;
    view.zoomed = false;
    if (view.latest) view.setData(view.latest);
    view.onChange?.();
  };
  view.markZoomed = () => {
    view.zoomed = true;
    if (opts.live) view.pause();
    view.onChange?.();
  };
  view.resetZoom = () => {
    view.zoomed = false;
    if (view.data) view.plot.setData(view.data, true);
    view.onChange?.();
  };
  view.updateReadout = () => view.readoutFn?.(view);

  el.addEventListener("keydown", (event) => keyControl(view, event));
  const observer = new ResizeObserver(() => view.plot.setSize({ width: Math.max(200, el.clientWidth), height }));
  observer.observe(el);
  view.destroy = () => {
    observer.disconnect();
    view.plot.destroy();
  };
  return view;
}

function keyControl(view, event) {
  const u = view.plot;
  const x = u.scales.x;
  if (event.key === "ArrowLeft" || event.key === "ArrowRight") {
    event.preventDefault();
    const step = u.bbox.width / devicePixelRatio / 50;
    const left = Math.min(Math.max((u.cursor.left > 0 ? u.cursor.left : u.bbox.width / devicePixelRatio / 2)
      + (event.key === "ArrowRight" ? step : -step), 0), u.bbox.width / devicePixelRatio);
    u.setCursor({ left, top: u.bbox.height / devicePixelRatio / 2 });
  } else if ((event.key === "+" || event.key === "=" || event.key === "-") && x.min != null) {
    event.preventDefault();
    const mid = (x.min + x.max) / 2;
    const half = ((x.max - x.min) / 2) * (event.key === "-" ? 2 : 0.5);
    view.markZoomed();
    u.setScale("x", { min: mid - half, max: mid + half });
  } else if (event.key === "0" || event.key === "Escape") {
    if (view.paused && view.zoomed) view.resume();
    else view.resetZoom();
  }
}

/** A plot of series against a shared x: data = [x, y1, y2, ...]. */
export function linePlot(el, opts) {
  const view = makeView(el, opts, (v) => ({
    scales: {
      x: { time: false, ...(opts.xRange ? { range: floorRange(v, ...opts.xRange) } : {}) },
      y: { range: floorRange(v, ...(opts.yRange ?? [null, null]), opts.yInclude) },
    },
    axes: [axis(opts.xLabel, opts.integerX ? { incrs: INTEGER_INCRS } : {}), axis(opts.yLabel)],
    series: [{ label: opts.xLabel }, ...opts.series.map(seriesOpts)],
    cursor: { drag: { x: true, y: false } },
    empty: [[], ...opts.series.map(() => [])],
  }));
  view.readoutFn = (v) => {
    const data = v.data;
    const r = v.readout;
    if (!data) return;
    const hover = v.plot.cursor.idx;
    const idx = hover != null && hover >= 0 ? hover : lastFinite(data[0]);
    r.where.textContent = idx < 0 ? "" : `${hover != null && hover >= 0 ? "at" : v.nowWord ?? "now"} ${r.xLabel.replace(/ \[.*\]$/, "")} ${opts.integerX ? String(data[0][idx]) : valueText(data[0][idx], r.xUnit)}:`;
    r.values.forEach((b, i) => {
      const value = idx < 0 ? null : data[i + 1][idx];
      if (!r.series[i].mark) b.textContent = valueText(value, r.series[i].unit);
      else b.parentElement.hidden = value == null || !Number.isFinite(value); // the whole item
    });
  };
  return view;
}

/** A plot where each series has its own x (uPlot mode 2): data = [null, [xs, ys], ...]. */
export function xyPlot(el, opts) {
  const view = makeView(el, opts, (v) => ({
    mode: 2,
    scales: {
      x: { time: false, auto: true, range: floorRange(v, ...(opts.xRange ?? [null, null])) },
      y: { auto: true, range: floorRange(v, ...(opts.yRange ?? [null, null])) },
    },
    axes: [axis(opts.xLabel), axis(opts.yLabel)],
    series: [{}, ...opts.series.map((s, i) => ({ ...seriesOpts(s, i), facets: [{ scale: "x", auto: true }, { scale: "y", auto: true }] }))],
    cursor: { drag: { x: true, y: true, uni: 20 } },
    empty: [null, ...opts.series.map(() => [[], []])],
  }));
  view.readoutFn = (v) => {
    const data = v.data;
    const r = v.readout;
    if (!data) return;
    const u = v.plot;
    const hovering = u.cursor.left != null && u.cursor.left >= 0;
    if (hovering) {
      r.where.textContent = `at ${r.xLabel.replace(/ \[.*\]$/, "")} ${valueText(u.posToVal(u.cursor.left, "x"), r.xUnit)}, `
        + `${valueText(u.posToVal(u.cursor.top, "y"), r.series[0]?.unit)};`;
    } else r.where.textContent = "last:";
    r.values.forEach((b, i) => {
      const [xs, ys] = data[i + 1] ?? [[], []];
      const k = lastFinite(ys);
      b.textContent = k < 0 ? "–" : `${valueText(ys[k], r.series[i].unit)} at ${valueText(xs[k], r.xUnit)}`;
    });
  };
  return view;
}

/** Pause/Resume and Reset-zoom buttons in `bar` for `views` (all share the state). */
export function plotControls(bar, views, { pause = true } = {}) {
  const mk = (text, cls) => Object.assign(document.createElement("button"), { type: "button", textContent: text, className: `small secondary ${cls}` });
  const pauseBtn = pause ? mk("Pause", "plot-pause") : null;
  const resetBtn = mk("Reset zoom", "plot-reset");
  const render = () => {
    const paused = views.some((v) => v.paused);
    if (pauseBtn) {
      pauseBtn.textContent = paused ? "Resume" : "Pause";
      pauseBtn.setAttribute("aria-pressed", String(paused));
    }
    resetBtn.disabled = !views.some((v) => v.zoomed);
  };
  pauseBtn?.addEventListener("click", () => {
    const paused = views.some((v) => v.paused);
    for (const v of views) (paused ? v.resume : v.pause)();
  });
  resetBtn.addEventListener("click", () => views.forEach((v) => (v.paused && v.zoomed ? v.resume() : v.resetZoom())));
  for (const v of views) v.onChange = render;
  bar.replaceChildren(...[pauseBtn, resetBtn].filter(Boolean));
  render();
  return { render };
}
