// The dashboard: a hash router over five pages. Each page is a function that fills the main
// element and returns a cleanup function (event subscriptions, key handlers).

import { subscribe } from "./api.js";
import { clear, h } from "./dom.js";
import { jobsPage } from "./jobs.js";
import { uploadPage } from "./upload.js";
import { jobPage } from "./job.js";
import { framePage } from "./frame.js";
import { datasetsPage } from "./datasets.js";

const routes = [
  [/^#?\/?$/, () => (location.hash = "#/jobs")],
  [/^#\/jobs$/, (m, q) => jobsPage(q)],
  [/^#\/upload$/, () => uploadPage()],
  [/^#\/jobs\/([^/]+)$/, (m) => jobPage(decodeURIComponent(m[1]))],
  [/^#\/jobs\/([^/]+)\/frames\/(\d+)$/, (m) => framePage(decodeURIComponent(m[1]), Number(m[2]))],
  [/^#\/datasets$/, () => datasetsPage()],
];

let cleanup = null;

function route() {
  const [path, query] = (location.hash || "#/").split("?");
  const q = new URLSearchParams(query || "");
  if (cleanup) {
    try {
      cleanup();
    } catch (e) {
      console.error(e);
    }
    cleanup = null;
  }
  const main = clear(document.getElementById("app"));
  const page = path.split("/")[1] || "jobs";
  for (const a of document.querySelectorAll("nav a")) {
    a.classList.toggle("active", a.dataset.nav === page || (page === "jobs" && a.dataset.nav === "jobs"));
  }
  for (const [re, render] of routes) {
    const m = path.match(re);
    if (m) {
      try {
        const r = render(m, q);
        if (typeof r === "function") cleanup = r;
      } catch (e) {
        console.error(e);
        main.append(h("p", { class: "error" }, `This page failed: ${e.message}`));
      }
      return;
    }
  }
  main.append(h("h1", {}, "Not found"), h("p", {}, "No page at ", h("code", {}, path), ". ", h("a", { href: "#/jobs" }, "Jobs")));
}

// One event stream for the whole app; the header shows whether it is live.
subscribe(() => {});
window.addEventListener("hashchange", route);
route();
