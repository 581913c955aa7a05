// The run config checked in the browser against the server's own JSON Schema
// (/assets/job_config.schema.json, the file the API checks with), so most mistakes show while
// typing. The server still has the last word: its 422 is shown the same way.

let schemaPromise = null;

export function configSchema() {
  if (!schemaPromise) {
    schemaPromise = fetch("/assets/job_config.schema.json").then((r) => {
      if (!r.ok) throw new Error(`config schema: HTTP ${r.status}`);
      return r.json();
    });
  }
  return schemaPromise;
}

function typeOf(v) {
  if (v === null) return "null";
  if (Array.isArray(v)) return "array";
  if (typeof v === "number") return Number.isInteger(v) ? "integer" : "number";
  return typeof v;
}

function typeMatches(want, v) {
  const t = typeOf(v);
  return want === t || (want === "number" && t === "integer");
}

const esc = (k) => String(k).replace(/~/g, "~0").replace(/\//g, "~1");

/** The first problem of `value` against `schema`: {field: JSON pointer, message}, or null. */
export function validate(schema, value, path = "") {
  const at = path || "/";
  if (schema.type !== undefined) {
    const types = Array.isArray(schema.type) ? schema.type : [schema.type];
    if (!types.some((t) => typeMatches(t, value))) {
      return { field: at, message: `${at}: ${JSON.stringify(value)} is not of type ${types.join(" or ")}` };
    }
  }
  if (schema.enum && !schema.enum.some((e) => e === value)) {
    return { field: at, message: `${at}: ${JSON.stringify(value)} is not one of ${schema.enum.map((e) => JSON.stringify(e)).join(", ")}` };
  }
  if (typeof value === "number") {
    if (schema.minimum !== undefined && value < schema.minimum) return { field: at, message: `${at}: ${value} is less than the minimum of ${schema.minimum}` };
    if (schema.maximum !== undefined && value > schema.maximum) return { field: at, message: `${at}: ${value} is greater than the maximum of ${schema.maximum}` };
    if (schema.exclusiveMinimum !== undefined && value <= schema.exclusiveMinimum) return { field: at, message: `${at}: ${value} must be greater than ${schema.exclusiveMinimum}` };
    if (schema.exclusiveMaximum !== undefined && value >= schema.exclusiveMaximum) return { field: at, message: `${at}: ${value} must be less than ${schema.exclusiveMaximum}` };
    if (schema.multipleOf !== undefined && Math.abs(value / schema.multipleOf - Math.round(value / schema.multipleOf)) > 1e-9) {
      return { field: at, message: `${at}: ${value} is not a multiple of ${schema.multipleOf}` };
    }
  }
  if (Array.isArray(value)) {
    if (schema.minItems !== undefined && value.length < schema.minItems) return { field: at, message: `${at}: needs at least ${schema.minItems} item(s)` };
    if (schema.items) {
      for (let i = 0; i < value.length; i++) {
        const e = validate(schema.items, value[i], `${path}/${i}`);
        if (e) return e;
      }
    }
  }
  if (typeOf(value) === "object") {
    const props = schema.properties || {};
    for (const [k, v] of Object.entries(value)) {
      const p = `${path}/${esc(k)}`;
      if (props[k]) {
        const e = validate(props[k], v, p);
        if (e) return e;
      } else if (schema.additionalProperties === false) {
        return { field: p, message: `unknown field ${p}` };
      } else if (typeof schema.additionalProperties === "object") {
        const e = validate(schema.additionalProperties, v, p);
        if (e) return e;
      }
    }
  }
  return null;
}

/** Parses and checks config text: {value} or {error: {field, message}}. */
export function checkConfig(schema, text) {
  let value;
  try {
    value = text.trim() === "" ? {} : JSON.parse(text);
  } catch (e) {
    return { error: { field: null, message: `not JSON: ${e.message}` } };
  }
  const error = validate(schema, value);
  return error ? { error } : { value };
}

/** Where a JSON pointer's last key stands in the text (for selecting it), or null. */
export function locate(text, pointer) {
  if (!pointer || pointer === "/") return null;
  const parts = pointer.split("/").slice(1).map((p) => p.replace(/~1/g, "/").replace(/~0/g, "~"));
  let from = 0;
  for (const key of parts) {
    const needle = JSON.stringify(key);
    const i = text.indexOf(needle, from);
    if (i < 0) return null;
    from = i;
  }
  const last = JSON.stringify(parts[parts.length - 1]);
  return { start: from, end: from + last.length };
}
