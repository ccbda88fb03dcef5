// The API reference at /docs, rendered here from /openapi.json: the panel serves it without the
// network (Swagger UI and ReDoc would load from a CDN, blank on an offline robot cell) and under
// the page's own Content-Security-Policy (no inline script, no eval, nothing from elsewhere).
"use strict";

const $ = (id) => document.getElementById(id);
const METHODS = ["get", "put", "post", "delete", "patch", "head", "options"];

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) if (k === "class") e.className = v; else e.setAttribute(k, v);
  for (const c of children) if (c != null) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}
// An example scrolls in its own box: focusable, and named after what it shows, a name of its own
// (a region's name tells it from the others).
const example = (label, text) => el("pre", { class: "json", tabindex: "0", role: "region", "aria-label": label }, text);
const pretty = (label, x) => example(label, JSON.stringify(x, null, 2));
const refName = (ref) => ref.split("/").pop();

// A schema in one line: a $ref names the schema (a link to it below), arrays say what they hold.
function schemaLabel(s) {
  if (!s) return "-";
  if (s.$ref) return el("a", { href: `#schema-${refName(s.$ref)}` }, refName(s.$ref));
  const alt = s.anyOf || s.oneOf;
  if (alt) { const span = el("span"); alt.forEach((a, i) => { if (i) span.append(" | "); span.append(schemaLabel(a)); }); return span; }
  if (s.type === "array") { const span = el("span", {}, "array of "); span.append(schemaLabel(s.items)); return span; }
  return s.type || (s.enum ? `one of ${s.enum.join(", ")}` : "object");
}

function operation(path, method, op) {
  const id = `op-${method}-${path.replace(/[^\w]+/g, "-")}`;
  const body = el("div", { class: "op-body" });
  if (op.description) body.append(el("p", {}, op.description));
  if (op.security) body.append(el("p", { class: "note" }, "needs: Authorization: Bearer <token>"));
  if (op.parameters && op.parameters.length) {
    body.append(el("h3", {}, "parameters"), el("ul", {}, ...op.parameters.map((p) =>
      el("li", {}, el("code", {}, p.name), ` (${p.in}${p.required ? ", required" : ""}) `, schemaLabel(p.schema),
        p.description ? ` — ${p.description}` : ""))));
  }
  const req = op.requestBody && op.requestBody.content;
  if (req) {
    for (const [type, media] of Object.entries(req)) {
      body.append(el("h3", {}, `request body (${type}): `, schemaLabel(media.schema)));
      for (const [name, ex] of Object.entries(media.examples || {})) {
        body.append(el("p", {}, `example: ${ex.summary || name}`), pretty(`${method.toUpperCase()} ${path} request example: ${ex.summary || name}`, ex.value));
      }
    }
  }
  body.append(el("h3", {}, "responses"));
  for (const [code, r] of Object.entries(op.responses || {})) {
    const item = el("div", { class: "response" }, el("strong", {}, code), ` ${r.description || ""}`);
    for (const [type, media] of Object.entries(r.content || {})) {
      item.append(el("div", {}, `${type}: `, schemaLabel(media.schema)));
      const label = `${method.toUpperCase()} ${path} ${code} ${type} example`;
      if (media.example !== undefined) item.append(typeof media.example === "string" ? example(label, media.example) : pretty(label, media.example));
    }
    body.append(item);
  }
  return el("details", { class: "op", id, "data-path": path, "data-method": method },
    el("summary", {}, el("span", { class: `method ${method}` }, method.toUpperCase()), " ", el("code", { class: "path" }, path), " ", op.summary || ""),
    body);
}

function schema(name, s) {
  const rows = Object.entries(s.properties || {}).map(([prop, p]) => el("tr", {},
    el("td", {}, el("code", {}, prop), (s.required || []).includes(prop) ? " *" : ""), el("td", {}, schemaLabel(p)),
    el("td", {}, p.description || "")));
  return el("details", { class: "schema", id: `schema-${name}` }, el("summary", {}, name),
    s.description ? el("p", {}, s.description) : null,
    rows.length ? el("div", { class: "scroll", tabindex: "0", role: "region", "aria-label": `${name} fields` },
      el("table", {}, el("thead", {}, el("tr", {}, el("th", {}, "field"), el("th", {}, "type"), el("th", {}, "description"))), el("tbody", {}, ...rows))) : null);
}

function render(doc) {
  $("title").textContent = `${doc.info.title} ${doc.info.version}: API`;
  document.title = $("title").textContent;
  $("description").textContent = doc.info.description || "";
  const byTag = new Map((doc.tags || []).map((t) => [t.name, []]));
  for (const [path, item] of Object.entries(doc.paths)) {
    for (const method of METHODS.filter((m) => item[m])) {
      const tag = (item[method].tags || ["other"])[0];
      if (!byTag.has(tag)) byTag.set(tag, []);
      byTag.get(tag).push(operation(path, method, item[method]));
    }
  }
  $("operations").replaceChildren(...[...byTag].filter(([, ops]) => ops.length).map(([tag, ops]) =>
    el("section", { class: "tag" }, el("h2", {}, tag), ...ops)));
  const schemas = Object.entries((doc.components || {}).schemas || {});
  $("schemas-title").hidden = schemas.length === 0;
  $("schemas").replaceChildren(...schemas.map(([n, s]) => schema(n, s)));
  $("state").textContent = `${document.querySelectorAll(".op").length} operations, ${schemas.length} schemas`;
  if (location.hash) { const target = document.getElementById(location.hash.slice(1)); if (target) target.open = true; }
}

window.addEventListener("DOMContentLoaded", async () => {
  try {
    const r = await fetch("/openapi.json");
    if (!r.ok) throw new Error(`${r.status} ${r.statusText}`);
    render(await r.json());
  } catch (err) { $("state").textContent = `cannot read /openapi.json: ${err}`; }
});
