// The frame viewer: each camera's image with the frame's 2D boxes and the sweep's points
// projected onto it, coloured by label (unlabelled points faint), and the sweep from above
// with the 3D boxes and their heading. ← → step through frames, Home / End jump.

import { api, loadImage } from "./api.js";
import { classColor, trackColor, UNLABELLED, UNLABELLED_BEV } from "./colors.js";
import { clear, fmtInt, fmtNum, h, s, shortId } from "./dom.js";
import { reviewPanel } from "./review.js";

const BEV_SIZE = 760; // CSS pixels of the bird's-eye view
const RANGES = [0, 20, 40, 80, 120]; // half the side in m around the sensor, 0 = fit the boxes

// Boxes coloured by their class or by their track (the same object the same colour in every
// frame); points keep their class colour.
let colourBy = "class";

function boxColor(b) {
  return colourBy === "track" && b.track > 0 ? trackColor(b.track) : classColor(b.label);
}

function colorOf(labels, k) {
  return k === 0 ? null : classColor(labels[k - 1]);
}

/**
 * Places the 2D boxes' labels so that none overprints another: objects' labels first, larger
 * boxes before smaller, each at the first free spot of above the box, inside its top, below
 * it; a label with no free spot is hidden (its box keeps the tooltip). Text extents are
 * estimated from the font size, as the SVG is not laid out yet.
 */
function declutter(svg, W, H) {
  const items = [];
  for (const g of svg.querySelectorAll("g")) {
    const rect = g.querySelector("rect");
    const text = g.querySelector("text");
    if (!rect || !text) continue;
    const x1 = Number(rect.getAttribute("x"));
    const y1 = Number(rect.getAttribute("y"));
    const x2 = x1 + Number(rect.getAttribute("width"));
    const y2 = y1 + Number(rect.getAttribute("height"));
    const object = g.classList.contains("box2d");
    const size = object ? 13 : 12;
    items.push({ text, x1, y1, x2, y2, object, size, w: 0.62 * size * text.textContent.length, area: (x2 - x1) * (y2 - y1) });
  }
  items.sort((a, b) => b.object - a.object || b.area - a.area);
  const placed = [];
  const free = (r) => placed.every((q) => r[2] <= q[0] || q[2] <= r[0] || r[3] <= q[1] || q[3] <= r[1]);
  for (const it of items) {
    // Baselines: above the box, inside its top, below it (the others' own spot first).
    const ys = it.object ? [it.y1 - 4, it.y1 + it.size + 2, it.y2 + it.size + 2] : [it.y2 + it.size + 2, it.y1 - 4, it.y1 + it.size + 2];
    const x = Math.max(0, Math.min(W - it.w, it.x1 + 2));
    let spot = null;
    for (const y of ys) {
      const yb = Math.max(it.size, Math.min(H - 2, y));
      const r = [x, yb - it.size, x + it.w, yb + 3];
      if (free(r)) {
        spot = { x, y: yb, r };
        break;
      }
    }
    if (spot) {
      it.text.setAttribute("x", spot.x);
      it.text.setAttribute("y", spot.y);
      placed.push(spot.r);
    } else {
      it.text.setAttribute("visibility", "hidden");
      it.text.dataset.hidden = "1";
    }
  }
}

/** Points on a canvas: unlabelled first and faint, labelled on top. */
function drawPoints(ctx, n, xy, label, labels, size, faint) {
  ctx.fillStyle = faint;
  for (let i = 0; i < n; i++) {
    if (label[i] === 0) {
      const [x, y] = xy(i);
      ctx.fillRect(x - size / 2, y - size / 2, size, size);
    }
  }
  const byLabel = new Map();
  for (let i = 0; i < n; i++) {
    const l = label[i];
    if (l !== 0) {
      if (!byLabel.has(l)) byLabel.set(l, []);
      byLabel.get(l).push(i);
    }
  }
  const big = size * 1.6;
  for (const [l, idx] of byLabel) {
    ctx.fillStyle = colorOf(labels, l);
    for (const i of idx) {
      const [x, y] = xy(i);
      ctx.fillRect(x - big / 2, y - big / 2, big, big);
    }
  }
}

/** A 2D box (x1, y1, x2, y2 in image pixels) as an SVG rect, its corners kept as data. */
function rect2d(b, attrs) {
  return s("rect", {
    x: b.x1,
    y: b.y1,
    width: Math.max(0, b.x2 - b.x1),
    height: Math.max(0, b.y2 - b.y1),
    fill: "none",
    stroke: "currentColor",
    "vector-effect": "non-scaling-stroke",
    "data-x1": b.x1,
    "data-y1": b.y1,
    "data-x2": b.x2,
    "data-y2": b.y2,
    ...attrs,
  });
}

function cameraPanel(view, cam, boxes, loads) {
  const W = cam.width;
  const H = cam.height;
  const wrap = h("div", { class: "cam-view", "data-camera": cam.name, "data-camera-index": cam.index });
  wrap.style.aspectRatio = `${W} / ${H}`;
  if (cam.image) {
    const img = h("img", { class: "cam-image", alt: `${cam.name}, frame ${view.frame}`, width: W, height: H, "data-natural-width": W, "data-natural-height": H });
    loads.push(
      new Promise((resolve) => {
        img.addEventListener("load", () => resolve(), { once: true });
        img.addEventListener("error", () => {
          wrap.append(h("p", { class: "no-image" }, "the image could not be loaded"));
          resolve();
        }, { once: true });
      }),
    );
    loadImage(img, cam.image);
    wrap.append(img);
  } else {
    wrap.append(h("div", { class: "cam-image no-image" }, "no image within the sync tolerance"));
  }
  const canvas = h("canvas", { class: "cam-points", width: W, height: H });
  const ctx = canvas.getContext("2d");
  const p = cam.points;
  drawPoints(ctx, p.count, (i) => [p.u[i], p.v[i]], p.label, view.labels, Math.max(2, W / 620), UNLABELLED);
  const svg = s("svg", { class: "cam-boxes", viewBox: `0 0 ${W} ${H}`, preserveAspectRatio: "none", "data-camera": cam.name });
  const mine = boxes.filter((b) => b.camera === cam.name);
  for (const b of mine) {
    const color = boxColor(b);
    const g = s("g", { class: "box2d", "data-instance": b.instance, "data-label": b.label, style: { color } });
    g.append(
      rect2d(b, { class: "box2d-rect" }),
      s("text", { class: "box2d-label", x: b.x1 + 2, y: Math.max(12, b.y1 - 4), fill: "currentColor" }, `${b.label} #${b.instance} ${fmtNum(b.score, 2)}`),
      s("title", {}, `${b.label} #${b.instance}: score ${fmtNum(b.score, 2)}, ${fmtInt(b.num_points)} points`),
    );
    svg.append(g);
  }
  // The 2D boxes that made no object of their own: rejected ones dashed, with the reason;
  // second detections dotted, pointing at the instance they joined.
  const others = (view.candidates || []).filter((c) => c.camera === cam.name && c.fate !== "object");
  for (const c of others) {
    const rejected = c.fate === "rejected";
    const text = rejected ? `${c.label} ${fmtNum(c.score, 2)} ✕ ${c.reason.replaceAll("_", " ")}` : `${c.label} → #${c.instance}`;
    const g = s("g", { class: rejected ? "box2d-rejected" : "box2d-second", "data-fate": c.fate, "data-reason": c.reason || "", "data-label": c.label, style: rejected ? {} : { color: classColor(c.label) } });
    g.append(
      rect2d(c, { "stroke-dasharray": rejected ? "6 4" : "2 3" }),
      s("text", { x: c.x1 + 2, y: Math.min(H - 4, c.y2 + 14), fill: "currentColor" }, text),
      s("title", {}, `${c.label}, score ${fmtNum(c.score, 2)}: ${rejected ? `rejected (${c.reason}), ${fmtInt(c.num_in_box)} points in the box` : `second detection of #${c.instance}, added ${fmtInt(c.num_points)} points`}`),
    );
    svg.append(g);
  }
  declutter(svg, W, H);
  const nRejected = others.filter((c) => c.fate === "rejected").length;
  wrap.append(canvas, svg);
  const skew = cam.image_stamp_ns === null ? null : (cam.image_stamp_ns - view.stamp_ns) / 1e6;
  return h(
    "section",
    { class: "camera" },
    h(
      "h3",
      {},
      h("span", { class: "cam-name" }, cam.name),
      " ",
      h("span", { class: "muted topic" }, cam.topic),
      h("span", { class: "muted" }, ` · ${W}×${H} · ${fmtInt(p.count)} points in view · ${mine.length} boxes${nRejected ? ` · ${nRejected} rejected` : ""}${skew === null ? "" : ` · image ${skew >= 0 ? "+" : ""}${fmtNum(skew, 1)} ms`}`),
    ),
    wrap,
  );
}

/** Corners of a 3D box in the ground plane, counter-clockwise, front edge first. */
function footprint(b) {
  const c = Math.cos(b.yaw);
  const sn = Math.sin(b.yaw);
  const l = b.length / 2;
  const w = b.width / 2;
  return [
    [l, -w],
    [l, w],
    [-l, w],
    [-l, -w],
  ].map(([dx, dy]) => [b.x + c * dx - sn * dy, b.y + sn * dx + c * dy]);
}

/** The square shown from above: centre (m) and half its side. `half` 0 = fit the sensor and every box. */
function bevWindow(view, half) {
  if (half) return { cx: 0, cy: 0, half };
  let [x0, x1, y0, y1] = [-15, 15, -15, 15];
  for (const b of view.boxes) {
    for (const [x, y] of footprint(b)) {
      x0 = Math.min(x0, x);
      x1 = Math.max(x1, x);
      y0 = Math.min(y0, y);
      y1 = Math.max(y1, y);
    }
  }
  const fit = Math.min(150, Math.ceil((Math.max(x1 - x0, y1 - y0) / 2 + 5) / 5) * 5);
  return { cx: (x0 + x1) / 2, cy: (y0 + y1) / 2, half: fit };
}

function bevPanel(view, rangeChoice, selected, onPlace) {
  const { cx, cy, half: R } = bevWindow(view, rangeChoice);
  const S = BEV_SIZE;
  const dpr = Math.min(2, window.devicePixelRatio || 1);
  const k = S / (2 * R); // px per m
  // LiDAR frame → view: x forward is up, y left is left.
  const toPx = (x, y) => [S / 2 - (y - cy) * k, S / 2 - (x - cx) * k];
  const [ex, ey] = toPx(0, 0);
  const canvas = h("canvas", { class: "bev-points", width: S * dpr, height: S * dpr });
  canvas.style.width = `${S}px`;
  canvas.style.height = `${S}px`;
  const ctx = canvas.getContext("2d");
  ctx.scale(dpr, dpr);
  ctx.fillStyle = "#0b0f17";
  ctx.fillRect(0, 0, S, S);
  // Range rings every 10 m (20 m when far).
  ctx.strokeStyle = "rgba(255,255,255,0.09)";
  ctx.lineWidth = 1;
  const ring = R > 60 ? 20 : 10;
  for (let r = ring; r <= R * 2 + Math.hypot(cx, cy); r += ring) {
    ctx.beginPath();
    ctx.arc(ex, ey, r * k, 0, 2 * Math.PI);
    ctx.stroke();
  }
  const b = view.bev;
  drawPoints(ctx, b.count, (i) => toPx(b.x[i], b.y[i]), b.label, view.labels, R > 60 ? 1 : 1.5, UNLABELLED_BEV);

  const svg = s("svg", { class: "bev-boxes", viewBox: `0 0 ${S} ${S}`, width: S, height: S, "data-half": R, "data-cx": cx, "data-cy": cy, "data-size": S });
  // Ego: the sensor, facing forward (up).
  svg.append(s("path", { class: "ego", d: `M${ex},${ey - 9} L${ex - 6},${ey + 6} L${ex + 6},${ey + 6} Z` }));
  for (const bx of view.boxes) {
    const color = boxColor(bx);
    const pts = footprint(bx).map(([x, y]) => toPx(x, y));
    const [cx, cy] = toPx(bx.x, bx.y);
    const front = toPx(bx.x + Math.cos(bx.yaw) * bx.length * 0.5, bx.y + Math.sin(bx.yaw) * bx.length * 0.5);
    const tip = toPx(bx.x + Math.cos(bx.yaw) * (bx.length * 0.5 + 1.2), bx.y + Math.sin(bx.yaw) * (bx.length * 0.5 + 1.2));
    svg.append(
      s(
        "g",
        { class: bx === view.boxes[selected] ? "box3d selected" : "box3d", "data-review": bx.review || "", "data-instance": bx.instance, "data-track": bx.track, "data-label": bx.label, "data-x": bx.x, "data-y": bx.y, "data-yaw": bx.yaw, style: { color } },
        s("polygon", { class: "box3d-footprint", points: pts.map((p) => p.map((v) => v.toFixed(2)).join(",")).join(" "), fill: "none", stroke: "currentColor" }),
        s("line", { class: "heading", x1: cx.toFixed(2), y1: cy.toFixed(2), x2: tip[0].toFixed(2), y2: tip[1].toFixed(2), stroke: "currentColor" }),
        s("circle", { class: "front", cx: front[0].toFixed(2), cy: front[1].toFixed(2), r: 2.5, fill: "currentColor" }),
        s("title", {}, `${bx.label} #${bx.instance} (track ${bx.track}): ${fmtNum(bx.length, 1)} × ${fmtNum(bx.width, 1)} × ${fmtNum(bx.height, 1)} m at (${fmtNum(bx.x, 1)}, ${fmtNum(bx.y, 1)}), heading ${fmtNum((bx.yaw * 180) / Math.PI, 0)}°, ${fmtInt(bx.num_points)} points`),
      ),
    );
  }
  // A click from above places a box being added (review), in metres of the LiDAR frame.
  svg.addEventListener("click", (e) => {
    const r = svg.getBoundingClientRect();
    const [px, py] = [((e.clientX - r.left) * S) / r.width, ((e.clientY - r.top) * S) / r.height];
    onPlace(cx + (S / 2 - py) / k, cy + (S / 2 - px) / k);
  });
  const wrap = h("div", { class: "bev-view" }, canvas, svg);
  wrap.style.width = `${S}px`;
  wrap.style.height = `${S}px`;
  return h("div", {}, wrap, h("p", { class: "muted scale" }, `${2 * R} m across · rings every ${ring} m around the sensor · the LiDAR's own axes: x up, y left (forward only where the LiDAR's x is) · a dot marks each box's front`));
}

/** The frame's objects as a table beside the view from above; a track's button shows it. */
/**
 * What another reviewer changed between two views of a frame: instance → what differs
 * (class, place, size, heading, review), and the boxes that went.
 */
function theirChanges(before, after) {
  const key = (b) => b.instance;
  const old = new Map(before.boxes.map((b) => [key(b), b]));
  const out = new Map();
  for (const b of after.boxes) {
    const o = old.get(key(b));
    if (!o) {
      out.set(b.instance, ["new"]);
      continue;
    }
    const what = [];
    if (o.label !== b.label) what.push("class");
    if (["x", "y", "z"].some((k) => Math.abs(o[k] - b[k]) > 1e-4)) what.push("place");
    if (["length", "width", "height"].some((k) => Math.abs(o[k] - b[k]) > 1e-4)) what.push("size");
    if (Math.abs(o.yaw - b.yaw) > 1e-4) what.push("heading");
    if ((o.review || "") !== (b.review || "") && !what.length) what.push(b.review || "review");
    if (what.length) out.set(b.instance, what);
  }
  const gone = before.boxes.filter((o) => !after.boxes.some((b) => key(b) === key(o))).map((o) => o.instance);
  return { changed: out, gone };
}

function objectTable(view, onTrack, selected, onSelect, theirs) {
  if (!view.boxes.length) return h("p", { class: "muted" }, "No objects in this frame.");
  return h(
    "table",
    { class: "objects" },
    h("thead", {}, h("tr", {}, ["#", "track", "class", "score", "quality", "x, y, z (m)", "l × w × h (m)", "heading", "points", "camera", "review"].map((c) => h("th", {}, c)))),
    h(
      "tbody",
      {},
      view.boxes.map((b, i) =>
        h(
          "tr",
          {
            "data-instance": b.instance,
            "data-track": b.track,
            "data-review": b.review || "",
            "data-source": b.source,
            "data-theirs": theirs && theirs.changed.has(b.instance) ? theirs.changed.get(b.instance).join(",") : null,
            class: [i === selected ? "selected" : null, theirs && theirs.changed.has(b.instance) ? "theirs" : null],
            title: theirs && theirs.changed.has(b.instance) ? `changed by another reviewer: ${theirs.changed.get(b.instance).join(", ")}` : "select for review",
            onclick: () => onSelect(i),
          },
          h("td", { class: "num" }, String(b.instance)),
          h("td", { class: "num" }, b.track > 0 ? h("button", { class: "link track-link", "data-track": b.track, title: "this track across frames", onclick: () => onTrack(b.track) }, String(b.track)) : "–"),
          h("td", {}, h("i", { class: "swatch", style: { background: boxColor(b) } }), b.label),
          h("td", { class: "num" }, fmtNum(b.score, 2)),
          h("td", { class: b.quality != null && b.quality < 0.5 ? "num quality low" : "num quality", title: b.flags ? b.flags.split(",").join(", ") : "nothing found wrong" }, b.quality == null ? "–" : fmtNum(b.quality, 2)),
          h("td", { class: "num" }, `${fmtNum(b.x)}, ${fmtNum(b.y)}, ${fmtNum(b.z)}`),
          h("td", { class: "num" }, `${fmtNum(b.length)} × ${fmtNum(b.width)} × ${fmtNum(b.height)}`),
          h("td", { class: "num" }, `${fmtNum((b.yaw * 180) / Math.PI, 0)}°`),
          h("td", { class: "num" }, fmtInt(b.num_points)),
          // No camera: a person drew it, or its track filled a sweep the detector missed.
          h("td", { title: b.source === "track" ? "between its track's detections, in a sweep where the detector missed it" : null }, b.camera ?? (b.source === "track" ? "— track" : "— drawn")),
          h("td", { class: "review-state" }, b.review || ""),
        ),
      ),
    ),
  );
}

function legend(view) {
  const names = new Set(view.labels);
  for (const b of view.boxes) names.add(b.label);
  return h(
    "div",
    { class: "legend" },
    [...names].sort().map((n) => h("span", { class: "chip" }, h("i", { style: { background: classColor(n) } }), n)),
    h("span", { class: "chip" }, h("i", { class: "faint" }), "unlabelled"),
  );
}

export function framePage(jobId, startFrame) {
  const main = document.getElementById("app");
  const enc = encodeURIComponent(jobId);
  let frame = startFrame;
  let frames = null;
  let range = 0;
  let seq = 0;
  const cache = new Map();
  // Review: the selected box (index into the view's boxes), the last save's outcome, and the
  // panel of the frame shown.
  let selected = 0;
  let reviewMessage = null;
  let reviewMessageIsError = false;
  // After a save refused as stale: the view the reviewer saw, to show what the other changed.
  let seenBefore = null;
  let review = null;
  let lastView = null;

  const title = h("span", { class: "frame-title", id: "frame-title" });
  const counts = h("span", { class: "muted", id: "frame-counts" });
  const timing = h("span", { class: "muted", id: "frame-timing" });
  const input = h("input", { type: "number", id: "frame-input", min: 0, value: frame, "aria-label": "frame" });
  const prev = h("button", { id: "prev", title: "previous frame (←)" }, "←");
  const next = h("button", { id: "next", title: "next frame (→)" }, "→");
  const rangeSel = h(
    "select",
    { id: "bev-range", "aria-label": "bird's-eye range" },
    RANGES.map((r) => h("option", { value: r }, r === 0 ? "fit the boxes" : `±${r} m around the sensor`)),
  );
  const colourSel = h(
    "select",
    { id: "colour-by", "aria-label": "colour boxes by" },
    h("option", { value: "class" }, "class"),
    h("option", { value: "track" }, "track"),
  );
  colourSel.value = colourBy;
  const body = h("div", { class: "frame-body", id: "viewer" });
  // One track across the frames, from the job store.
  const trackPanel = h("section", { class: "track-panel", id: "track-panel" });
  async function showTrack(t) {
    trackPanel.dataset.state = "loading";
    let tr;
    try {
      tr = await api(`/api/v1/jobs/${enc}/tracks/${t}`);
    } catch (e) {
      clear(trackPanel).append(h("p", { class: "error" }, e.message));
      trackPanel.dataset.state = "error";
      return;
    }
    const speed = (b) => (b.vx === null || b.vx === undefined ? "–" : fmtNum(Math.hypot(b.vx, b.vy), 1));
    clear(trackPanel).append(
      h("h3", {}, h("i", { class: "swatch", style: { background: trackColor(t) } }), `Track ${t}`, h("span", { class: "muted" }, ` · ${tr.boxes.length} frames · ${tr.boxes[0].label}`)),
      h(
        "table",
        { class: "objects track-boxes" },
        h("thead", {}, h("tr", {}, ["frame", "#", "x, y, z (m)", "l × w × h (m)", "heading", "speed (m/s)", "points"].map((c) => h("th", {}, c)))),
        h(
          "tbody",
          {},
          tr.boxes.map((b) =>
            h(
              "tr",
              { "data-frame": b.frame, "data-length": b.length, "data-width": b.width, "data-height": b.height },
              h("td", { class: "num" }, h("a", { href: `#/jobs/${enc}/frames/${b.frame}`, onclick: (e) => { e.preventDefault(); show(b.frame); } }, String(b.frame))),
              h("td", { class: "num" }, String(b.instance)),
              h("td", { class: "num" }, `${fmtNum(b.x)}, ${fmtNum(b.y)}, ${fmtNum(b.z)}`),
              h("td", { class: "num" }, `${fmtNum(b.length)} × ${fmtNum(b.width)} × ${fmtNum(b.height)}`),
              h("td", { class: "num" }, `${fmtNum((b.yaw * 180) / Math.PI, 0)}°`),
              h("td", { class: "num" }, speed(b)),
              h("td", { class: "num" }, fmtInt(b.num_points)),
            ),
          ),
        ),
      ),
    );
    trackPanel.dataset.state = "ready";
    trackPanel.dataset.track = String(t);
  }
  main.append(
    h("p", { class: "crumbs" }, h("a", { href: "#/jobs" }, "Jobs"), " / ", h("a", { href: `#/jobs/${enc}` }, shortId(jobId)), " / frames"),
    h("div", { class: "frame-bar" }, prev, title, input, next, counts, h("label", { class: "muted" }, "range ", rangeSel), h("label", { class: "muted" }, "colour ", colourSel), timing, h("span", { class: "muted hint" }, "← → step · Home End")),
    body,
    trackPanel,
  );

  function fetchView(f) {
    if (!cache.has(f)) {
      const p = api(`/api/v1/jobs/${enc}/frames/${f}/view`);
      p.catch(() => cache.delete(f));
      cache.set(f, p);
      // Keep the cache small: the shown frame and its neighbours.
      for (const key of cache.keys()) if (Math.abs(key - f) > 2) cache.delete(key);
    }
    return cache.get(f);
  }

  async function show(f) {
    const mine = ++seq;
    const t0 = performance.now();
    body.dataset.state = "loading";
    let view;
    try {
      view = await fetchView(f);
    } catch (e) {
      if (mine !== seq) return;
      clear(body).append(h("p", { class: "error" }, e.message));
      body.dataset.state = "error";
      return;
    }
    if (mine !== seq) return;
    const tData = performance.now();
    frame = f;
    frames = view.frames;
    input.value = String(f);
    input.max = String(frames - 1);
    title.textContent = `Frame ${f} of ${frames} (0–${frames - 1})`;
    counts.textContent = ` · ${fmtInt(view.num_points)} points · ${fmtInt(view.num_labelled)} labelled · ${view.boxes.length} objects · t = ${(view.stamp_ns / 1e9).toFixed(3)} s`;
    prev.disabled = f <= 0;
    next.disabled = f >= frames - 1;
    history.replaceState(null, "", `#/jobs/${enc}/frames/${f}`);

    const loads = [];
    const cams = h("div", { class: "cameras" });
    if (view.cameras_unavailable) cams.append(h("p", { class: "muted" }, `No camera views: ${view.cameras_unavailable}`));
    for (const cam of view.cameras) cams.append(cameraPanel(view, cam, view.boxes, loads));
    if (lastView && lastView.frame !== f) selected = 0;
    const theirs = seenBefore && seenBefore.frame === f ? theirChanges(seenBefore, view) : null;
    seenBefore = null;
    if (theirs && reviewMessage) {
      const parts = [...theirs.changed].map(([i, what]) => `#${i} ${what.join(", ")}`).concat(theirs.gone.map((i) => `#${i} deleted`));
      reviewMessage += parts.length ? ` Their changes in this frame: ${parts.join("; ")}.` : " Nothing of this frame changed.";
    }
    lastView = view;
    selected = Math.min(selected, Math.max(0, view.boxes.length - 1));
    review = reviewPanel(view, {
      jobId,
      selected,
      message: reviewMessage,
      messageIsError: reviewMessageIsError,
      setSelected: (i) => {
        selected = i;
        show(frame);
      },
      reload: (message, isError = false) => {
        reviewMessage = message;
        reviewMessageIsError = isError;
        if (isError) seenBefore = view;
        cache.clear();
        show(frame);
      },
    });
    reviewMessage = null;
    const bev = h(
      "section",
      { class: "bev" },
      h("h3", {}, "From above ", h("span", { class: "muted" }, `${fmtInt(view.bev.count)} of ${fmtInt(view.bev.total)} points (unlabelled thinned to one per ${view.bev.cell_m} m)`)),
      h(
        "div",
        { class: "bev-row" },
        bevPanel(view, range, selected, (x, y) => review && review.placeAt(x, y)),
        h(
          "div",
          { class: "bev-side" },
          h("h3", {}, "Objects"),
          objectTable(
            view,
            showTrack,
            selected,
            (i) => {
              selected = i;
              show(frame);
            },
            theirs,
          ),
          review.panel,
        ),
      ),
    );
    clear(body).append(legend(view), cams, bev);
    await Promise.all(loads);
    if (mine !== seq) return;
    const ms = performance.now() - t0;
    body.dataset.state = "ready";
    body.dataset.renders = String(Number(body.dataset.renders || 0) + 1);
    body.dataset.frame = String(f);
    body.dataset.renderMs = ms.toFixed(1);
    body.dataset.dataMs = (tData - t0).toFixed(1);
    timing.textContent = ` · drawn in ${Math.round(ms)} ms`;
    // The next frame is fetched ahead, so stepping forward waits for nothing.
    if (f + 1 < frames) fetchView(f + 1);
  }

  const step = (d) => {
    const target = Math.min(Math.max(0, frame + d), (frames ?? frame + 2) - 1);
    if (target !== frame || body.dataset.state !== "ready") show(target);
  };
  prev.addEventListener("click", () => step(-1));
  next.addEventListener("click", () => step(1));
  input.addEventListener("change", () => {
    const f = Number(input.value);
    if (Number.isInteger(f) && f >= 0 && (frames === null || f < frames)) show(f);
  });
  rangeSel.addEventListener("change", () => {
    range = Number(rangeSel.value);
    show(frame);
  });
  colourSel.addEventListener("change", () => {
    colourBy = colourSel.value;
    show(frame);
  });
  const onKey = (e) => {
    if (e.target instanceof HTMLInputElement || e.target instanceof HTMLTextAreaElement || e.target instanceof HTMLSelectElement) return;
    if (e.altKey || e.ctrlKey || e.metaKey) return;
    if (e.key === "ArrowRight") step(1);
    else if (e.key === "ArrowLeft") step(-1);
    else if (e.key === "Home") show(0);
    else if (e.key === "End" && frames) show(frames - 1);
    else if (!(review && body.dataset.state === "ready" && review.onKey(e))) return;
    e.preventDefault();
  };
  window.addEventListener("keydown", onKey);
  show(frame);
  return () => {
    seq++;
    window.removeEventListener("keydown", onKey);
  };
}
