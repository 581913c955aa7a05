// Upload: drop or pick a bag (a .mcap, an archive, or a rosbag2 folder, packed into a tar
// here), upload it with a progress bar, choose a config preset or edit the JSON (checked
// against the server's schema while typing; the server's 422 shows at the same place),
// start the job.

import { api, uploadBag } from "./api.js";
import { append, clear, flash, fmtBytes, fmtInt, fmtSeconds, fmtTime, h } from "./dom.js";
import { checkConfig, configSchema, locate, validate } from "./schema.js";

export const PRESETS = [
  { id: "defaults", name: "Defaults", config: {} },
  { id: "kmeans", name: "The paper: k-means, k = 2", config: { denoise: { method: "kmeans" } } },
  { id: "paper", name: "The paper with its large-box filter (0.25)", config: { denoise: { method: "kmeans" }, detector: { max_box_area_fraction: 0.25 } } },
  { id: "none", name: "No denoising", config: { denoise: { method: "none" } } },
  { id: "cluster", name: "Ground removal + clustering", config: { denoise: { method: "cluster" } } },
  { id: "strict", name: "Confident detections only (score > 0.5)", config: { detector: { score_threshold: 0.5 } } },
];

// ---------------------------------------------------------------- tar of a folder

const enc = new TextEncoder();

function octal(n, width) {
  return n.toString(8).padStart(width - 1, "0") + "\0";
}

function tarHeader(path, size, mtime) {
  const b = new Uint8Array(512);
  let name = enc.encode(path);
  let prefix = new Uint8Array(0);
  if (name.length > 100) {
    // ustar: split at a '/' into prefix (155) and name (100).
    const bytes = name;
    let cut = -1;
    for (let i = bytes.length - 101; i < bytes.length && i <= 155; i++) if (i >= 0 && bytes[i] === 0x2f) { cut = i; break; }
    if (cut < 0) throw new Error(`path too long for a tar: ${path}`);
    prefix = bytes.slice(0, cut);
    name = bytes.slice(cut + 1);
  }
  const put = (off, bytes) => b.set(bytes, off);
  put(0, name);
  put(100, enc.encode("0000644\0"));
  put(108, enc.encode("0000000\0"));
  put(116, enc.encode("0000000\0"));
  if (size < 8 ** 11) put(124, enc.encode(octal(size, 12)));
  else {
    // GNU base-256 for files of 8 GiB and more.
    b[124] = 0x80;
    let v = BigInt(size);
    for (let i = 135; i > 124; i--) {
      b[i] = Number(v & 0xffn);
      v >>= 8n;
    }
  }
  put(136, enc.encode(octal(Math.floor(mtime / 1000), 12)));
  put(148, enc.encode("        "));
  b[156] = 0x30; // regular file
  put(257, enc.encode("ustar\0"));
  put(263, enc.encode("00"));
  put(345, prefix);
  let sum = 0;
  for (const x of b) sum += x;
  put(148, enc.encode(sum.toString(8).padStart(6, "0") + "\0 "));
  return b;
}

/** An uncompressed tar of [{path, file}] as a Blob: the files are not read into memory. */
export function tarOf(entries) {
  const parts = [];
  for (const { path, file } of entries) {
    parts.push(tarHeader(path, file.size, file.lastModified || Date.now()), file);
    const pad = (512 - (file.size % 512)) % 512;
    if (pad) parts.push(new Uint8Array(pad));
  }
  parts.push(new Uint8Array(1024));
  return new Blob(parts, { type: "application/x-tar" });
}

/** A picked or dropped selection as one uploadable blob and a name. */
function asBag(entries) {
  if (entries.length === 1 && !entries[0].path.includes("/")) {
    return { blob: entries[0].file, name: entries[0].file.name };
  }
  const top = entries[0].path.split("/")[0];
  const oneFolder = entries.every((e) => e.path.includes("/") && e.path.split("/")[0] === top);
  const name = oneFolder ? top : "bag";
  return { blob: tarOf(entries), name: `${name}.tar` };
}

async function entriesOfDrop(items) {
  const out = [];
  const walk = async (entry, prefix) => {
    if (entry.isFile) {
      const file = await new Promise((res, rej) => entry.file(res, rej));
      out.push({ path: prefix + entry.name, file });
    } else if (entry.isDirectory) {
      const reader = entry.createReader();
      for (;;) {
        const batch = await new Promise((res, rej) => reader.readEntries(res, rej));
        if (!batch.length) break;
        for (const e of batch) await walk(e, `${prefix}${entry.name}/`);
      }
    }
  };
  const roots = [...items].map((i) => i.webkitGetAsEntry && i.webkitGetAsEntry()).filter(Boolean);
  for (const r of roots) await walk(r, "");
  return out;
}

// ---------------------------------------------------------------- the page

export function bagCard(bag, { onUse } = {}) {
  const topics = h(
    "table",
    { class: "topics" },
    h("thead", {}, h("tr", {}, h("th", {}, "topic"), h("th", {}, "type"), h("th", { class: "num" }, "messages"))),
    h("tbody", {}, bag.topics.map((t) => h("tr", {}, h("td", { class: "topic", "data-role": "topic" }, t.name), h("td", { class: "type" }, t.type), h("td", { class: "num" }, fmtInt(t.count))))),
  );
  return h(
    "div",
    { class: "bag-card", "data-bag-id": bag.id },
    h(
      "div",
      { class: "bag-head" },
      h("strong", { class: "bag-name" }, bag.name),
      h("span", { class: "muted" }, ` ${fmtBytes(bag.size_bytes)} · ${bag.format} · ${bag.duration_s === null ? "—" : fmtSeconds(bag.duration_s)} · ${bag.topics.length} topics · ${fmtTime(bag.created_at)}`),
      onUse ? h("button", { class: "small", "data-action": "use", onclick: () => onUse(bag) }, "Use this bag") : null,
    ),
    h("details", {}, h("summary", {}, "Topics"), topics),
  );
}

export function uploadPage() {
  const main = document.getElementById("app");
  let chosen = null; // the bag to label
  let schema = null;
  let upload = null;

  // --- 1. the bag
  const fileInput = h("input", { type: "file", id: "bag-file", accept: ".mcap,.bag,.db3,.tar,.gz,.tgz,.zip", hidden: true });
  const dirInput = h("input", { type: "file", id: "bag-dir", webkitdirectory: true, hidden: true });
  const drop = h(
    "div",
    { class: "drop", id: "drop", tabindex: 0 },
    h("p", { class: "drop-title" }, "Drop a bag here"),
    h("p", { class: "muted" }, "a bare .mcap, ROS 1 .bag or .db3, a rosbag2 folder, or the folder as .tar, .tar.gz or .zip"),
    h(
      "p",
      {},
      h("button", { type: "button", onclick: () => fileInput.click() }, "Choose a file"),
      " ",
      h("button", { type: "button", onclick: () => dirInput.click() }, "Choose a folder"),
    ),
  );
  const barFill = h("div", { class: "fill" });
  const barText = h("span", { class: "bar-text" });
  const bar = h("div", { class: "bar", id: "upload-progress", role: "progressbar", "aria-valuemin": 0, "aria-valuemax": 100, "aria-valuenow": 0, hidden: true }, barFill, barText);
  const uploadStatus = h("p", { class: "status", id: "upload-status" });
  const chosenBox = h("div", { id: "chosen-bag" });

  function setBar(pct, text) {
    bar.hidden = false;
    bar.setAttribute("aria-valuenow", String(Math.round(pct * 10) / 10));
    barFill.style.width = `${pct}%`;
    barText.textContent = text;
  }

  function choose(bag, how) {
    chosen = bag;
    clear(chosenBox).append(h("h3", {}, "Bag to label"), bagCard(bag));
    uploadStatus.textContent = how;
    updateSubmit();
  }

  async function send(entries) {
    if (!entries.length) return;
    if (upload) upload.abort();
    let bag;
    try {
      bag = asBag(entries);
    } catch (e) {
      uploadStatus.textContent = e.message;
      return;
    }
    const started = performance.now();
    setBar(0, `0 of ${fmtBytes(bag.blob.size)}`);
    uploadStatus.textContent = `Uploading ${bag.name}…`;
    bar.dataset.state = "uploading";
    upload = uploadBag(bag.blob, bag.name, (sent, total) => {
      const secs = (performance.now() - started) / 1000;
      setBar((100 * sent) / total, `${fmtBytes(sent)} of ${fmtBytes(total)} · ${fmtBytes(sent / Math.max(secs, 1e-3))}/s`);
    });
    try {
      const { bag: stored, existed } = await upload.done;
      setBar(100, `${fmtBytes(bag.blob.size)} uploaded`);
      bar.dataset.state = "done";
      choose(stored, existed ? `This bag was already stored as “${stored.name}”; using it.` : `Uploaded and stored as ${stored.id}.`);
      refreshBags();
    } catch (e) {
      bar.dataset.state = "failed";
      uploadStatus.textContent = `Upload refused: ${e.message}`;
    } finally {
      upload = null;
    }
  }

  fileInput.addEventListener("change", () => send([...fileInput.files].map((f) => ({ path: f.name, file: f }))));
  dirInput.addEventListener("change", () => send([...dirInput.files].map((f) => ({ path: f.webkitRelativePath || f.name, file: f }))));
  drop.addEventListener("dragover", (e) => {
    e.preventDefault();
    drop.classList.add("over");
  });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", async (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    // Folders come as entries; plain files (and drops without entries) as files.
    const items = e.dataTransfer.items;
    let entries = items && items.length && items[0].webkitGetAsEntry ? await entriesOfDrop(items) : [];
    if (!entries.length) entries = [...e.dataTransfer.files].map((f) => ({ path: f.name, file: f }));
    send(entries);
  });

  // --- 2. the config
  const preset = h(
    "select",
    { id: "preset", "aria-label": "config preset" },
    PRESETS.map((p) => h("option", { value: p.id }, p.name)),
    h("option", { value: "custom" }, "Custom (edited)"),
  );
  const editor = h("textarea", { id: "config", spellcheck: "false", rows: 10, "aria-describedby": "config-error" });
  const fieldError = h("div", { id: "config-error", class: "field-error", role: "alert" });
  const submit = h("button", { id: "start-job", class: "primary", disabled: true }, "Start job");
  const submitStatus = h("p", { class: "status", id: "submit-status" });

  const setText = (cfg) => {
    editor.value = JSON.stringify(cfg, null, 2);
  };
  setText(PRESETS[0].config);
  preset.addEventListener("change", () => {
    const p = PRESETS.find((x) => x.id === preset.value);
    if (p) setText(p.config);
    check();
  });

  function showError(err, origin) {
    clear(fieldError);
    fieldError.dataset.origin = origin || "";
    fieldError.dataset.field = err ? err.field || "" : "";
    editor.classList.toggle("invalid", !!err);
    if (!err) {
      fieldError.append(h("span", { class: "ok" }, "✓ valid config"));
      return;
    }
    // Messages name the field first ("/denoise/k: ..."): show it once, as code.
    const prefix = `${err.field}: `;
    const message = err.field && err.message.startsWith(prefix) ? err.message.slice(prefix.length) : err.message;
    append(fieldError, [
      err.field ? h("code", { class: "pointer" }, err.field) : null,
      err.field ? " " : null,
      h("span", { class: "message" }, message),
      origin === "server" ? h("span", { class: "muted" }, " (refused by the server)") : null,
    ]);
  }

  let current = { value: {} };
  function check() {
    if (!schema) return;
    current = checkConfig(schema, editor.value);
    showError(current.error || null, "browser");
    const same = PRESETS.find((p) => current.value && JSON.stringify(p.config) === JSON.stringify(current.value) && preset.querySelector(`option[value="${p.id}"]`));
    preset.value = same ? same.id : "custom";
    updateSubmit();
  }
  function updateSubmit() {
    submit.disabled = !chosen || !schema || !!current.error;
    submit.title = !chosen ? "choose or upload a bag first" : current.error ? "fix the config first" : "";
  }
  let timer = null;
  editor.addEventListener("input", () => {
    clearTimeout(timer);
    timer = setTimeout(check, 150);
  });
  configSchema().then(
    (sc) => {
      schema = sc;
      // Only presets this server accepts; the defaults named after the schema's.
      for (const p of PRESETS) {
        const opt = preset.querySelector(`option[value="${p.id}"]`);
        if (validate(sc, p.config)) opt.remove();
      }
      const method = sc.properties?.denoise?.properties?.method?.default;
      if (method) preset.querySelector('option[value="defaults"]').textContent = `Defaults (denoising: ${method})`;
      check();
    },
    (e) => flash(e.message, "error"),
  );

  const partsInput = h("input", { type: "number", id: "parts", min: "1", max: "64", step: "1", value: "1" });

  submit.addEventListener("click", async () => {
    check();
    if (submit.disabled) return;
    submit.disabled = true;
    submitStatus.textContent = "Starting…";
    try {
      // The text as typed, so the server judges exactly what the user wrote.
      const parts = Math.max(1, Math.min(64, Math.round(Number(partsInput.value) || 1)));
      const body = `{"bag": ${JSON.stringify(chosen.id)}, "parts": ${parts}, "config": ${editor.value.trim() || "{}"}}`;
      const job = await api("/api/v1/jobs", { method: "POST", body });
      submitStatus.textContent = `Job ${job.id} queued.`;
      location.hash = `#/jobs?new=${encodeURIComponent(job.id)}`;
    } catch (e) {
      submitStatus.textContent = "";
      if (e.status === 422) {
        showError({ field: e.field, message: e.message }, "server");
        const where = locate(editor.value, e.field);
        if (where) {
          editor.focus();
          editor.setSelectionRange(where.start, where.end);
        }
      } else {
        submitStatus.textContent = `Refused: ${e.message}`;
      }
      updateSubmit();
    }
  });

  // --- 3. stored bags
  const bagList = h("div", { id: "bags" });
  async function refreshBags() {
    try {
      const { bags } = await api("/api/v1/bags");
      clear(bagList);
      if (!bags.length) bagList.append(h("p", { class: "muted" }, "No bags stored yet."));
      for (const b of bags.slice().reverse()) bagList.append(bagCard(b, { onUse: (bag) => choose(bag, `Using the stored bag “${bag.name}”.`) }));
      bagList.dataset.loaded = "true";
    } catch (e) {
      flash(`Loading bags: ${e.message}`, "error");
    }
  }
  refreshBags();

  main.append(
    h("h1", {}, "New job"),
    h("section", { class: "step" }, h("h2", {}, "1. The bag"), drop, fileInput, dirInput, bar, uploadStatus, chosenBox),
    h(
      "section",
      { class: "step" },
      h("h2", {}, "2. The config"),
      h("label", { class: "row" }, "Preset ", preset),
      h("div", { class: "editor" }, h("label", { for: "config", class: "muted" }, "Config JSON (every field optional; see schemas/job_config.schema.json)"), editor, fieldError),
    ),
    h(
      "section",
      { class: "step" },
      h("h2", {}, "3. Start"),
      h("label", { class: "row", title: "Cut the bag into this many parts, labelled by as many workers at once and assembled into one dataset" }, "Parts ", partsInput),
      submit,
      submitStatus,
    ),
    h("section", { class: "step" }, h("h2", {}, "Stored bags"), bagList),
  );
  return () => {
    if (upload) upload.abort();
  };
}
