// A line chart in SVG: one marker per frame, each series named at the end of its line (no
// legend to look up), values in a tooltip, frames clickable.

import { s } from "./dom.js";

function niceStep(span, ticks) {
  const raw = span / Math.max(1, ticks);
  const mag = 10 ** Math.floor(Math.log10(raw));
  const n = raw / mag;
  return (n <= 1 ? 1 : n <= 2 ? 2 : n <= 5 ? 5 : 10) * mag;
}

/**
 * series: [{key, name, color, values: [number|null]}], x: frame numbers.
 * opts: {title, yLabel, xLabel, yFormat(v), yMax, onPoint(frame)}
 */
export function lineChart(x, series, opts = {}) {
  const W = 720;
  const H = 260;
  const pad = { l: 64, r: 150, t: 16, b: 42 };
  const pw = W - pad.l - pad.r;
  const ph = H - pad.t - pad.b;
  const fmt = opts.yFormat || ((v) => String(v));
  const all = series.flatMap((se) => se.values.filter((v) => v !== null && Number.isFinite(v)));
  let yMax = opts.yMax ?? Math.max(1, ...all);
  const yStep = niceStep(yMax, 5);
  yMax = opts.yMax ?? Math.ceil(yMax / yStep) * yStep;
  const xMin = x.length ? x[0] : 0;
  const xMax = x.length > 1 ? x[x.length - 1] : xMin + 1;
  const px = (f) => pad.l + (x.length > 1 ? ((f - xMin) / (xMax - xMin)) * pw : pw / 2);
  const py = (v) => pad.t + ph - (Math.max(0, v) / yMax) * ph;

  const svg = s("svg", {
    class: "chart",
    viewBox: `0 0 ${W} ${H}`,
    role: "img",
    "aria-label": opts.title || "chart",
    "data-chart": opts.id || "",
  });
  // Grid and y axis.
  for (let v = 0; v <= yMax + 1e-9; v += yStep) {
    svg.append(
      s("line", { class: "grid", x1: pad.l, x2: pad.l + pw, y1: py(v), y2: py(v) }),
      s("text", { class: "tick", x: pad.l - 8, y: py(v) + 4, "text-anchor": "end" }, fmt(v)),
    );
  }
  // x axis: frame numbers.
  const xStep = Math.max(1, niceStep(xMax - xMin, 8));
  for (let f = Math.ceil(xMin / xStep) * xStep; f <= xMax; f += xStep) {
    svg.append(
      s("line", { class: "axis", x1: px(f), x2: px(f), y1: pad.t + ph, y2: pad.t + ph + 5 }),
      s("text", { class: "tick", x: px(f), y: pad.t + ph + 18, "text-anchor": "middle" }, String(f)),
    );
  }
  svg.append(
    s("line", { class: "axis", x1: pad.l, x2: pad.l + pw, y1: pad.t + ph, y2: pad.t + ph }),
    s("text", { class: "label", x: pad.l + pw / 2, y: H - 6, "text-anchor": "middle" }, opts.xLabel || "frame"),
    s("text", { class: "label", x: 14, y: pad.t + ph / 2, "text-anchor": "middle", transform: `rotate(-90 14 ${pad.t + ph / 2})` }, opts.yLabel || ""),
  );

  const r = x.length > 300 ? 1.5 : x.length > 60 ? 2.5 : 4;
  const ends = [];
  for (const se of series) {
    const g = s("g", { class: "series", "data-series": se.key, style: { color: se.color } });
    let d = "";
    se.values.forEach((v, i) => {
      if (v === null || !Number.isFinite(v)) return;
      d += `${d && se.values[i - 1] !== null ? "L" : "M"}${px(x[i]).toFixed(1)},${py(v).toFixed(1)}`;
    });
    g.append(s("path", { d, fill: "none", stroke: "currentColor", "stroke-width": 2 }));
    se.values.forEach((v, i) => {
      const none = v === null || !Number.isFinite(v);
      const c = s(
        "circle",
        {
          class: ["pt", none && "none"],
          cx: px(x[i]).toFixed(1),
          cy: py(none ? 0 : v).toFixed(1),
          r,
          "data-frame": x[i],
          "data-value": none ? "" : v,
          tabindex: opts.onPoint ? 0 : null,
        },
        s("title", {}, `frame ${x[i]}: ${none ? "no frustum points" : fmt(v)} (${se.name})`),
      );
      if (opts.onPoint) {
        c.addEventListener("click", () => opts.onPoint(x[i]));
        c.addEventListener("keydown", (e) => e.key === "Enter" && opts.onPoint(x[i]));
      }
      g.append(c);
    });
    // The name at the end of the line.
    let last = se.values.length - 1;
    while (last >= 0 && (se.values[last] === null || !Number.isFinite(se.values[last]))) last--;
    if (last >= 0) ends.push({ g, se, y: py(se.values[last]) });
    svg.append(g);
  }
  // Keep end labels apart.
  ends.sort((a, b) => a.y - b.y);
  for (let i = 1; i < ends.length; i++) ends[i].y = Math.max(ends[i].y, ends[i - 1].y + 15);
  for (const e of ends) {
    e.g.append(s("text", { class: "series-name", x: pad.l + pw + 10, y: e.y + 4, fill: "currentColor" }, e.se.name));
  }
  return svg;
}

/** Horizontal bars: [{name, value, color, text}] */
export function barList(items, { format = (v) => String(v), id = "" } = {}) {
  const max = Math.max(1e-12, ...items.map((i) => i.value));
  const W = 520;
  const row = 24;
  const lw = 150;
  const svg = s("svg", { class: "bars", viewBox: `0 0 ${W} ${row * items.length + 4}`, "data-chart": id, role: "img" });
  items.forEach((it, i) => {
    const w = ((W - lw - 120) * it.value) / max;
    svg.append(
      s("text", { class: "bar-name", x: lw - 8, y: i * row + 16, "text-anchor": "end" }, it.name),
      s("rect", { x: lw, y: i * row + 4, width: Math.max(1, w), height: row - 8, rx: 3, fill: it.color || "currentColor" }),
      s("text", { class: "bar-value", x: lw + w + 6, y: i * row + 16 }, it.text ?? format(it.value)),
    );
  });
  return svg;
}
