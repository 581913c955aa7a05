// A job: its state (live), and once it has succeeded the summary, objects per class, time
// per stage, the paper's two plots per frame (Figures 13 and 14) and the frame list.

import { api, FINAL, subscribe } from "./api.js";
import { barList, lineChart } from "./chart.js";
import { classColor } from "./colors.js";
import { append, clear, flash, fmtInt, fmtNum, fmtPct, fmtSeconds, fmtTime, h, shortId } from "./dom.js";
import { eta, jobActions, progressBar, stateBadge } from "./jobs.js";

const STAGES = [
  ["read_s", "read"],
  ["decode_s", "decode"],
  ["infer_s", "detector run"],
  ["detect_s", "detector pre/post"],
  ["project_s", "project"],
  ["denoise_s", "denoise"],
  ["boxes_s", "boxes"],
  ["track_s", "track"],
  ["write_s", "write"],
];

function stat(label, value, note, role) {
  return h("div", { class: "stat", "data-role": role || null }, h("div", { class: "stat-value" }, value), h("div", { class: "stat-label" }, label), note ? h("div", { class: "stat-note muted" }, note) : null);
}

export function jobPage(id) {
  const main = document.getElementById("app");
  const enc = encodeURIComponent(id);
  const head = h("div", { class: "job-head" });
  const live = h("div", { class: "job-live" });
  const results = h("div", { class: "job-results" });
  main.append(h("p", { class: "crumbs" }, h("a", { href: "#/jobs" }, "Jobs"), " / ", id), head, live, results);
  let shownState = null;
  let bar = null;

  function renderHead(job, bag) {
    clear(head).append(
      h("h1", {}, "Job ", h("span", { class: "mono", title: job.id }, shortId(job.id)), " ", stateBadge(job.state)),
      h(
        "dl",
        { class: "facts" },
        h("dt", {}, "bag"),
        h("dd", {}, bag ? bag.name : job.bag, bag ? h("span", { class: "muted" }, ` (${bag.id})`) : null),
        h("dt", {}, "created"),
        h("dd", {}, fmtTime(job.created_at)),
        h("dt", {}, "started"),
        h("dd", {}, fmtTime(job.started_at)),
        h("dt", {}, "finished"),
        h("dd", {}, fmtTime(job.finished_at)),
        h("dt", {}, "attempts"),
        h("dd", {}, `${job.attempts} of ${job.max_attempts}`),
        job.parts > 1 ? h("dt", {}, "parts") : null,
        job.parts > 1 ? h("dd", { "data-role": "parts" }, `${job.parts}, labelled at once and assembled`) : null,
        h("dt", {}, "config"),
        h("dd", {}, h("code", { class: "config" }, JSON.stringify(job.config))),
      ),
      h("div", { class: "actions" }, jobActions(job, (j, what) => (what === "delete" ? (location.hash = "#/jobs") : update(j)))),
    );
  }

  // A split job's parts: which frames, who, how far, what each read from the bucket.
  const partsBox = h("div", { class: "job-parts" });
  let partsAt = 0;
  async function renderParts(job, force) {
    if (!(job.parts > 1)) return clear(partsBox);
    if (!force && performance.now() - partsAt < 1000) return;
    partsAt = performance.now();
    let p;
    try {
      p = await api(`/api/v1/jobs/${enc}/parts`);
    } catch {
      return;
    }
    const rows = p.items.map((it) =>
      h(
        "tr",
        { "data-part": String(it.part) },
        h("td", {}, String(it.part + 1)),
        h("td", { "data-role": "frames" }, it.frames_total == null ? `from ${it.first_frame}` : `${it.first_frame}–${it.first_frame + it.frames_total - 1}`),
        h("td", { "data-role": "state" }, it.state),
        h("td", {}, `${fmtInt(it.frames_done)}${it.frames_total == null ? "" : ` / ${fmtInt(it.frames_total)}`}`),
        h("td", { class: "mono" }, it.worker || "—"),
        h("td", {}, String(it.attempts)),
        h("td", {}, it.fetched_bytes == null ? "—" : `${fmtNum(it.fetched_bytes / 1e6)} MB`),
      ),
    );
    clear(partsBox).append(
      h("h2", {}, "Parts"),
      rows.length
        ? h(
            "table",
            { id: "parts", class: "table" },
            h("thead", {}, h("tr", {}, ...["part", "frames", "state", "done", "worker", "attempts", "fetched"].map((c) => h("th", {}, c)))),
            h("tbody", {}, ...rows),
          )
        : h("p", { class: "muted" }, "Not cut yet."),
    );
    partsBox.dataset.loaded = "true";
  }
  live.after(partsBox);

  function renderLive(job) {
    clear(live);
    if (job.state === "queued" || job.state === "running") {
      bar = progressBar(job);
      live.append(
        h("div", { class: "live-row" }, bar, h("span", { "data-role": "fps" }, `${fmtNum(job.frames_per_second)} frames/s`), h("span", { "data-role": "eta" }, `ETA ${fmtSeconds(eta(job))}`)),
      );
    }
    if (job.error) live.append(h("h2", {}, "Error"), h("pre", { class: "error", "data-role": "error" }, job.error));
    if (job.degraded) live.append(h("p", { class: "degraded", "data-role": "degraded" }, `Degraded: ${job.degraded}`));
  }

  let bag = null;
  function update(job) {
    if (job.id !== id) return;
    if (job.state !== shownState) {
      renderHead(job, bag);
      renderLive(job);
      if (job.state === "succeeded") renderResults(job);
      else clear(results);
      renderParts(job, true);
      shownState = job.state;
    } else if (bar) {
      renderParts(job, false);
      bar.update(job);
      const fps = live.querySelector('[data-role="fps"]');
      const e = live.querySelector('[data-role="eta"]');
      if (fps) fps.textContent = `${fmtNum(job.frames_per_second)} frames/s`;
      if (e) e.textContent = `ETA ${fmtSeconds(eta(job))}`;
    }
  }

  async function renderResults(job) {
    clear(results).append(h("p", { class: "muted" }, "Loading results…"));
    let frames;
    try {
      frames = (await api(`/api/v1/jobs/${enc}/frames`)).frames;
    } catch (e) {
      clear(results).append(h("p", { class: "error" }, `Results: ${e.message}`));
      return;
    }
    const r = job.results || {};
    const st = job.stage_seconds || {};
    const nf = r.frames || frames.length || 1;
    clear(results);

    results.append(
      h("h2", {}, "Summary"),
      h(
        "div",
        { class: "stats", id: "summary" },
        stat("frames", fmtInt(r.frames), r.frames_without_images ? `${fmtInt(r.frames_without_images)} without an image in tolerance` : null, "frames"),
        stat("points", fmtInt(r.points), null, "points"),
        stat("in box frustums", fmtInt(r.points_in_frustums), fmtPct(r.points_in_frustums, r.points), "frustum"),
        stat("labelled", fmtInt(r.points_labelled), `${fmtPct(r.points_labelled, r.points_in_frustums)} of frustum points`, "labelled"),
        stat("removed by denoising", fmtInt(r.points_removed), `${fmtPct(r.points_removed, r.points_in_frustums)} of frustum points`, "removed"),
        stat("objects", fmtInt(r.objects), null, "objects"),
        stat("frames/s", fmtNum(job.frames_per_second), "wall time, start-up and writing included", "fps"),
      ),
    );

    const perClass = Object.entries(r.objects_per_class || {}).sort((a, b) => b[1] - a[1]);
    const stageItems = STAGES.filter(([k]) => st[k] !== undefined).map(([k, name]) => ({
      name,
      value: (1000 * st[k]) / nf,
      color: "var(--accent)",
      text: `${fmtNum((1000 * st[k]) / nf, 2)} ms/frame`,
    }));
    results.append(
      h(
        "div",
        { class: "two" },
        h(
          "section",
          {},
          h("h2", {}, "Objects per class"),
          perClass.length
            ? barList(perClass.map(([name, n]) => ({ name, value: n, color: classColor(name), text: fmtInt(n) })), { id: "classes" })
            : h("p", { class: "muted" }, "No objects."),
        ),
        h(
          "section",
          {},
          h("h2", {}, "Time per stage"),
          barList(stageItems, { id: "stages" }),
          h("p", { class: "muted" }, `ms per frame, summed over worker threads; planning and ONNX start-up ${fmtSeconds(st.plan_s)} once.`),
        ),
      ),
    );

    // The paper's Figures 13 and 14, for this job.
    const x = frames.map((f) => f.frame);
    const open = (f) => (location.hash = `#/jobs/${enc}/frames/${f}`);
    const labelled = lineChart(
      x,
      [
        { key: "without", name: "without denoising", color: "#ff9f1c", values: frames.map((f) => f.num_labelled + f.num_removed) },
        { key: "with", name: "with denoising", color: "#3b9dff", values: frames.map((f) => f.num_labelled) },
      ],
      { id: "labelled", title: "points labelled per frame", yLabel: "points labelled", yFormat: (v) => fmtInt(v), onPoint: open },
    );
    const removed = lineChart(
      x,
      [
        {
          key: "removed",
          name: "removed",
          color: "#ff4d6d",
          values: frames.map((f) => {
            const fr = f.num_labelled + f.num_removed;
            return fr ? (100 * f.num_removed) / fr : null;
          }),
        },
      ],
      { id: "removed", title: "share of frustum points removed per frame", yLabel: "% of frustum points", yFormat: (v) => `${fmtNum(v, v >= 10 || v === 0 ? 0 : 1)} %`, yMax: undefined, onPoint: open },
    );
    results.append(
      h(
        "div",
        { class: "two figures" },
      h(
        "section",
        { class: "figure", id: "fig-labelled" },
        h("h2", {}, "Points labelled per frame, with and without denoising"),
        h("p", { class: "muted" }, "The paper's Figure 13 for this job. Without denoising every point in a box frustum would be labelled; the gap is what denoising removed. Click a frame to view it."),
        labelled,
      ),
      h(
        "section",
        { class: "figure", id: "fig-removed" },
        h("h2", {}, "Share of frustum points removed per frame"),
        h("p", { class: "muted" }, "The paper's Figure 14: removed / (labelled + removed) of each frame's box-frustum points."),
        removed,
      ),
      ),
    );

    const shown = frames.slice(0, 1000);
    append(results, [
      h("h2", {}, "Frames ", h("a", { class: "button", href: `#/jobs/${enc}/frames/0`, id: "open-viewer" }, "Open the frame viewer")),
      h(
        "table",
        { class: "frames" },
        h("thead", {}, h("tr", {}, ["frame", "stamp (s)", "points", "labelled", "removed", "boxes", "cameras", "decode ms", "detect ms", "fuse ms", "reviewed"].map((c) => h("th", {}, c)))),
        h(
          "tbody",
          {},
          shown.map((f) =>
            h(
              "tr",
              { "data-frame": f.frame },
              h("td", {}, h("a", { href: `#/jobs/${enc}/frames/${f.frame}` }, String(f.frame))),
              h("td", { class: "num" }, (f.stamp_ns / 1e9).toFixed(3)),
              h("td", { class: "num" }, fmtInt(f.num_points)),
              h("td", { class: "num" }, fmtInt(f.num_labelled)),
              h("td", { class: "num" }, fmtInt(f.num_removed)),
              h("td", { class: "num" }, fmtInt(f.num_boxes)),
              h("td", {}, f.cameras.join(", ")),
              h("td", { class: "num" }, fmtNum(f.decode_ms)),
              h("td", { class: "num" }, fmtNum(f.detect_ms)),
              h("td", { class: "num" }, fmtNum(f.fuse_ms)),
              h("td", { class: "reviewed" }, ""),
            ),
          ),
        ),
      ),
      frames.length > shown.length ? h("p", { class: "muted" }, `First ${shown.length} of ${frames.length} frames; all of them are in frames.parquet.`) : null,
      h(
        "p",
        { class: "downloads" },
        "Download: ",
        ["points.parquet", "boxes.parquet", "frames.parquet", "candidates.parquet", "summary.json"].map((f) => [h("a", { href: `/api/v1/jobs/${enc}/${f}`, download: "" }, f), " "]),
      ),
    ]);
    const reviewState = h("section", { id: "review-state" }, h("h2", {}, "Review"), h("p", { class: "muted" }, "Loading…"));
    const doubtful = h("section", { id: "doubtful" }, h("h2", {}, "Boxes to doubt first"), h("p", { class: "muted" }, "Loading…"));
    results.append(reviewState, doubtful);
    api(`/api/v1/jobs/${enc}/review`).then(
      (r) => {
        const last = r.edits.length ? r.edits[r.edits.length - 1] : null;
        clear(reviewState).append(
          h("h2", {}, "Review"),
          h(
            "p",
            { id: "review-counts", "data-reviewed": r.reviewed, "data-changed": r.changed, "data-deleted": r.deleted, "data-added": r.added, "data-frames-left": r.frames_left },
            `${fmtInt(r.frames_reviewed)} of ${fmtInt(r.frames)} frames reviewed · ${fmtInt(r.reviewed)} boxes reviewed: ${fmtInt(r.accepted)} accepted, ${fmtInt(r.changed)} changed, ${fmtInt(r.deleted)} deleted · ${fmtInt(r.added)} added`,
            last ? h("span", { class: "muted" }, ` · revision ${r.revision}, last by ${last.author} at ${last.at}`) : h("span", { class: "muted" }, " · nothing reviewed yet: open a frame to review it"),
          ),
          h(
            "p",
            { class: "downloads" },
            "With the corrections: ",
            ["points.parquet", "boxes.parquet"].map((f) => [h("a", { href: `/api/v1/jobs/${enc}/${f}?corrected=true`, download: "" }, f), " "]),
          ),
        );
        // Each reviewed frame ticked in the frame table above.
        const done = new Set(r.reviewed_frames);
        for (const tr of results.querySelectorAll("table.frames tbody tr")) {
          const cell = tr.querySelector("td.reviewed");
          if (cell && done.has(Number(tr.dataset.frame))) cell.textContent = "✓";
        }
        reviewState.dataset.state = "ready";
      },
      (e) => {
        reviewState.dataset.state = "error";
        clear(reviewState).append(h("h2", {}, "Review"), h("p", { class: "error" }, e.message));
      },
    );
    api(`/api/v1/jobs/${enc}/boxes?max_quality=0.5&limit=20`).then(
      (d) => {
        clear(doubtful).append(h("h2", {}, "Boxes to doubt first"));
        doubtful.dataset.state = "ready";
        if (!d.boxes.length) {
          doubtful.append(h("p", { class: "muted" }, "No box has a quality of 0.5 or less."));
          return;
        }
        doubtful.append(
          h("p", { class: "muted" }, `${d.total} box${d.total === 1 ? "" : "es"} of quality 0.5 or less (the chance a box matches a real object), lowest first${d.total > d.boxes.length ? `; the first ${d.boxes.length}` : ""}. Hover a flag list for what was found; a frame opens it.`),
          h(
            "table",
            { class: "doubtful" },
            h("thead", {}, h("tr", {}, ["frame", "#", "class", "quality", "score", "points", "flags", "review"].map((c) => h("th", {}, c)))),
            h(
              "tbody",
              {},
              d.boxes.map((b) =>
                h(
                  "tr",
                  { "data-frame": b.frame, "data-instance": b.instance, "data-quality": b.quality ?? "", "data-review": b.review || "" },
                  h("td", {}, h("a", { href: `#/jobs/${enc}/frames/${b.frame}` }, String(b.frame))),
                  h("td", { class: "num" }, String(b.instance)),
                  h("td", {}, h("i", { class: "swatch", style: { background: classColor(b.label) } }), b.label),
                  h("td", { class: "num quality low" }, b.quality == null ? "–" : fmtNum(b.quality, 2)),
                  h("td", { class: "num" }, fmtNum(b.score, 2)),
                  h("td", { class: "num" }, fmtInt(b.num_points)),
                  h("td", {}, b.flags ? b.flags.split(",").join(", ") : "–"),
                  h("td", { class: "review-state" }, b.review || ""),
                ),
              ),
            ),
          ),
        );
      },
      (e) => {
        doubtful.dataset.state = "error";
        clear(doubtful).append(h("h2", {}, "Boxes to doubt first"), h("p", { class: "error" }, e.message));
      },
    );
    results.dataset.loaded = "true";
  }

  const unsubscribe = subscribe(
    (job) => update(job),
    () => load(),
  );
  async function load() {
    try {
      const job = await api(`/api/v1/jobs/${enc}`);
      try {
        bag = await api(`/api/v1/bags/${encodeURIComponent(job.bag)}`);
      } catch {
        bag = null;
      }
      shownState = null;
      update(job);
    } catch (e) {
      clear(head).append(h("h1", {}, "Job ", id), h("p", { class: "error" }, e.message));
      if (e.status !== 404) flash(e.message, "error");
    }
  }
  load();
  void FINAL;
  return unsubscribe;
}
