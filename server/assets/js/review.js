// Review in the frame viewer: accept, delete, relabel, adjust and add boxes, mark the frame
// reviewed. Every save names the review revision the view was drawn from; a save over edits
// somebody else made since is refused by the server (409), and the view is drawn again with
// theirs, so nobody's edit is lost. Keys: A accept, X / Delete delete, E edit, N add,
// R mark the frame reviewed, J / K next / previous box, Esc close the form.

import { api } from "./api.js";
import { fmtNum, h } from "./dom.js";

const FIELDS = [
  ["x", "x (m)"],
  ["y", "y (m)"],
  ["z", "z (m)"],
  ["length", "length (m)"],
  ["width", "width (m)"],
  ["height", "height (m)"],
  ["yaw", "heading (°)"],
];

// A new box's size until the reviewer sets one: KITTI's class means.
const SIZES = {
  car: [3.9, 1.6, 1.56],
  truck: [10.0, 2.6, 3.4],
  bus: [11.0, 2.9, 3.3],
  person: [0.8, 0.6, 1.73],
  bicycle: [1.76, 0.6, 1.73],
  motorcycle: [2.0, 0.8, 1.5],
};

/**
 * The review panel of one frame view. `ctx`: { jobId, reload(message), selected, setSelected(i) }.
 * Returns { panel, onKey(e) → handled, placeAt(x, y) } for the viewer's keys and the view from above.
 */
export function reviewPanel(view, ctx) {
  const enc = encodeURIComponent(ctx.jobId);
  const msg = h("p", { class: ctx.messageIsError ? "error" : "muted", id: "review-msg", role: "status" }, ctx.message || "");
  const boxes = view.boxes;
  let form = null;
  // One save at a time: a second one would be made on the same revision and refused.
  let saving = false;

  async function save(edits, done) {
    if (saving) return;
    saving = true;
    msg.textContent = "saving…";
    msg.className = "muted";
    try {
      const r = await api(`/api/v1/jobs/${enc}/review`, { method: "POST", body: { revision: view.review_revision, edits } });
      ctx.reload(`${done} · revision ${r.revision}`);
    } catch (e) {
      if (e.status === 409 && e.code === "stale_revision") {
        ctx.reload(`Not saved: somebody else saved edits since this view was drawn. It now shows theirs; apply yours again. (${e.message})`, true);
      } else {
        msg.textContent = `Not saved: ${e.message}`;
        msg.className = "error";
      }
    } finally {
      saving = false;
    }
  }

  const selected = () => boxes[ctx.selected] || null;
  const accept = (b = selected()) => b && save([{ frame: view.frame, instance: b.instance, action: "accept" }], `box ${b.instance} accepted`);
  const remove = (b = selected()) => b && save([{ frame: view.frame, instance: b.instance, action: "delete" }], `box ${b.instance} deleted`);
  const restore = (b) => save([{ frame: view.frame, instance: b.instance, action: "accept" }], `box ${b.instance} restored`);
  const markReviewed = () => save([{ frame: view.frame, action: "mark_frame_reviewed" }], `frame ${view.frame} marked reviewed`);

  /** The form that edits a box (`b`) or adds one (`b` null). */
  function openForm(b) {
    const adding = !b;
    const init = b || { label: "car", x: 10, y: 0, z: -0.9, length: SIZES.car[0], width: SIZES.car[1], height: SIZES.car[2], yaw: 0 };
    const label = h("input", { id: "edit-label", name: "label", value: init.label, list: "review-labels", size: 10, "aria-label": "class" });
    const inputs = {};
    // Only what the reviewer typed is sent: the fields show rounded values, and a field sent
    // unchanged would move the box by its rounding (and its points with it).
    const touched = new Set();
    for (const [k] of FIELDS) {
      const v = k === "yaw" ? (init.yaw * 180) / Math.PI : init[k];
      inputs[k] = h("input", { id: `edit-${k}`, name: k, type: "number", step: "any", value: Number(v.toFixed(3)), size: 6, oninput: () => touched.add(k) });
    }
    label.addEventListener("change", () => {
      const sz = SIZES[label.value.trim()];
      if (adding && sz) [inputs.length.value, inputs.width.value, inputs.height.value] = sz;
    });
    const track = h("input", { type: "checkbox", id: "edit-whole-track" });
    const submit = h("button", { type: "submit", id: "save-box" }, adding ? "Add box" : "Save");
    const cancel = h("button", { type: "button", id: "cancel-edit" }, "Cancel");
    const f = h(
      "form",
      { class: "box-edit", id: "box-edit", "data-mode": adding ? "add" : "edit", "data-instance": b ? b.instance : "" },
      h("strong", {}, adding ? "New box " : `Box ${b.instance} `),
      h("label", {}, "class ", label),
      FIELDS.map(([k, name]) => h("label", {}, `${name} `, inputs[k])),
      !adding && b.track > 0 && b.source !== "review" ? h("label", { title: "label and size to every box of this track; each keeps its own position and heading" }, track, ` whole track ${b.track}`) : null,
      submit,
      cancel,
      adding ? h("span", { class: "muted" }, " click the view from above to place it") : null,
    );
    f.addEventListener("submit", (e) => {
      e.preventDefault();
      const edit = { frame: view.frame, action: adding ? "add" : "change" };
      if (!adding) edit.instance = b.instance;
      const l = label.value.trim();
      if (adding || l !== b.label) edit.label = l;
      for (const [k] of FIELDS) {
        const raw = Number(inputs[k].value);
        const v = k === "yaw" ? (raw * Math.PI) / 180 : raw;
        if (adding || touched.has(k)) edit[k] = v;
      }
      if (!adding && track.checked) edit.whole_track = true;
      if (!adding && Object.keys(edit).length === 3) {
        msg.textContent = "nothing changed";
        return;
      }
      save([edit], adding ? "box added" : `box ${b.instance} changed`);
    });
    cancel.addEventListener("click", () => closeForm());
    f.addEventListener("keydown", (e) => {
      if (e.key === "Escape") {
        e.preventDefault();
        closeForm();
      }
    });
    closeForm();
    form = { el: f, inputs, adding };
    formSlot.append(f);
    (adding ? label : inputs.x).focus();
  }

  function closeForm() {
    if (form) form.el.remove();
    form = null;
  }

  const formSlot = h("div", { class: "form-slot" });
  const labels = h(
    "datalist",
    { id: "review-labels" },
    Object.keys(SIZES).map((k) => h("option", { value: k })),
  );
  const b = selected();
  const panel = h(
    "section",
    { class: "review", id: "review-panel", "data-revision": view.review_revision, "data-reviewed": view.reviewed ? "1" : "0" },
    h(
      "h3",
      {},
      "Review ",
      h("span", { class: view.reviewed ? "ok" : "muted", id: "frame-reviewed" }, view.reviewed ? "✓ frame reviewed" : "frame not reviewed yet"),
      h("span", { class: "muted" }, ` · revision ${view.review_revision}`),
    ),
    h(
      "div",
      { class: "review-bar" },
      h("button", { id: "accept-box", disabled: !b, title: "the selected box is right (A)", onclick: () => accept() }, "Accept"),
      h("button", { id: "edit-box", disabled: !b, title: "relabel, move, resize or turn the selected box (E)", onclick: () => selected() && openForm(selected()) }, "Edit"),
      h("button", { id: "delete-box", disabled: !b, title: "the selected box is no object (X)", onclick: () => remove() }, "Delete"),
      h("button", { id: "add-box", title: "draw a box the machine missed (N)", onclick: () => openForm(null) }, "Add box"),
      h("button", { id: "mark-reviewed", disabled: view.reviewed, title: "every box of this frame was looked at (R)", onclick: markReviewed }, "Mark frame reviewed"),
      h("span", { class: "muted hint" }, "A accept · E edit · X delete · N add · R reviewed · J K select"),
    ),
    formSlot,
    labels,
    view.deleted.length
      ? h(
          "p",
          { class: "deleted", id: "deleted-boxes" },
          "Deleted: ",
          view.deleted.map((d) => h("span", { class: "chip", "data-instance": d.instance }, `${d.label} #${d.instance} `, h("button", { class: "link restore", onclick: () => restore(d) }, "restore"))),
        )
      : null,
    msg,
  );

  function onKey(e) {
    if (e.repeat || saving) return false;
    const k = e.key;
    if (k === "Escape" && form) closeForm();
    else if (k === "a" || k === "A") accept();
    else if (k === "x" || k === "X" || k === "Delete") remove();
    else if (k === "e" || k === "E") selected() && openForm(selected());
    else if (k === "n" || k === "N") openForm(null);
    else if (k === "r" || k === "R") !view.reviewed && markReviewed();
    else if ((k === "j" || k === "k") && boxes.length) ctx.setSelected((ctx.selected + (k === "j" ? 1 : boxes.length - 1)) % boxes.length);
    else return false;
    return true;
  }

  /** A click from above (m, LiDAR frame) places the box being added. */
  function placeAt(x, y) {
    if (!form || !form.adding) return false;
    form.inputs.x.value = fmtNum(x, 2).replace(/,/g, "");
    form.inputs.y.value = fmtNum(y, 2).replace(/,/g, "");
    return true;
  }

  return { panel, onKey, placeAt };
}
