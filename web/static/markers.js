// uPlot plugin: vertical markers (the fracture instant), horizontal lines (thresholds), shaded bands (task phases).

/**
 * Hooks for plots.js (`hooks: markersPlugin(get)`). `get()` returns `{ x: [{value, label, color, dash}], y: [{value, label, color, dash}], bands: [{from, to, label, color}] }`
 * (any key may be missing); values in the plot's own x / y units. Drawn after the series, redrawn on every draw.
 */
export function markersPlugin(get) {
  const draw = (u) => {
    const marks = get() ?? {};
    const { ctx } = u;
    const { left, top, width, height } = u.bbox;
    const dpr = devicePixelRatio || 1;
    ctx.save();
    ctx.beginPath();
    ctx.rect(left, top, width, height);
    ctx.clip();
    ctx.font = `${11 * dpr}px system-ui, sans-serif`;
    ctx.textAlign = "left"; // uPlot leaves the alignment of its last axis labels (right) on the context
    ctx.textBaseline = "alphabetic";
    for (const b of marks.bands ?? []) {
      const x0 = u.valToPos(b.from, "x", true);
      const x1 = u.valToPos(b.to, "x", true);
      if (!Number.isFinite(x0) || !Number.isFinite(x1) || x1 <= x0) continue;
      ctx.fillStyle = b.color;
      ctx.fillRect(x0, top, x1 - x0, height);
      if (b.label && x1 - x0 > Math.max(40 * dpr, ctx.measureText(b.label).width + 6 * dpr)) {
        ctx.fillStyle = "#4b5563";
        ctx.fillText(b.label, x0 + 3 * dpr, top + 12 * dpr);
      }
    }
    const line = (m, vertical) => {
      const pos = u.valToPos(m.value, vertical ? "x" : "y", true);
      if (!Number.isFinite(pos)) return;
      ctx.strokeStyle = m.color ?? "#c53030";
      ctx.fillStyle = m.color ?? "#c53030";
      ctx.lineWidth = (m.width ?? 2) * dpr;
      ctx.setLineDash((m.dash ?? []).map((d) => d * dpr));
      ctx.beginPath();
      if (vertical) {
        ctx.moveTo(pos, top);
        ctx.lineTo(pos, top + height);
      } else {
        ctx.moveTo(left, pos);
        ctx.lineTo(left + width, pos);
      }
      ctx.stroke();
      ctx.setLineDash([]);
      if (m.label) {
        if (vertical) { // right of the line, or left of it where the plot ends (a fracture just now, live)
          const w = ctx.measureText(m.label).width;
          ctx.fillText(m.label, pos + 3 * dpr + w <= left + width ? pos + 3 * dpr : pos - 3 * dpr - w, top + 26 * dpr);
        } else ctx.fillText(m.label, left + 3 * dpr, pos - 3 * dpr);
      }
    };
    for (const m of marks.x ?? []) line(m, true);
    for (const m of marks.y ?? []) line(m, false);
    ctx.restore();
  };
  return { draw: [draw] };
}

/** The fracture marker for a plot whose x is trial time. */
export function fractureMark(t) {
  return t == null ? [] : [{ value: t, label: "fracture", color: "#c53030", width: 2 }];
}
