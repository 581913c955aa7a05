// The dashboard against a server that requires API tokens, in headless Chromium (playwright-core).
//
//   node tests/browser/token.mjs BASE_URL ARTEFACT_DIR READ_TOKEN JOB_ID
//
// As a user would: opens the jobs page, is asked for a token, enters the read token, sees the
// job (which the Rust test made with an admin token), sees the event stream go live, opens the
// frame viewer with its camera image, and tries to delete the job, which the server refuses
// with 403 and the page says so. Checks that every API request after the token was entered
// carried it in the Authorization header, that no cookie exists, and that the token lives in
// sessionStorage. Writes ARTEFACT_DIR/token-results.json; exits 1 when a check fails.

import { mkdtempSync, mkdirSync, rmSync, writeFileSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";
import { chromium } from "playwright-core";

const [base, artefacts, readToken, jobId] = process.argv.slice(2);
if (!base || !artefacts || !readToken || !jobId) {
  console.error("usage: node token.mjs BASE_URL ARTEFACT_DIR READ_TOKEN JOB_ID");
  process.exit(2);
}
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
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  headless: true,
  viewport: { width: 1280, height: 900 },
  args: ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage"],
});
const page = context.pages()[0] || (await context.newPage());
page.setDefaultTimeout(30000);
const pageErrors = [];
page.on("pageerror", (e) => pageErrors.push(String(e)));
const requests = [];
let entered = false;
page.on("request", (r) => {
  if (!r.url().startsWith(`${base}/api/`)) return;
  requests.push({ url: r.url().slice(base.length), method: r.method(), auth: r.headers()["authorization"] || null, afterToken: entered });
});
const responses = [];
page.on("response", (r) => {
  if (r.url().startsWith(`${base}/api/`)) responses.push({ url: r.url().slice(base.length), status: r.status() });
});

try {
  await page.goto(`${base}/#/jobs`);
  await page.waitForSelector("#token-form #token-input");
  check("a 401 brings up the token form", true);
  check(
    "the refused requests were 401",
    responses.some((r) => r.status === 401 && r.url.startsWith("/api/v1/jobs")),
    responses.slice(0, 4),
  );
  await page.screenshot({ path: join(artefacts, "token-form.png"), fullPage: true });
  entered = true;
  await page.fill("#token-input", readToken);
  await page.click("#token-form button[type=submit]");
  await page.waitForSelector(`a[title="${jobId}"]`);
  check("with the token the jobs page lists the job", true, jobId);
  check("the token form is gone", (await page.$("#token-form")) === null);
  await page.waitForSelector('#live[data-state="open"]');
  check("the event stream is live with the token", true);

  await page.goto(`${base}/#/jobs/${encodeURIComponent(jobId)}/frames/0`);
  await page.waitForFunction(() => {
    const img = document.querySelector("img.cam-image");
    return img && img.complete && img.naturalWidth > 0;
  });
  const img = await page.evaluate(() => {
    const i = document.querySelector("img.cam-image");
    return { src: i.src.slice(0, 22), w: i.naturalWidth, h: i.naturalHeight };
  });
  check("the frame viewer's camera image loads through the token", img.src.startsWith("data:image/png") && img.w > 1000, img);
  check("the token survives a navigation in the tab (sessionStorage)", (await page.evaluate(() => sessionStorage.getItem("lidarlabel.token"))) === readToken);

  // A write with the read token: the server says 403 and the page shows why.
  await page.goto(`${base}/#/jobs`);
  await page.waitForSelector(`a[title="${jobId}"]`);
  page.once("dialog", (d) => d.accept());
  await page.click(`tr:has(a[title="${jobId}"]) button[data-action="delete"]`);
  await page.waitForSelector(".flash.error");
  const msg = await page.textContent(".flash.error");
  check("a delete with the read token is refused and shown", /read scope/.test(msg) && /admin/.test(msg), msg);
  check("the job is still listed", (await page.$(`a[title="${jobId}"]`)) !== null);
  check(
    "the delete was answered 403",
    responses.some((r) => r.status === 403 && r.url === `/api/v1/jobs/${jobId}`),
  );

  const after = requests.filter((r) => r.afterToken);
  const without = after.filter((r) => r.auth !== `Bearer ${readToken}`);
  check(
    "every API request after the token was entered carried it in the Authorization header",
    after.length >= 5 && without.length === 0,
    { requests: after.length, without: without.slice(0, 5) },
  );
  check("the event stream request carried it", after.some((r) => r.url === "/api/v1/events" && r.auth === `Bearer ${readToken}`));
  check("the image request carried it", after.some((r) => r.url.includes("/image.png") && r.auth === `Bearer ${readToken}`));
  const cookies = await context.cookies();
  check("no cookie at all", cookies.length === 0 && (await page.evaluate(() => document.cookie)) === "", cookies);
  check("no page errors", pageErrors.length === 0, pageErrors);
  await page.screenshot({ path: join(artefacts, "token-jobs.png"), fullPage: true });
} catch (e) {
  check("the walk finished", false, String(e && e.stack ? e.stack : e));
  await page.screenshot({ path: join(artefacts, "token-failure.png"), fullPage: true }).catch(() => {});
} finally {
  results.requests = requests;
  writeFileSync(join(artefacts, "token-results.json"), JSON.stringify(results, null, 2));
  await context.close();
  rmSync(profile, { recursive: true, force: true });
}
if (failures.length) {
  console.error(`${failures.length} check(s) failed: ${failures.join("; ")}`);
  process.exit(1);
}
