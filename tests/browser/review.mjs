// Review in a real browser: headless Chromium driven by playwright-core against a running
// `lidarlabel serve` that has labelled kitti_dev.
//
//   JOB=… EDIT=instance NEW_LENGTH=m DELETE=instance ADD_X= ADD_Y= ADD_Z= node tests/browser/review.mjs BASE_URL ARTEFACT_DIR
//
// As a reviewer would, in frame 0: selects a box in the Objects table and edits it with the
// keyboard (E) into a longer truck, deletes another (X), adds a box (N: placed by a click from
// above, then typed exactly), marks the frame reviewed (R), reloads and reads back what the
// page shows. Then another reviewer saves over the API while the page still shows the old
// revision: the page's next save is refused, and it shows the other's edit. Writes what it saw
// to ARTEFACT_DIR/review.json for the Rust test to check against the exports.

import { mkdtempSync, mkdirSync, rmSync, writeFileSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { chromium } from "playwright-core";

const [base, artefacts] = process.argv.slice(2);
const env = process.env;
const job = env.JOB;
const [edit, del] = [Number(env.EDIT), Number(env.DELETE)];
const add = { x: Number(env.ADD_X), y: Number(env.ADD_Y), z: Number(env.ADD_Z) };
mkdirSync(artefacts, { recursive: true });

const failures = [];
const results = { checks: [] };
function check(name, ok, detail) {
  results.checks.push({ name, ok: !!ok, detail: detail ?? null });
  console.log(`${ok ? "ok  " : "FAIL"} ${name}${detail !== undefined ? `: ${JSON.stringify(detail)}` : ""}`);
  if (!ok) failures.push(name);
}

const profile = mkdtempSync(join(tmpdir(), "lidarlabel-chromium-"));
const context = await chromium.launchPersistentContext(profile, {
  executablePath: env.CHROMIUM || "/usr/bin/chromium",
  headless: true,
  viewport: { width: 1440, height: 1100 },
  args: ["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking", "--disable-dev-shm-usage"],
});
const page = context.pages()[0] || (await context.newPage());
const pageErrors = [];
page.on("pageerror", (e) => pageErrors.push(String(e)));
page.setDefaultTimeout(30000);
const shot = (name) => page.screenshot({ path: join(artefacts, `${name}.png`), fullPage: true });

/** Waits until the frame view is drawn again after `action` (a save reloads it). */
async function redrawn(action) {
  const before = Number(await page.getAttribute("#viewer", "data-renders"));
  await action();
  await page.waitForFunction((n) => {
    const v = document.getElementById("viewer");
    return v.dataset.state === "ready" && Number(v.dataset.renders) > n;
  }, before);
}

const rows = () =>
  page.evaluate(() =>
    [...document.querySelectorAll("table.objects:not(.track-boxes) tbody tr")].map((r) => ({
      instance: Number(r.dataset.instance),
      review: r.dataset.review,
      source: r.dataset.source,
      label: r.children[2].textContent,
      size: r.children[6].textContent,
      selected: r.classList.contains("selected"),
    })),
  );

try {
  await page.goto(`${base}/#/jobs/${encodeURIComponent(job)}/frames/0`);
  await page.waitForSelector('#viewer[data-state="ready"]');
  await page.waitForSelector("#review-panel");
  check("the frame opens at review revision 0", (await page.getAttribute("#review-panel", "data-revision")) === "0");

  // Edit: select, E, type, save.
  await redrawn(() => page.click(`table.objects tbody tr[data-instance="${edit}"]`));
  await page.keyboard.press("e");
  await page.waitForSelector('#box-edit[data-mode="edit"]');
  await page.fill("#edit-label", "truck");
  await page.fill("#edit-length", String(env.NEW_LENGTH));
  await redrawn(() => page.click("#save-box"));
  let r = await rows();
  const edited = r.find((x) => x.instance === edit);
  check("the edited box is a changed truck", edited && edited.review === "changed" && edited.label === "truck", edited);

  // Delete: select, X.
  await redrawn(() => page.click(`table.objects tbody tr[data-instance="${del}"]`));
  await redrawn(() => page.keyboard.press("x"));
  r = await rows();
  check("the deleted box leaves the table and is listed as deleted", !r.some((x) => x.instance === del) && (await page.$(`#deleted-boxes .chip[data-instance="${del}"]`)) !== null, r);

  // Add: N, a click from above places it, then the exact values.
  await page.keyboard.press("n");
  await page.waitForSelector('#box-edit[data-mode="add"]');
  const bev = await page.$("svg.bev-boxes");
  const bb = await bev.boundingBox();
  await page.mouse.click(bb.x + bb.width * 0.5, bb.y + bb.height * 0.25);
  const placed = { x: Number(await page.inputValue("#edit-x")), y: Number(await page.inputValue("#edit-y")) };
  check("a click from above places the new box ahead of the view's centre", placed.x !== 10 && Number.isFinite(placed.x), placed);
  await page.fill("#edit-label", "car");
  for (const [k, v] of Object.entries({ x: add.x, y: add.y, z: add.z, length: 2, width: 2, height: 2, yaw: 0 })) await page.fill(`#edit-${k}`, String(v));
  await redrawn(() => page.click("#save-box"));
  r = await rows();
  const added = r.find((x) => x.source === "review");
  check("the added box is in the table, drawn by a person", added && added.review === "added" && added.label === "car", r);
  results.added_instance = added ? added.instance : null;

  // R: the frame is reviewed.
  await redrawn(() => page.keyboard.press("r"));
  check("R marks the frame reviewed", (await page.getAttribute("#review-panel", "data-reviewed")) === "1");
  await shot("review-frame-0");

  // Reload: everything is still there.
  await page.reload();
  await page.waitForSelector('#viewer[data-state="ready"]');
  r = await rows();
  results.after_reload = r;
  const revision = Number(await page.getAttribute("#review-panel", "data-revision"));
  check(
    "after a reload the page shows the edit, the deletion, the added box and the reviewed frame",
    r.some((x) => x.instance === edit && x.review === "changed" && x.label === "truck") &&
      !r.some((x) => x.instance === del) &&
      r.some((x) => x.source === "review") &&
      (await page.getAttribute("#review-panel", "data-reviewed")) === "1" &&
      revision === 4,
    { r, revision },
  );

  // Another reviewer makes the added box taller while this page shows revision 4: the
  // page's next save is refused, and the page then shows theirs.
  const mine = r.find((x) => x.source === "review");
  const resp = await fetch(`${base}/api/v1/jobs/${encodeURIComponent(job)}/review`, {
    method: "POST",
    headers: { "content-type": "application/json" },
    body: JSON.stringify({ revision, author: "second reviewer", edits: [{ frame: 0, instance: mine.instance, action: "change", height: 2.5 }] }),
  });
  check("the second reviewer's save is taken", resp.status === 200, resp.status);
  await redrawn(() => page.click(`table.objects tbody tr[data-instance="${edit}"]`));
  await redrawn(() => page.keyboard.press("a"));
  const msg = await page.textContent("#review-msg");
  r = await rows();
  const theirs = await page.evaluate(() => [...document.querySelectorAll("table.objects tbody tr.theirs")].map((tr) => [Number(tr.dataset.instance), tr.dataset.theirs]));
  check("the page marks what the other reviewer changed, and only that", theirs.length === 1 && theirs[0][0] === mine.instance && theirs[0][1] === "size" && msg.includes(`#${mine.instance} size`), { theirs, msg });
  check(
    "a save over a newer revision is refused and the page shows the other reviewer's edit",
    msg.includes("somebody else saved") && r.some((x) => x.instance === mine.instance && x.size.endsWith("× 2.5")) && r.some((x) => x.instance === edit && x.review === "changed"),
    { msg, r },
  );

  // The job page counts it all.
  await page.goto(`${base}/#/jobs/${encodeURIComponent(job)}`);
  await page.waitForSelector('#review-state[data-state="ready"]');
  const counts = await page.evaluate(() => ({
    ...document.getElementById("review-counts").dataset,
    text: document.getElementById("review-counts").textContent,
    ticked: [...document.querySelectorAll("table.frames tbody tr")].filter((tr) => tr.querySelector("td.reviewed").textContent === "✓").map((tr) => Number(tr.dataset.frame)),
  }));
  check("the job page counts 1 changed, 1 deleted, 1 added", counts.changed === "1" && counts.deleted === "1" && counts.added === "1" && counts.framesLeft === "2" && counts.text.startsWith("1 of 3 frames reviewed") && counts.ticked.join() === "0", counts);
  await shot("review-job");
  check("no script error", pageErrors.length === 0, pageErrors);
} catch (e) {
  check("the run finished", false, String(e && e.stack ? e.stack : e));
  try {
    await shot("review-failure");
  } catch {
    /* the page may be gone */
  }
} finally {
  writeFileSync(join(artefacts, "review.json"), JSON.stringify(results, null, 2));
  await context.close();
  rmSync(profile, { recursive: true, force: true });
}
console.log(`${results.checks.length - failures.length} passed, ${failures.length} failed`);
process.exit(failures.length ? 1 : 0);
