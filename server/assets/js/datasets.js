// Datasets: named sets of succeeded jobs with a train/val split; create one, list them,
// download an export (a streamed .tar) in any of the server's formats.

import { api } from "./api.js";
import { clear, flash, fmtInt, fmtTime, h, shortId } from "./dom.js";

const FORMAT_NOTES = {
  kitti: "KITTI object layout (velodyne, label_2, calib, image_2)",
  openpcdet: "OpenPCDet custom dataset (points .npy, labels .txt, ImageSets)",
  parquet: "the lidarlabel Parquet tables, split",
  mcap: "an MCAP bag with the labels as messages",
};

export function datasetsPage() {
  const main = document.getElementById("app");
  const list = h("div", { id: "datasets" });
  const form = h("form", { id: "new-dataset", class: "step" });
  main.append(h("h1", {}, "Datasets"), list, h("h2", {}, "New dataset"), form);

  async function loadList() {
    let data;
    try {
      data = await api("/api/v1/datasets");
    } catch (e) {
      clear(list).append(
        h("p", { class: e.status === 404 ? "muted" : "error" }, e.status === 404 ? "This server has no datasets API (GET /api/v1/datasets is not routed)." : `Loading datasets: ${e.message}`),
      );
      return false;
    }
    clear(list);
    if (!data.datasets.length) list.append(h("p", { class: "muted empty" }, "No datasets yet: make one from finished jobs below."));
    else {
      list.append(
        h(
          "table",
          { class: "datasets" },
          h("thead", {}, h("tr", {}, ["Name", "Jobs", "Frames", "Train / val", "Split", "Review", "Created", "Download"].map((c) => h("th", {}, c)))),
          h(
            "tbody",
            {},
            data.datasets
              .slice()
              .reverse()
              .map((d) =>
                h(
                  "tr",
                  { "data-dataset-id": d.id },
                  h("td", { class: "name", title: d.id }, d.name, d.degraded ? h("div", { class: "degraded", "data-role": "degraded" }, `Degraded: ${d.degraded}`) : null),
                  h("td", {}, d.jobs.map((j) => [h("a", { href: `#/jobs/${encodeURIComponent(j)}`, title: j }, shortId(j)), " "])),
                  h("td", { class: "num" }, fmtInt(d.frames)),
                  h("td", { class: "num" }, `${fmtInt(d.train_frames)} / ${fmtInt(d.val_frames)}`),
                  h("td", {}, d.split ? `by ${d.split.by}, val ${Math.round(100 * d.split.val_fraction)} %, seed ${d.split.seed}` : "—"),
                  h(
                    "td",
                    { class: "review", "data-frames-left": d.review ? d.review.frames_left : "" },
                    d.review ? `${fmtInt(d.review.frames_reviewed)} of ${fmtInt(d.review.frames)} frames reviewed · ${fmtInt(d.review.reviewed)} boxes reviewed (${fmtInt(d.review.changed)} changed, ${fmtInt(d.review.deleted)} deleted), ${fmtInt(d.review.added)} added` : "—",
                    d.require_review ? h("div", { class: d.review && d.review.frames_left ? "muted" : "ok" }, d.review && d.review.frames_left ? `exports once reviewed: ${fmtInt(d.review.frames_left)} frames left` : "fully reviewed") : null,
                  ),
                  h("td", { class: "time" }, fmtTime(d.created_at)),
                  h(
                    "td",
                    { class: "downloads" },
                    (d.formats || Object.keys(FORMAT_NOTES)).map((f) => [
                      h("a", { class: "button small", href: `/api/v1/datasets/${encodeURIComponent(d.id)}/export?format=${encodeURIComponent(f)}`, download: "", title: FORMAT_NOTES[f] || f, "data-format": f }, f),
                      " ",
                    ]),
                  ),
                ),
              ),
          ),
        ),
      );
    }
    list.dataset.loaded = "true";
    return true;
  }

  async function buildForm() {
    let jobs = [];
    let bags = new Map();
    try {
      const [j, b] = await Promise.all([api("/api/v1/jobs?state=succeeded&limit=500"), api("/api/v1/bags")]);
      jobs = j.jobs;
      bags = new Map(b.bags.map((x) => [x.id, x.name]));
    } catch (e) {
      flash(`Loading jobs: ${e.message}`, "error");
    }
    const name = h("input", { id: "dataset-name", required: true, maxlength: 200, placeholder: "e.g. kitti-dev-v1" });
    const by = h("select", { id: "split-by" }, h("option", { value: "frame" }, "single frames"), h("option", { value: "job" }, "whole jobs"));
    const val = h("input", { id: "split-val", type: "number", min: 0, max: 100, step: 1, value: 20 });
    const seed = h("input", { id: "split-seed", type: "number", min: 0, step: 1, value: 0 });
    const requireReview = h("input", { id: "require-review", type: "checkbox" });
    const checks = jobs.map((j) =>
      h(
        "label",
        { class: "job-check" },
        h("input", { type: "checkbox", value: j.id, "data-job-id": j.id }),
        " ",
        h("span", { class: "mono" }, shortId(j.id)),
        " ",
        bags.get(j.bag) || shortId(j.bag),
        h("span", { class: "muted" }, ` · ${fmtInt(j.results ? j.results.frames : j.progress.frames_total)} frames · ${fmtInt(j.results ? j.results.objects : null)} objects · ${fmtTime(j.finished_at)}`),
      ),
    );
    const status = h("p", { class: "status", id: "dataset-status" });
    clear(form).append(
      h("label", { class: "row" }, "Name ", name),
      h("fieldset", {}, h("legend", {}, "Succeeded jobs"), checks.length ? checks : h("p", { class: "muted" }, "No succeeded jobs yet.")),
      h("fieldset", {}, h("legend", {}, "Train / val split"), h("label", { class: "row" }, "split ", by), h("label", { class: "row" }, "val share (%) ", val), h("label", { class: "row" }, "seed ", seed)),
      h("label", { class: "row", title: "exports are refused until every frame of its jobs is marked reviewed" }, requireReview, " export only once every frame is reviewed"),
      h("button", { class: "primary", type: "submit", id: "create-dataset" }, "Create dataset"),
      status,
    );
    form.onsubmit = async (e) => {
      e.preventDefault();
      const ids = checks.map((c) => c.querySelector("input")).filter((i) => i.checked).map((i) => i.value);
      const req = {
        name: name.value.trim(),
        jobs: ids,
        split: { by: by.value, val_fraction: Number(val.value) / 100, seed: Number(seed.value) },
        require_review: requireReview.checked,
      };
      if (!req.name) return (status.textContent = "Give the dataset a name.");
      if (!ids.length) return (status.textContent = "Choose at least one succeeded job.");
      status.textContent = "Creating…";
      try {
        const d = await api("/api/v1/datasets", { method: "POST", body: req });
        status.textContent = `Created ${d.name} (${fmtInt(d.frames)} frames).`;
        loadList();
      } catch (err) {
        status.textContent = `Refused: ${err.message}`;
      }
    };
  }

  loadList().then((ok) => (ok ? buildForm() : clear(form).append(h("p", { class: "muted" }, "Datasets cannot be made on this server."))));
}
