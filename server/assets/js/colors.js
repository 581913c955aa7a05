// One colour per class, the same on every page: the detector's classes get fixed,
// well-separated colours, any other name a stable hue from its hash.

const FIXED = {
  car: "#3b9dff",
  truck: "#ff9f1c",
  bus: "#ffd60a",
  person: "#ff4d6d",
  bicycle: "#2ee6a6",
  motorcycle: "#c77dff",
};

export const UNLABELLED = "rgba(235, 235, 235, 0.28)";
export const UNLABELLED_BEV = "rgba(150, 160, 175, 0.55)";

export function classColor(name) {
  if (FIXED[name]) return FIXED[name];
  let hash = 0;
  for (const ch of String(name)) hash = (hash * 31 + ch.codePointAt(0)) >>> 0;
  return `hsl(${hash % 360}, 75%, 62%)`;
}

/** One colour per track: hues a golden angle apart, so that tracks with near ids differ. */
export function trackColor(track) {
  return `hsl(${Math.round((track * 137.508) % 360)}, 80%, 60%)`;
}
