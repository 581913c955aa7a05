// The dashboard in a real browser: headless Chromium (Debian's /usr/bin/chromium) driven by
// playwright-core against a running `lidarlabel serve`.
//
//   node tests/browser/dashboard.mjs BASE_URL ARTEFACT_DIR
//
// What it does, as a user would: uploads ../shared/bags/kitti_dev through the upload form
// (as a folder), checks the config editor's browser and server errors, starts the job and
// watches its progress bar reach done on the jobs page without a reload, finds the failed
// job's error and the bag whose topic name holds markup, cancels, retries and deletes a job,
// opens the job page and its two plots, opens frame 0 in the frame viewer and measures every
// drawn 2D box against the image and every 3D box from above, steps to the next frame with
// the keyboard, and makes a dataset. Screenshots of each page go to ARTEFACT_DIR; what it
// measured goes to ARTEFACT_DIR/results.json for the Rust test to check against the Parquet
// files. Exits 1 with the list of failed checks when any fails.

import { mkdtempSync, mkdirSync, readFileSync, rmSync, writeFileSync } from "node:fs";
import { tmpdir } from "node:os";
import { dirname, join, resolve } from "node:path";
import { fileURLToPath } from "node:url";
import { chromium } from "playwright-core";

const [base, artefacts] = process.argv.slice(2);
if (!base || !artefacts) {
  console.error("usage: node dashboard.mjs BASE_URL ARTEFACT_DIR");
  process.exit(2);
}
const here = dirname(fileURLToPath(import.meta.url));
const root = resolve(here, "..", "..");
const bagDir = process.env.KITTI_DEV || resolve(root, "..", "shared", "bags", "kitti_dev");
const seq20 = resolve(bagDir, "..", "kitti_raw_seq20", "kitti_raw_seq20.mcap");
const chromiumPath = process.env.CHROMIUM || "/usr/bin/chromium";
mkdirSync(artefacts, { recursive: true });

const failures = [];
const results = { base, checks: [] };
function check(name, ok, detail) {
  results.checks.push({ name, ok: !!ok, detail: detail ?? null });
  console.log(`${ok ? "ok  " : "FAIL"} ${name}${detail !== undefined ? `: ${typeof detail === "string" ? detail : JSON.stringify(detail)}` : ""}`);
  if (!ok) failures.push(name);
}
const log = (...a) => console.log("   ", ...a);

async function json(path) {
  const r = await fetch(base + path);
  if (!r.ok) throw new Error(`${path}: HTTP ${r.status}`);
  return r.json();
}

const profile = mkdtempSync(join(tmpdir(), "lidarlabel-chromium-"));
const context = await chromium.launchPersistentContext(profile, {
  executablePath: chromiumPath,
  headless: true,
  viewport: { width: 1440, height: 1000 },
  args: [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    // Containers often have a small /dev/shm; Chromium then crashes instead of slowing down.
    "--disable-dev-shm-usage",
  ],
});
const page = context.pages()[0] || (await context.newPage());
const pageErrors = [];
const consoleErrors = [];
const foreign = [];
page.on("pageerror", (e) => pageErrors.push(String(e)));
page.on("console", (m) => {
  if (m.type() === "error") consoleErrors.push(m.text());
});
page.on("request", (r) => {
  const u = r.url();
  if (!u.startsWith(base) && !u.startsWith("data:") && !u.startsWith("blob:")) foreign.push(u);
});
page.setDefaultTimeout(30000);

async function shot(name) {
  const file = join(artefacts, `${name}.png`);
  await page.screenshot({ path: file, fullPage: true });
  log(`screenshot ${file}`);
}

try {
  // ------------------------------------------------------------ upload through the form
  await page.goto(`${base}/#/upload`);
  await page.waitForSelector('#bags[data-loaded="true"]');
  await page.waitForSelector('#config-error .ok, #config-error .message');
  await page.evaluate(() => {
    window.__marker = "no reload";
    window.__upload = [];
    const bar = document.getElementById("upload-progress");
    new MutationObserver(() => window.__upload.push(Number(bar.getAttribute("aria-valuenow")))).observe(bar, { attributes: true, attributeFilter: ["aria-valuenow"] });
  });
  await shot("upload-empty");
  // Something that is not a bag, dropped on the page: the server's refusal is shown.
  await page.evaluate(() => {
    const dt = new DataTransfer();
    dt.items.add(new File(["not a bag at all"], "notes.txt", { type: "text/plain" }));
    document.getElementById("drop").dispatchEvent(new DragEvent("drop", { dataTransfer: dt, bubbles: true, cancelable: true }));
  });
  await page.waitForSelector('#upload-progress[data-state="failed"]');
  const refused = await page.textContent("#upload-status");
  check("a dropped file that is not a bag is refused with the server's reason", refused.startsWith("Upload refused:") && refused.length > 20, refused);
  await page.evaluate(() => (window.__upload = []));
  await page.setInputFiles("#bag-dir", bagDir);
  await page.waitForSelector('#upload-progress[data-state="done"]', { timeout: 120000 });
  await page.waitForSelector("#chosen-bag .bag-card");
  const uploaded = await page.evaluate(() => ({
    bag: document.querySelector("#chosen-bag .bag-card").dataset.bagId,
    name: document.querySelector("#chosen-bag .bag-name").textContent,
    progress: window.__upload,
    topics: [...document.querySelectorAll("#chosen-bag td.topic")].map((t) => t.textContent),
  }));
  const bag = await json(`/api/v1/bags/${uploaded.bag}`);
  check("the folder upload is stored as a tar of the rosbag2 directory", bag.format === "tar" && uploaded.name === "kitti_dev.tar", { format: bag.format, name: uploaded.name });
  check("the upload progress bar reached 100", uploaded.progress.length > 0 && uploaded.progress[uploaded.progress.length - 1] === 100, uploaded.progress);
  check("the uploaded bag's topics are listed", uploaded.topics.includes("/kitti/velo/pointcloud"), uploaded.topics);
  results.uploaded_bag = uploaded.bag;

  // ------------------------------------------------------------ the config editor
  await page.fill("#config", '{"denoise": {"k": 0}}');
  await page.waitForSelector('#config-error[data-field="/denoise/k"]');
  const browserErr = await page.evaluate(() => ({
    text: document.getElementById("config-error").textContent,
    origin: document.getElementById("config-error").dataset.origin,
    disabled: document.getElementById("start-job").disabled,
  }));
  check("a config outside the schema is refused in the browser, next to the field", browserErr.origin === "browser" && browserErr.disabled && browserErr.text.includes("/denoise/k"), browserErr);
  await page.fill("#config", '{"denoise": {"mehtod": "none"}}');
  await page.waitForSelector('#config-error[data-field="/denoise/mehtod"]');
  check("an unknown field is named", (await page.textContent("#config-error")).includes("unknown field /denoise/mehtod"));
  // 2.0 is an integer to JSON Schema and to JavaScript, not to the server's config: only
  // the server can refuse it, and its 422 shows in the same place.
  await page.fill("#config", '{"denoise": {"k": 2.0}}');
  await page.waitForSelector("#config-error .ok");
  await page.click("#start-job");
  await page.waitForSelector('#config-error[data-origin="server"]');
  const serverErr = await page.textContent("#config-error");
  check("the server's 422 is shown next to the config", serverErr.includes("refused by the server") && serverErr.length > 30, serverErr);
  await shot("upload-config-error");

  await page.selectOption("#preset", "defaults");
  await page.waitForSelector("#config-error .ok");
  check("a preset fills the editor", (await page.inputValue("#config")).trim() === "{}");
  await page.evaluate(() => {
    window.__progress = [];
    let last = "";
    new MutationObserver(() => {
      const id = (location.hash.match(/new=([^&]+)/) || [])[1];
      if (!id) return;
      const bar = document.querySelector(`tr[data-job-id="${decodeURIComponent(id)}"] .bar`);
      if (!bar) return;
      const v = `${bar.getAttribute("aria-valuenow")}|${bar.dataset.state}`;
      if (v !== last) {
        last = v;
        window.__progress.push({ value: Number(bar.getAttribute("aria-valuenow")), state: bar.dataset.state, t: performance.now() });
      }
    }).observe(document.getElementById("app"), { subtree: true, childList: true, attributes: true });
  });
  await page.click("#start-job");
  await page.waitForFunction(() => location.hash.startsWith("#/jobs?new="));
  const jobId = decodeURIComponent(await page.evaluate(() => location.hash.match(/new=([^&]+)/)[1]));
  results.job = jobId;
  log(`job ${jobId}`);
  await page.waitForSelector(`tr[data-job-id="${jobId}"]`);
  await shot("jobs-running");
  await page.waitForSelector(`tr[data-job-id="${jobId}"] .badge.succeeded`, { timeout: 180000 });
  const watched = await page.evaluate(() => ({ progress: window.__progress, marker: window.__marker }));
  const values = watched.progress.map((p) => p.value);
  check("the page was not reloaded", watched.marker === "no reload");
  check(
    "the job's progress bar moved to done by itself",
    values.length >= 2 && values[0] < 100 && values[values.length - 1] === 100 && values.every((v, i) => i === 0 || v >= values[i - 1]) && watched.progress[watched.progress.length - 1].state === "succeeded",
    watched.progress,
  );
  const jobRow = await page.evaluate((id) => {
    const r = document.querySelector(`tr[data-job-id="${id}"]`);
    return { fps: r.querySelector('[data-role="fps"]').textContent, attempts: r.querySelector('[data-role="attempts"]').textContent };
  }, jobId);
  check("the jobs page shows frames/s and attempts", /^\d+(\.\d)?$/.test(jobRow.fps) && jobRow.attempts === "1 / 3", jobRow);

  // ------------------------------------------------------------ failed jobs and escaping
  const failed = (await json("/api/v1/jobs?state=failed")).jobs;
  results.failed = [];
  for (const j of failed) {
    await page.waitForSelector(`tr[data-error-of="${j.id}"] pre`);
    const shown = await page.textContent(`tr[data-error-of="${j.id}"] pre`);
    results.failed.push({ id: j.id, shown });
    check(`failed job ${j.id}: its error is shown in full`, shown === j.error, shown);
  }
  check("there is a failed job to look at", failed.length > 0);
  const xss = await page.evaluate(() => ({
    xss: window.__xss ?? null,
    injected: document.querySelectorAll('#app script, #app img[src="x"]').length,
  }));
  check("no markup from a bag or an error ran or was inserted (jobs page)", xss.xss === null && xss.injected === 0, xss);
  await shot("jobs");

  // Cancel, retry and delete from the jobs page, on a 20-frame job.
  const up = await fetch(`${base}/api/v1/bags?name=seq20`, { method: "PUT", body: readFileSync(seq20) });
  const seqBag = await up.json();
  const created = await fetch(`${base}/api/v1/jobs`, { method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify({ bag: seqBag.id, config: {} }) });
  const long = (await created.json()).id;
  const row = `tr[data-job-id="${long}"]`;
  await page.click(`${row} [data-action="cancel"]`);
  await page.waitForSelector(`${row} .badge.canceled`, { timeout: 60000 });
  check("Cancel stops a job", (await json(`/api/v1/jobs/${long}`)).state === "canceled");
  await page.click(`${row} [data-action="retry"]`);
  await page.waitForSelector(`${row} .badge.queued, ${row} .badge.running, ${row} .badge.succeeded`);
  check("Retry queues it again", ["queued", "running", "succeeded"].includes((await json(`/api/v1/jobs/${long}`)).state));
  if (await page.$(`${row} [data-action="cancel"]`)) await page.click(`${row} [data-action="cancel"]`);
  await page.waitForSelector(`${row} .badge.canceled, ${row} .badge.succeeded`, { timeout: 60000 });
  page.once("dialog", (d) => d.accept());
  await page.click(`${row} [data-action="delete"]`);
  await page.waitForSelector(row, { state: "detached" });
  check("Delete removes it", (await fetch(`${base}/api/v1/jobs/${long}`)).status === 404);

  await page.selectOption("#state-filter", "failed");
  await page.waitForFunction(() => location.hash === "#/jobs?state=failed");
  await page.waitForSelector('#app[data-loaded="true"] tr.job');
  const filtered = await page.evaluate(() => [...document.querySelectorAll("tr.job")].map((r) => r.querySelector(".badge").textContent));
  check("the state filter shows only failed jobs", filtered.length === failed.length && filtered.every((s) => s === "failed"), filtered);
  await shot("jobs-failed");

  await page.goto(`${base}/#/upload`);
  await page.waitForSelector('#bags[data-loaded="true"]');
  const bags = (await json("/api/v1/bags")).bags;
  const markupTopics = bags.flatMap((b) => b.topics.map((t) => t.name)).filter((n) => n.includes("<script>"));
  check("a bag has a topic name with <script> in it", markupTopics.length > 0, markupTopics);
  await page.evaluate(() => document.querySelectorAll("#bags details").forEach((d) => (d.open = true)));
  const shownTopics = await page.evaluate(() => [...document.querySelectorAll('#bags td[data-role="topic"]')].map((t) => t.textContent));
  for (const t of markupTopics) check(`the topic ${t} is shown as text`, shownTopics.includes(t));
  const xss2 = await page.evaluate(() => ({ xss: window.__xss ?? null, injected: document.querySelectorAll('#app script, #app img[src="x"]').length }));
  check("no markup from a topic name ran or was inserted (upload page)", xss2.xss === null && xss2.injected === 0, xss2);
  await shot("bags-with-markup-topic");

  // ------------------------------------------------------------ a job in parts
  await page.goto(`${base}/#/upload`);
  check("the upload page offers parts, 1 by default", (await page.inputValue("#parts")) === "1");
  const cut = await fetch(`${base}/api/v1/jobs`, { method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify({ bag: seqBag.id, config: {}, parts: 2 }) });
  const splitId = (await cut.json()).id;
  await page.goto(`${base}/#/jobs/${splitId}`);
  await page.waitForSelector(".badge.succeeded", { timeout: 180000 });
  await page.waitForFunction(() => [...document.querySelectorAll('#parts td[data-role="state"]')].every((t) => t.textContent === "succeeded") && document.querySelectorAll("#parts tbody tr").length > 0);
  const partRows = await page.evaluate(() => [...document.querySelectorAll("#parts tbody tr")].map((r) => [r.querySelector('[data-role="frames"]').textContent, r.querySelector('[data-role="state"]').textContent]));
  check("a job in 2 parts shows both, with their frames", JSON.stringify(partRows) === JSON.stringify([["0–9", "succeeded"], ["10–19", "succeeded"]]), partRows);
  check("and says it was cut", (await page.textContent('[data-role="parts"]')).startsWith("2"));
  await shot("job-in-parts");

  // ------------------------------------------------------------ the job page
  await page.goto(`${base}/#/jobs/${jobId}`);
  await page.waitForSelector('.job-results[data-loaded="true"]');
  const frames = (await json(`/api/v1/jobs/${jobId}/frames`)).frames;
  const plots = await page.evaluate(() => {
    const series = (chart, key) =>
      [...document.querySelectorAll(`svg[data-chart="${chart}"] g[data-series="${key}"] circle.pt`)].map((c) => ({ frame: Number(c.dataset.frame), value: c.dataset.value === "" ? null : Number(c.dataset.value) }));
    return {
      with: series("labelled", "with"),
      without: series("labelled", "without"),
      removed: series("removed", "removed"),
      names: [...document.querySelectorAll("svg .series-name")].map((t) => t.textContent),
      summary: Object.fromEntries([...document.querySelectorAll("#summary .stat")].map((s) => [s.dataset.role, s.querySelector(".stat-value").textContent])),
      classes: [...document.querySelectorAll('svg[data-chart="classes"] .bar-name')].map((t) => t.textContent),
      stages: [...document.querySelectorAll('svg[data-chart="stages"] .bar-name')].map((t) => t.textContent),
    };
  });
  results.plots = plots;
  check("Figure 13 has one point per frame in each series", plots.with.length === frames.length && plots.without.length === frames.length, { frames: frames.length, with: plots.with.length, without: plots.without.length });
  check("Figure 14 has one point per frame", plots.removed.length === frames.length, plots.removed.length);
  check("the series are named on the plot", ["with denoising", "without denoising", "removed"].every((n) => plots.names.includes(n)), plots.names);
  check("the summary shows objects per class and time per stage", plots.classes.length > 0 && plots.stages.includes("detector run") && plots.stages.includes("detector pre/post"), { classes: plots.classes, stages: plots.stages });
  // The review queue: the job's boxes of quality 0.5 or less, lowest first, as the API has them.
  await page.waitForSelector("#doubtful[data-state]");
  const doubtful = await page.evaluate(() => [...document.querySelectorAll("#doubtful tbody tr")].map((r) => ({ frame: Number(r.dataset.frame), instance: Number(r.dataset.instance), quality: Number(r.dataset.quality), link: r.querySelector("a").getAttribute("href") })));
  const queue = await (await fetch(`${base}/api/v1/jobs/${encodeURIComponent(jobId)}/boxes?max_quality=0.5&limit=20`)).json();
  results.doubtful = doubtful;
  check(
    "the job page lists the boxes to doubt first, lowest quality first",
    doubtful.length === queue.boxes.length && doubtful.every((d, i) => d.frame === queue.boxes[i].frame && d.instance === queue.boxes[i].instance && d.quality <= 0.5 && (i === 0 || doubtful[i - 1].quality <= d.quality) && d.link.endsWith(`/frames/${d.frame}`)),
    { doubtful, api: queue.boxes.map((b) => [b.frame, b.instance, b.quality]) },
  );
  await shot("job");

  // The 2D boxes' labels on the camera images: visible ones never overprint each other.
  async function labelLayout() {
    return page.evaluate(() => {
      const texts = [...document.querySelectorAll(".cam-boxes text")];
      const shown = texts.filter((t) => t.getAttribute("visibility") !== "hidden").map((t) => t.getBoundingClientRect());
      let overlaps = 0;
      for (let i = 0; i < shown.length; i++)
        for (let j = i + 1; j < shown.length; j++) {
          const a = shown[i];
          const b = shown[j];
          const w = Math.min(a.right, b.right) - Math.max(a.left, b.left);
          const h = Math.min(a.bottom, b.bottom) - Math.max(a.top, b.top);
          if (w > 1 && h > 1) overlaps++;
        }
      return { labels: texts.length, shown: shown.length, hidden: texts.length - shown.length, overlaps };
    });
  }

  // ------------------------------------------------------------ the frame viewer
  await page.click("#open-viewer");
  await page.waitForSelector('#viewer[data-state="ready"][data-frame="0"]');
  async function measure() {
    return page.evaluate(() => {
      const out = { cameras: [], bev: null, frame: Number(document.getElementById("viewer").dataset.frame), renderMs: Number(document.getElementById("viewer").dataset.renderMs) };
      for (const view of document.querySelectorAll(".cam-view")) {
        const img = view.querySelector("img.cam-image");
        const canvas = view.querySelector("canvas");
        let painted = 0;
        const data = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
        for (let i = 3; i < data.length; i += 4) if (data[i] > 0) painted++;
        const cam = { name: view.dataset.camera, image: !!img && img.complete && img.naturalWidth > 0, painted, boxes: [] };
        if (img) {
          const ir = img.getBoundingClientRect();
          const sx = img.naturalWidth / ir.width;
          const sy = img.naturalHeight / ir.height;
          cam.natural = [img.naturalWidth, img.naturalHeight];
          for (const g of view.querySelectorAll("g.box2d")) {
            const r = g.querySelector("rect").getBoundingClientRect();
            cam.boxes.push({ instance: Number(g.dataset.instance), label: g.dataset.label, x1: (r.left - ir.left) * sx, y1: (r.top - ir.top) * sy, x2: (r.right - ir.left) * sx, y2: (r.bottom - ir.top) * sy });
          }
          cam.others = [];
          for (const g of view.querySelectorAll("g.box2d-rejected, g.box2d-second")) {
            const r = g.querySelector("rect").getBoundingClientRect();
            const style = getComputedStyle(g.querySelector("rect"));
            cam.others.push({ fate: g.dataset.fate, reason: g.dataset.reason, label: g.dataset.label, text: g.querySelector("text").textContent, dashed: style.strokeDasharray !== "none", x1: (r.left - ir.left) * sx, y1: (r.top - ir.top) * sy, x2: (r.right - ir.left) * sx, y2: (r.bottom - ir.top) * sy });
          }
        }
        out.cameras.push(cam);
      }
      const svg = document.querySelector("svg.bev-boxes");
      const R = Number(svg.dataset.half);
      const S = Number(svg.dataset.size);
      const cx = Number(svg.dataset.cx);
      const cy = Number(svg.dataset.cy);
      const sr = svg.getBoundingClientRect();
      const k = sr.width / S;
      out.bev = {
        half: R,
        center: [cx, cy],
        boxes: [...svg.querySelectorAll("g.box3d")].map((g) => {
          const r = g.querySelector("polygon").getBoundingClientRect();
          const px = ((r.left + r.right) / 2 - sr.left) / k;
          const py = ((r.top + r.bottom) / 2 - sr.top) / k;
          // View → LiDAR frame: up is +x, left is +y.
          return { instance: Number(g.dataset.instance), label: g.dataset.label, x: cx + ((S / 2 - py) * 2 * R) / S, y: cy + ((S / 2 - px) * 2 * R) / S, heading: !!g.querySelector("line.heading") };
        }),
      };
      return out;
    });
  }
  const f0 = await measure();
  results.frame0 = f0;
  check("frame 0: every camera image is shown", f0.cameras.length > 0 && f0.cameras.every((c) => c.image), f0.cameras.map((c) => [c.name, c.image]));
  check("frame 0: points are drawn on the camera image", f0.cameras.every((c) => c.painted > 1000), f0.cameras.map((c) => c.painted));
  check("frame 0: the bird's-eye view draws boxes with a heading", f0.bev.boxes.length > 0 && f0.bev.boxes.every((b) => b.heading), f0.bev.boxes.length);
  check("frame 0 drew in under a second", f0.renderMs < 1000, f0.renderMs);
  const labels0 = await labelLayout();
  check("frame 0: the box labels do not overprint", labels0.shown > 0 && labels0.overlaps === 0, labels0);
  // The Objects table shows all its columns (it was cut off beside the bird's-eye view).
  const objects = await page.evaluate(() => {
    const side = document.querySelector(".bev-side");
    const col = [...document.querySelectorAll("table.objects thead th")].findIndex((th) => th.textContent === "quality");
    const rows = [...document.querySelectorAll("table.objects tbody tr")].map((tr) => {
      const td = tr.children[col];
      return { instance: Number(tr.dataset.instance), quality: td ? td.textContent : null, low: td ? td.classList.contains("low") : null, flags: td ? td.title : null };
    });
    return { scroll: side.scrollWidth, client: side.clientWidth, viewport: window.innerWidth, rows };
  });
  check("the Objects table is not cut off", objects.scroll <= objects.client + 1, objects);
  results.frame0.objects = objects.rows;
  await shot("frame-0");

  const t0 = Date.now();
  await page.keyboard.press("ArrowRight");
  await page.waitForSelector('#viewer[data-state="ready"][data-frame="1"]');
  const f1 = await measure();
  f1.wallMs = Date.now() - t0;
  results.frame1 = f1;
  check("→ steps to frame 1", (await page.evaluate(() => location.hash)).endsWith(`/frames/1`) && f1.frame === 1);
  check("frame 1 drew in under a second", f1.renderMs < 1000, f1.renderMs);
  await shot("frame-1");
  await page.keyboard.press("ArrowLeft");
  await page.waitForSelector('#viewer[data-state="ready"][data-frame="0"]');
  check("← steps back to frame 0", (await page.evaluate(() => location.hash)).endsWith(`/frames/0`));

  // ------------------------------------------------------------ a track across frames
  // A drive's job (TRACK_JOB): its longest track (TRACK_ID), first seen in TRACK_FRAME.
  if (process.env.TRACK_JOB) {
    const tj = encodeURIComponent(process.env.TRACK_JOB);
    const tid = process.env.TRACK_ID;
    const tf = process.env.TRACK_FRAME;
    await page.goto(`${base}/#/jobs/${tj}/frames/${tf}`);
    await page.waitForSelector(`#viewer[data-state="ready"][data-frame="${tf}"]`);
    const labelsT = await labelLayout();
    results.track_labels = labelsT;
    check("a drive's frame: the box labels do not overprint", labelsT.shown > 0 && labelsT.overlaps === 0, labelsT);
    await page.selectOption("#colour-by", "track");
    await page.waitForSelector(`#viewer[data-state="ready"][data-frame="${tf}"] g.box3d[data-track="${tid}"]`);
    const colourOf = () => page.evaluate((t) => getComputedStyle(document.querySelector(`g.box3d[data-track="${t}"]`)).color, tid);
    const firstColour = await colourOf();
    await page.click(`button.track-link[data-track="${tid}"]`);
    await page.waitForSelector(`#track-panel[data-state="ready"][data-track="${tid}"]`);
    const listed = await page.evaluate(() =>
      [...document.querySelectorAll("#track-panel tbody tr")].map((r) => ({ frame: Number(r.dataset.frame), size: [r.dataset.length, r.dataset.width, r.dataset.height].join(" ") })),
    );
    results.track = { id: Number(tid), frames: listed.map((r) => r.frame), sizes: [...new Set(listed.map((r) => r.size))] };
    check("a track's boxes are listed across its frames, with one size", listed.length >= 2 && results.track.sizes.length === 1, results.track);
    await shot("track");
    // Its last frame, from the list: the same track, the same colour.
    const last = listed[listed.length - 1].frame;
    await page.click(`#track-panel tbody tr[data-frame="${last}"] a`);
    await page.waitForSelector(`#viewer[data-state="ready"][data-frame="${last}"] g.box3d[data-track="${tid}"]`);
    const lastColour = await colourOf();
    check("a track keeps its colour from frame to frame", firstColour === lastColour && firstColour !== "", { firstColour, lastColour, last });
  }

  // ------------------------------------------------------------ datasets
  await page.goto(`${base}/#/datasets`);
  await page.waitForSelector("#datasets p, #datasets table");
  const api = await fetch(`${base}/api/v1/datasets`);
  results.datasets_api = api.status;
  if (api.status === 200) {
    await page.waitForSelector(`#new-dataset input[data-job-id="${jobId}"]`);
    await page.fill("#dataset-name", "browser-test");
    await page.check(`#new-dataset input[data-job-id="${jobId}"]`);
    await page.click("#create-dataset");
    await page.waitForSelector("table.datasets tr[data-dataset-id]");
    const ds = await page.evaluate(() => {
      const r = document.querySelector("table.datasets tr[data-dataset-id]");
      return { id: r.dataset.datasetId, name: r.querySelector(".name").textContent, links: [...r.querySelectorAll("a[data-format]")].map((a) => a.getAttribute("href")) };
    });
    check("a dataset is made from the finished job", ds.name === "browser-test" && ds.links.length > 0, ds);
    const kitti = ds.links.find((l) => l.includes("format=kitti")) || ds.links[0];
    const dl = await page.request.get(base + kitti);
    const body = await dl.body();
    check("its export downloads as a tar", dl.status() === 200 && body.length > 1024 && body.subarray(257, 262).toString() === "ustar", { status: dl.status(), bytes: body.length });
    results.dataset = ds;

    // Its job's bag: refused while the dataset uses it, deleted by force; the job and the
    // dataset then say what they lost, and only the formats that need no bag are offered.
    const bagOf = (await (await fetch(`${base}/api/v1/jobs/${jobId}`)).json()).bag;
    const refused = await fetch(`${base}/api/v1/bags/${bagOf}`, { method: "DELETE" });
    const forced = await fetch(`${base}/api/v1/bags/${bagOf}?force=true`, { method: "DELETE" });
    check("a dataset's bag is deleted only with force=true", refused.status === 409 && forced.status === 204, { refused: refused.status, forced: forced.status });
    await page.goto(`${base}/#/jobs/${encodeURIComponent(jobId)}`);
    await page.waitForSelector('[data-role="degraded"]');
    const jobSays = await page.textContent('[data-role="degraded"]');
    check("the job page says its bag was deleted", jobSays.includes("was deleted"), jobSays);
    await page.goto(`${base}/#/datasets`);
    await page.waitForSelector(`table.datasets tr[data-dataset-id="${ds.id}"] .degraded`);
    const after = await page.evaluate((id) => {
      const r = document.querySelector(`table.datasets tr[data-dataset-id="${id}"]`);
      return { says: r.querySelector(".degraded").textContent, formats: [...r.querySelectorAll("a[data-format]")].map((a) => a.dataset.format) };
    }, ds.id);
    check("the dataset says so and offers only what exports without the bag", after.says.includes("was deleted") && after.formats.join() === "openpcdet,parquet", after);
    // A link drawn before the bag went (a stale page): the click shows the server's refusal
    // and saves nothing; a link that works still downloads, natively.
    const downloads = [];
    const onDownload = (d) => downloads.push(d.suggestedFilename());
    page.on("download", onDownload);
    await page.evaluate((href) => {
      const a = document.createElement("a");
      a.href = href;
      a.setAttribute("download", "");
      a.id = "stale-export";
      a.textContent = "stale";
      document.querySelector("#datasets").append(a);
    }, kitti);
    await page.click("#stale-export");
    await page.waitForSelector(".flash.error", { timeout: 10000 });
    const flashText = await page.textContent(".flash.error");
    await page.click(`table.datasets tr[data-dataset-id="${ds.id}"] a[data-format="parquet"]`);
    for (let i = 0; i < 100 && downloads.length === 0; i++) await page.waitForTimeout(100);
    page.off("download", onDownload);
    check("a refused download is shown, not saved; a good one still downloads", flashText.includes("Download failed") && flashText.includes("deleted") && downloads.length === 1 && downloads[0].endsWith(".tar"), { flashText, downloads });
    await shot("datasets-degraded");
  } else {
    check("without a datasets API the page says so", (await page.textContent("#datasets")).includes("no datasets API"));
  }
  await shot("datasets");

  check("no request left this server", foreign.length === 0, foreign);
  check("no script error on any page", pageErrors.length === 0, pageErrors);
  results.console_errors = consoleErrors;
} catch (e) {
  check("the run finished", false, String(e && e.stack ? e.stack : e));
  try {
    await shot("failure");
  } catch {
    /* the page may be gone */
  }
} finally {
  writeFileSync(join(artefacts, "results.json"), JSON.stringify(results, null, 2));
  await context.close();
  rmSync(profile, { recursive: true, force: true });
}
const passed = results.checks.filter((c) => c.ok).length;
console.log(`${passed} passed, ${failures.length} failed`);
process.exit(failures.length ? 1 : 0);
