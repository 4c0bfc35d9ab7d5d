// uPlot charts (vendored at /static/vendor/uplot, global `uPlot`) sized to their container.

const COLORS = ["#d9482b", "#3b7dd8", "#2a9d5b", "#8a8f98", "#b25ec9"];
const PLOT_HEIGHT = 200;

/** Keep `plot` as wide as `el` until it is destroyed. */
function fitWidth(plot, el, height) {
  const resize = () => plot.setSize({ width: Math.max(200, el.clientWidth), height });
  const observer = new ResizeObserver(resize);
  observer.observe(el);
  const destroy = plot.destroy.bind(plot);
  plot.destroy = () => {
    observer.disconnect();
    destroy();
  };
  resize();
}

function seriesOpts(s, i) {
  return { label: s.label, stroke: s.color ?? COLORS[i % COLORS.length], width: s.width ?? 1.5, dash: s.dash, points: { show: s.points ?? false } };
}

const INTEGER_INCRS = [1, 2, 5, 10, 20, 50, 100, 200, 500, 1000];

/** A plot of series against a shared x (seconds, or integers with `integerX`): data = [x, y1, y2, ...]. */
export function linePlot(el, { xLabel, yLabel, series, height = PLOT_HEIGHT, integerX = false, plugins = [], yRange }) {
  const opts = {
    plugins,
    width: el.clientWidth || 400,
    height,
    scales: { x: { time: false }, ...(yRange ? { y: { range: yRange } } : {}) },
    axes: [{ label: xLabel, ...(integerX ? { incrs: INTEGER_INCRS } : {}) }, { label: yLabel }],
    series: [{ label: xLabel }, ...series.map(seriesOpts)],
    legend: { live: false },
  };
  const plot = new uPlot(opts, [[], ...series.map(() => [])], el);
  fitWidth(plot, el, height);
  return plot;
}

/** A padded scale range that is never empty (uPlot mode 2 fails on min == max). */
function padRange(u, min, max) {
  if (min == null || max == null) return [0, 1];
  if (min === max) return [min - 1, max + 1];
  return uPlot.rangeNum(min, max, 0.05, true);
}

/** A plot where each series has its own x (uPlot mode 2): data = [null, [xs, ys], ...]. */
export function xyPlot(el, { xLabel, yLabel, series, height = PLOT_HEIGHT, plugins = [] }) {
  const opts = {
    mode: 2,
    plugins,
    width: el.clientWidth || 400,
    height,
    scales: { x: { time: false, auto: true, range: padRange }, y: { auto: true, range: padRange } },
    axes: [{ label: xLabel }, { label: yLabel }],
    series: [{}, ...series.map((s, i) => ({ ...seriesOpts(s, i), facets: [{ scale: "x", auto: true }, { scale: "y", auto: true }] }))],
    legend: { live: false },
    cursor: { drag: { x: false, y: false } },
  };
  const plot = new uPlot(opts, [null, ...series.map(() => [[], []])], el);
  fitWidth(plot, el, height);
  return plot;
}
