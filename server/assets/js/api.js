// The HTTP API, the upload with progress and the one shared event stream.
//
// API tokens: when the server answers 401 the page asks for a token, keeps it in
// sessionStorage (this tab only, gone when it closes) and sends it as `Authorization: Bearer`
// on every request. There are no cookies, so no other page can make a request that carries it.

import { flash, h } from "./dom.js";

const TOKEN_KEY = "lidarlabel.token";

/** The API token of this tab, or null. */
export function token() {
  try {
    return sessionStorage.getItem(TOKEN_KEY);
  } catch {
    return null;
  }
}

function authHeaders(headers = {}) {
  const t = token();
  if (t) headers.authorization = `Bearer ${t}`;
  return headers;
}

let asking = null;

/**
 * Shows the token form (once, however many requests were refused) and resolves when a token
 * has been entered.
 */
export function askToken(message) {
  if (asking) return asking;
  asking = new Promise((resolve) => {
    const input = h("input", { type: "password", id: "token-input", name: "token", autocomplete: "off", spellcheck: "false", placeholder: "llt_…", required: true });
    const form = h(
      "form",
      { id: "token-form", class: "token-form" },
      h("label", { for: "token-input" }, "API token "),
      input,
      " ",
      h("button", { type: "submit", class: "button" }, "Use token"),
      h("p", { class: "muted" }, message || "This server needs an API token (lidarlabel token create). It is kept in this tab only."),
    );
    form.addEventListener("submit", (e) => {
      e.preventDefault();
      const t = input.value.trim();
      if (!t) return;
      try {
        sessionStorage.setItem(TOKEN_KEY, t);
      } catch {
        /* storage disabled: the token lives until the page reloads */
      }
      form.remove();
      asking = null;
      reconnect();
      resolve(t);
    });
    document.body.insertBefore(form, document.getElementById("app"));
    input.focus();
  });
  return asking;
}

export class ApiError extends Error {
  constructor(status, code, message, field) {
    super(message);
    this.status = status;
    this.code = code;
    this.field = field || null;
  }
}

async function errorOf(resp) {
  let body = null;
  try {
    body = await resp.json();
  } catch {
    /* not JSON */
  }
  const e = body && body.error;
  if (e) return new ApiError(resp.status, e.code, e.message, e.field);
  return new ApiError(resp.status, "http", `${resp.status} ${resp.statusText || ""}`.trim());
}

/** JSON request; throws ApiError with the server's code, message and field. */
export async function api(path, { method = "GET", body, signal } = {}) {
  const opts = { method, signal, headers: {} };
  if (body !== undefined) {
    opts.headers["content-type"] = "application/json";
    opts.body = typeof body === "string" ? body : JSON.stringify(body);
  }
  let resp = await fetch(path, { ...opts, headers: authHeaders({ ...opts.headers }) });
  // No token, or a revoked one: ask, then send the same request again.
  while (resp.status === 401) {
    const e = await errorOf(resp);
    await askToken(token() ? `The token was refused (${e.message}). Enter another.` : null);
    resp = await fetch(path, { ...opts, headers: authHeaders({ ...opts.headers }) });
  }
  if (!resp.ok) throw await errorOf(resp);
  if (resp.status === 204) return null;
  return resp.json();
}

/**
 * Uploads a bag (a File or Blob) as a multipart form; `onProgress(sent, total)` follows the
 * bytes. fetch() cannot report upload progress, XMLHttpRequest can.
 */
export function uploadBag(blob, name, onProgress) {
  const xhr = new XMLHttpRequest();
  const done = new Promise((resolve, reject) => {
    xhr.upload.addEventListener("progress", (e) => {
      if (e.lengthComputable) onProgress(e.loaded, e.total);
    });
    xhr.addEventListener("load", () => {
      let body = null;
      try {
        body = JSON.parse(xhr.responseText);
      } catch {
        /* not JSON */
      }
      if (xhr.status === 200 || xhr.status === 201) resolve({ bag: body, existed: xhr.status === 200 });
      else if (xhr.status === 401) {
        askToken();
        reject(new ApiError(401, "unauthorized", "this server needs an API token: enter one above, then upload again"));
      }
      else if (body && body.error) reject(new ApiError(xhr.status, body.error.code, body.error.message, body.error.field));
      else reject(new ApiError(xhr.status, "http", `upload failed: HTTP ${xhr.status}`));
    });
    xhr.addEventListener("error", () => reject(new ApiError(0, "network", "upload failed: the connection was lost")));
    xhr.addEventListener("abort", () => reject(new ApiError(0, "aborted", "upload canceled")));
  });
  const form = new FormData();
  form.append("file", blob, name);
  xhr.open("POST", `/api/v1/bags?name=${encodeURIComponent(name)}`);
  for (const [k, v] of Object.entries(authHeaders())) xhr.setRequestHeader(k, v);
  xhr.send(form);
  return { done, abort: () => xhr.abort() };
}

// ---------------------------------------------------------------- events

const listeners = new Set();
const openListeners = new Set();
let source = null;

function setLive(state, text) {
  const el = document.getElementById("live");
  if (!el) return;
  el.dataset.state = state;
  el.textContent = text;
}

/**
 * The event stream over fetch(), which can send the token (EventSource cannot send headers).
 * Same surface as the EventSource the rest of this module uses: readyState, close(),
 * addEventListener for "open", "error" and named events; reconnects after a second.
 */
class TokenEventSource extends EventTarget {
  constructor(url) {
    super();
    this.url = url;
    this.readyState = EventSource.CONNECTING;
    this.ctrl = new AbortController();
    this.run();
  }
  close() {
    this.readyState = EventSource.CLOSED;
    this.ctrl.abort();
  }
  async run() {
    while (this.readyState !== EventSource.CLOSED) {
      try {
        const resp = await fetch(this.url, { headers: authHeaders({ accept: "text/event-stream" }), signal: this.ctrl.signal });
        if (resp.status === 401) {
          this.dispatchEvent(new Event("error"));
          await askToken();
          continue;
        }
        if (!resp.ok || !resp.body) throw new Error(`HTTP ${resp.status}`);
        this.readyState = EventSource.OPEN;
        this.dispatchEvent(new Event("open"));
        const reader = resp.body.pipeThrough(new TextDecoderStream()).getReader();
        let buf = "";
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          buf += value.replace(/\r\n?/g, "\n");
          let end;
          while ((end = buf.indexOf("\n\n")) >= 0) {
            this.dispatch(buf.slice(0, end));
            buf = buf.slice(end + 2);
          }
        }
      } catch {
        /* aborted or lost: retried below unless closed */
      }
      if (this.readyState === EventSource.CLOSED) return;
      this.readyState = EventSource.CONNECTING;
      this.dispatchEvent(new Event("error"));
      await new Promise((r) => setTimeout(r, 1000));
    }
  }
  dispatch(block) {
    let type = "message";
    const data = [];
    for (const line of block.split("\n")) {
      if (line.startsWith(":")) continue;
      const i = line.indexOf(":");
      const field = i < 0 ? line : line.slice(0, i);
      const value = i < 0 ? "" : line.slice(i + 1).replace(/^ /, "");
      if (field === "event") type = value;
      else if (field === "data") data.push(value);
    }
    if (data.length) this.dispatchEvent(new MessageEvent(type, { data: data.join("\n") }));
  }
}

/** A new token: the stream starts again with it. */
function reconnect() {
  if (!source) return;
  source.close();
  source = null;
  connect();
}

function connect() {
  if (source) return;
  // Without a token the browser's own EventSource; with one, the fetch() stream that sends it.
  // A 401 on the plain EventSource (tokens required, none entered yet) closes it: the first
  // refused API call asks for a token and reconnect() starts the stream with it.
  source = token() ? new TokenEventSource("/api/v1/events") : new EventSource("/api/v1/events");
  source.addEventListener("open", () => {
    setLive("open", "live");
    // After a reconnect anything may have changed: pages reload what they show.
    for (const f of openListeners) f();
  });
  // A closed EventSource does not come back: here, a 401 before a token was entered.
  source.addEventListener("error", (e) => setLive("closed", e.target.readyState === EventSource.CLOSED ? "stream refused" : "reconnecting…"));
  source.addEventListener("job", (e) => {
    let job;
    try {
      job = JSON.parse(e.data);
    } catch {
      return;
    }
    for (const f of listeners) f(job);
  });
}

/** Calls `onJob(job)` at every job change; `onOpen()` whenever the stream (re)connects. */
export function subscribe(onJob, onOpen) {
  connect();
  listeners.add(onJob);
  if (onOpen) openListeners.add(onOpen);
  return () => {
    listeners.delete(onJob);
    if (onOpen) openListeners.delete(onOpen);
  };
}

export function streamIsOpen() {
  return source !== null && source.readyState === EventSource.OPEN;
}

export const FINAL = new Set(["succeeded", "failed", "canceled"]);

// ---------------------------------------------------------------- images and downloads

/**
 * Sets an image's source; with a token the image is fetched with it and shown as a data: URL
 * (an <img> cannot send headers, and the page's CSP allows data: images).
 */
export function loadImage(img, url) {
  if (!token()) {
    img.src = url;
    return;
  }
  fetch(url, { headers: authHeaders() })
    .then((r) => (r.ok ? r.blob() : Promise.reject(new Error(`HTTP ${r.status}`))))
    .then(
      (blob) =>
        new Promise((resolve, reject) => {
          const fr = new FileReader();
          fr.onload = () => resolve(fr.result);
          fr.onerror = () => reject(fr.error);
          fr.readAsDataURL(blob);
        }),
    )
    .then(
      (src) => (img.src = src),
      () => img.dispatchEvent(new Event("error")),
    );
}

// Download links of the API (<a href="/api/..." download>) cannot send headers either: with a
// token, a click fetches the file with it and saves it from memory. Without one, a refused
// download (a dataset whose bag went since the page was drawn: 409) would be saved as the
// file, so the click asks first: once the status line is in, a refusal is shown, and a 200
// is dropped and downloaded natively (streamed to disk, however large).
document.addEventListener("click", async (e) => {
  const a = e.target instanceof Element ? e.target.closest("a[download]") : null;
  if (!a || e.defaultPrevented || a.dataset.checked === "1") return;
  const url = new URL(a.href, location.href);
  if (url.origin !== location.origin || !url.pathname.startsWith("/api/")) return;
  e.preventDefault();
  if (!token()) {
    const ctl = new AbortController();
    let resp;
    try {
      resp = await fetch(url, { signal: ctl.signal });
    } catch (err) {
      flash(`Download failed: ${err.message}`, "error");
      return;
    }
    if (!resp.ok) {
      const body = await resp.json().catch(() => null);
      flash(`Download failed: ${(body && body.error && body.error.message) || resp.statusText || resp.status}`, "error");
      return;
    }
    ctl.abort();
    const again = h("a", { href: url.href, download: a.getAttribute("download") || "", "data-checked": "1" });
    document.body.append(again);
    again.click();
    again.remove();
    return;
  }
  const resp = await fetch(url, { headers: authHeaders() });
  if (!resp.ok) {
    if (resp.status === 401) askToken();
    // The server's reason, shown; never saved as the file.
    const body = await resp.json().catch(() => null);
    flash(`Download failed: ${(body && body.error && body.error.message) || resp.statusText || resp.status}`, "error");
    return;
  }
  const cd = resp.headers.get("content-disposition") || "";
  const m = cd.match(/filename="([^"]+)"/);
  const blobUrl = URL.createObjectURL(await resp.blob());
  const save = h("a", { href: blobUrl, download: m ? m[1] : url.pathname.split("/").pop() });
  document.body.append(save);
  save.click();
  save.remove();
  setTimeout(() => URL.revokeObjectURL(blobUrl), 60000);
});
