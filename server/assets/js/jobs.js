// Jobs: every job with a live progress bar (server-sent events), rate, ETA, attempts, the
// full error of a failed job, a state filter, cancel / retry / delete.

import { api, FINAL, subscribe } from "./api.js";
import { clear, flash, fmtNum, fmtSeconds, fmtTime, h, shortId } from "./dom.js";

const STATES = ["queued", "running", "succeeded", "failed", "canceled"];

/** The API's order: created_at descending, then id. */
function listedBefore(a, b) {
  const ta = Date.parse(a.created_at);
  const tb = Date.parse(b.created_at);
  return ta > tb || (ta === tb && a.id < b.id);
}

/** The progress bar of a job; `update(job)` keeps it current. */
export function progressBar(job) {
  const fill = h("div", { class: "fill" });
  const text = h("span", { class: "bar-text" });
  const bar = h("div", { class: "bar", role: "progressbar", "aria-valuemin": 0, "aria-valuemax": 100 }, fill, text);
  bar.update = (j) => {
    const p = j.progress || {};
    const pct = Math.round(1000 * Math.min(1, Math.max(0, p.fraction || 0))) / 10;
    bar.setAttribute("aria-valuenow", String(pct));
    bar.dataset.state = j.state;
    bar.dataset.done = String(p.frames_done ?? 0);
    fill.style.width = `${pct}%`;
    text.textContent = p.frames_total ? `${p.frames_done} / ${p.frames_total} frames` : j.state === "queued" ? "waiting" : `${p.frames_done ?? 0} frames`;
  };
  bar.update(job);
  return bar;
}

export function stateBadge(state) {
  return h("span", { class: ["badge", state], "data-role": "state" }, state);
}

/** Seconds left at the current rate, for a running job. */
export function eta(job) {
  const p = job.progress || {};
  if (job.state !== "running" || !p.frames_total || !job.frames_per_second) return null;
  return (p.frames_total - p.frames_done) / job.frames_per_second;
}

export function jobActions(job, onChange) {
  const act = async (what, method = "POST") => {
    try {
      const path = what === "delete" ? `/api/v1/jobs/${encodeURIComponent(job.id)}` : `/api/v1/jobs/${encodeURIComponent(job.id)}/${what}`;
      const j = await api(path, { method });
      // DELETE answers 204 with no body: hand on the job that was deleted.
      if (onChange) onChange(what === "delete" ? job : j, what);
    } catch (e) {
      flash(`${what} ${job.id}: ${e.message}`, "error");
    }
  };
  const out = [];
  if (job.state === "queued" || job.state === "running") {
    out.push(h("button", { class: "small", "data-action": "cancel", disabled: job.cancel_requested, onclick: () => act("cancel") }, job.cancel_requested ? "canceling…" : "Cancel"));
  }
  if (job.state === "failed" || job.state === "canceled") {
    out.push(h("button", { class: "small", "data-action": "retry", onclick: () => act("retry") }, "Retry"));
  }
  if (job.state !== "running") {
    out.push(
      h("button", {
        class: "small danger",
        "data-action": "delete",
        onclick: () => {
          if (confirm(`Delete job ${job.id} and its results?`)) act("delete", "DELETE");
        },
      }, "Delete"),
    );
  }
  return out;
}

export function jobsPage(query) {
  const main = document.getElementById("app");
  const filter = query.get("state") || "";
  const jobs = new Map();
  const bags = new Map();
  let total = 0;

  const select = h(
    "select",
    {
      id: "state-filter",
      "aria-label": "state",
      onchange: () => {
        location.hash = select.value ? `#/jobs?state=${select.value}` : "#/jobs";
      },
    },
    h("option", { value: "" }, "all states"),
    STATES.map((st) => h("option", { value: st, selected: st === filter }, st)),
  );
  const counter = h("span", { class: "muted", id: "job-count" });
  const tbody = h("tbody");
  const empty = h("p", { class: "muted empty" }, "No jobs yet. ", h("a", { href: "#/upload" }, "Upload a bag"), " to start one.");
  main.append(
    h("div", { class: "page-head" }, h("h1", {}, "Jobs"), h("label", { class: "filter" }, "Show ", select), counter),
    h(
      "table",
      { class: "jobs", id: "jobs" },
      h("thead", {}, h("tr", {}, ["Job", "Bag", "State", "Progress", "Frames/s", "ETA", "Attempts", "Created", ""].map((c) => h("th", {}, c)))),
      tbody,
    ),
    empty,
  );

  const rows = new Map();

  function render(job) {
    const link = h("a", { href: `#/jobs/${encodeURIComponent(job.id)}`, title: job.id }, shortId(job.id));
    const bar = progressBar(job);
    const row = h(
      "tr",
      { class: ["job", job.state], "data-job-id": job.id },
      h("td", { class: "id" }, link),
      h("td", { class: "bag", title: job.bag }, bags.get(job.bag) || shortId(job.bag)),
      h("td", {}, stateBadge(job.state)),
      h("td", { class: "progress" }, bar),
      h("td", { class: "num", "data-role": "fps" }, fmtNum(job.frames_per_second)),
      h("td", { class: "num", "data-role": "eta" }, job.state === "running" ? fmtSeconds(eta(job)) : "—"),
      h("td", { class: "num", "data-role": "attempts" }, `${job.attempts} / ${job.max_attempts}`),
      h("td", { class: "time" }, fmtTime(job.created_at)),
      h("td", { class: "actions" }, jobActions(job, refreshOne)),
    );
    const rowsOut = [row];
    if (job.error) {
      rowsOut.push(h("tr", { class: "error-row", "data-error-of": job.id }, h("td", { colspan: 9 }, h("pre", { class: "error", "data-role": "error" }, job.error))));
    }
    return rowsOut;
  }

  function place(job) {
    const old = rows.get(job.id);
    const fresh = render(job);
    if (old) {
      old[0].replaceWith(...fresh);
      old.slice(1).forEach((r) => r.remove());
    } else {
      // Newest first, as the API lists them: before the first job listed after this one.
      const next = [...rows.keys()]
        .map((id) => jobs.get(id))
        .filter((j) => j && j.id !== job.id && listedBefore(job, j))
        .sort((a, b) => (listedBefore(a, b) ? -1 : 1))[0];
      if (next) rows.get(next.id)[0].before(...fresh);
      else tbody.append(...fresh);
    }
    rows.set(job.id, fresh);
  }

  function remove(id) {
    const old = rows.get(id);
    if (old) old.forEach((r) => r.remove());
    rows.delete(id);
    jobs.delete(id);
  }

  function upsert(job) {
    if (filter && job.state !== filter) {
      if (jobs.has(job.id)) {
        remove(job.id);
        total = Math.max(0, total - 1);
      }
    } else {
      if (!jobs.has(job.id)) total += 1;
      jobs.set(job.id, job);
      place(job);
    }
    counter.textContent = `${jobs.size} shown of ${total}`;
    empty.hidden = jobs.size > 0;
  }

  async function refreshOne(job, what) {
    if (what === "delete") {
      if (jobs.has(job.id)) total = Math.max(0, total - 1);
      remove(job.id);
      counter.textContent = `${jobs.size} shown of ${total}`;
      empty.hidden = jobs.size > 0;
      return;
    }
    if (job) upsert(job);
  }

  // Events that arrive while the list loads are replayed over it; jobs they touch are
  // fetched once more, so an event older than the list cannot win.
  let loading = null;
  let pending = [];
  async function load() {
    const mine = (loading = {});
    pending = [];
    try {
      const [list, bagList] = await Promise.all([
        api(`/api/v1/jobs?limit=200${filter ? `&state=${filter}` : ""}`),
        api("/api/v1/bags"),
      ]);
      if (loading !== mine) return;
      for (const b of bagList.bags) bags.set(b.id, b.name);
      for (const id of [...rows.keys()]) remove(id);
      total = list.total;
      for (const j of list.jobs.slice().reverse()) {
        jobs.set(j.id, j);
        place(j);
      }
      counter.textContent = `${jobs.size} shown of ${total}`;
      empty.hidden = jobs.size > 0;
      const touched = new Set(pending.map((j) => j.id));
      loading = null;
      for (const id of touched) {
        api(`/api/v1/jobs/${encodeURIComponent(id)}`).then(upsert, () => remove(id));
      }
      main.dataset.loaded = "true";
    } catch (e) {
      loading = null;
      clear(tbody);
      flash(`Loading jobs: ${e.message}`, "error");
    }
  }

  const unsubscribe = subscribe(
    (job) => {
      if (loading) {
        pending.push(job);
        return;
      }
      if (!bags.has(job.bag)) {
        api(`/api/v1/bags/${encodeURIComponent(job.bag)}`).then((b) => {
          bags.set(b.id, b.name);
          if (jobs.has(job.id)) place(jobs.get(job.id));
        }, () => {});
      }
      upsert(job);
      if (FINAL.has(job.state)) main.dataset.lastFinal = job.id;
    },
    () => load(),
  );
  load();
  return unsubscribe;
}
