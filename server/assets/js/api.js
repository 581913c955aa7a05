// The HTTP API, the upload with progress and the one shared event stream.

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
  const resp = await fetch(path, opts);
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
      else if (body && body.error) reject(new ApiError(xhr.status, body.error.code, body.error.message, body.error.field));
      else reject(new ApiError(xhr.status, "http", `upload failed: HTTP ${xhr.status}`));
    });
    xhr.addEventListener("error", () => reject(new ApiError(0, "network", "upload failed: the connection was lost")));
    xhr.addEventListener("abort", () => reject(new ApiError(0, "aborted", "upload canceled")));
  });
  const form = new FormData();
  form.append("file", blob, name);
  xhr.open("POST", `/api/v1/bags?name=${encodeURIComponent(name)}`);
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

function connect() {
  if (source) return;
  source = new EventSource("/api/v1/events");
  source.addEventListener("open", () => {
    setLive("open", "live");
    // After a reconnect anything may have changed: pages reload what they show.
    for (const f of openListeners) f();
  });
  source.addEventListener("error", () => setLive("closed", "reconnecting…"));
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
