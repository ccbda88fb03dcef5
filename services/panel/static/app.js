// The panel page: plain JS over /api/status, /api/trials and the /api/events stream
// (mergePatch comes from merge-patch.js, loaded first).
"use strict";

const $ = (id) => document.getElementById(id);
let classColors = {};

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v; else if (k === "style") e.style.cssText = v; else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(c == null ? "-" : String(c)));
  return e;
}
const fmt = (x, d = 2) => (x == null ? "-" : Number(x).toFixed(d));
const pct = (x) => (x == null ? "-" : (100 * x).toFixed(1) + "%");
function hue(name) { let h = 0; for (const ch of name) h = (h * 31 + ch.charCodeAt(0)) % 360; return `hsl(${h} 55% 55%)`; }

// -- token: from #token=... once, then kept in this browser -----------------------------------
(function takeToken() {
  const m = location.hash.match(/token=([^&]+)/);
  if (m) { localStorage.setItem("handover-token", decodeURIComponent(m[1])); history.replaceState(null, "", location.pathname); }
})();

// A panel beyond loopback wants the token for reads too; the event stream cannot send a header,
// so the token also goes in a cookie the panel accepts for reads only (never for a write).
function keepToken(token) {
  localStorage.setItem("handover-token", token);
  document.cookie = `handover_token=${encodeURIComponent(token)}; path=/api; SameSite=Strict`;
}
async function read(path) {
  const token = localStorage.getItem("handover-token") || "";
  const r = await fetch(path, token ? { headers: { Authorization: `Bearer ${token}` } } : {});
  if (r.status === 401) throw new Error("reading needs the token: enter it above and reload");
  return r.json();
}

function renderServices(s) {
  const body = $("services").tBodies[0];
  body.replaceChildren(...s.services.map((h) => el("tr", { "data-service": h.service },
    el("td", {}, h.service),
    el("td", { class: h.alive ? "yes" : "no" }, h.alive ? "yes" : "no"),
    el("td", {}, h.status ? h.status.state : "-"),
    el("td", {}, h.heard_s_ago == null ? "never" : fmt(h.heard_s_ago, 1) + " s ago"),
    el("td", {}, h.status ? `${h.status.msgs_in} / ${h.status.msgs_out}` : "-"),
    el("td", {}, h.status ? Object.values(h.status.decode_errors).reduce((a, b) => a + b, 0) : "-"))));
  const f = s.feed, d = f.detail || {};
  // a recording has frames and a duration; the closed loop's simulated world has neither
  const parts = [`feed: ${f.state}`];
  if (d.frame != null) parts.push(`frame ${d.frame} / ${d.frames ?? "-"}`);
  if (d.position_s != null) parts.push(`${fmt(d.position_s, 1)} / ${fmt(d.duration_s, 1)} s`);
  if (d.rate_hz != null) parts.push(`${fmt(d.rate_hz, 1)} Hz`);
  $("feed").textContent = f.state == null ? "feed: not heard" : parts.join(" · ");
}

function renderGrasp(s) {
  const g = s.grasp, e = g.by_side.right || g.latest;
  const bars = $("probs");
  if (!e) { $("grasp-class").textContent = "no estimate"; bars.replaceChildren(); return; }
  $("grasp-side").textContent = `${e.side} hand`;
  $("grasp-class").textContent = e.status === "ok" ? e.label : e.status;
  // the class colour marks the label's edge, not its text: most class colours are under 3:1 on white
  $("grasp-class").style.borderLeftColor = e.label ? classColors[e.label] || "transparent" : "transparent";
  $("grasp-detail").textContent = e.status === "ok"
    ? `entropy ${fmt(e.entropy)} · ${e.n_points} points · ${fmt(e.latency_ms, 1)} ms` + (e.hand_has_obj ? " · holding" : "")
    : e.reason;
  const p = e.probabilities || g.classes.map(() => 0);
  const top = e.probabilities ? p.indexOf(Math.max(...p)) : -1;
  bars.replaceChildren(...g.classes.map((c, i) => el("div", { class: "bar" + (i === top ? " top" : ""), "data-class": c },
    el("span", {}, c),
    el("div", { class: "track" }, el("div", { class: "fill", style: `width:${(100 * p[i]).toFixed(1)}%;background:${classColors[c]}` })),
    el("span", {}, e.probabilities ? fmt(p[i]) : "-"))));
}

// Stamps are in the run's one time base (the recording's time while a feed is replayed): shown in
// UTC with milliseconds and the zone named, not in the browser's zone: the same instants as rerun's
// `stamp` timeline, read the same wherever the page is opened.
function clockTime(ns) {
  return new Date(ns / 1e6).toISOString().slice(11, 23) + " UTC";
}

function renderOperator(s) {
  const t = s.tasker;
  $("operator").textContent = t ? t.operator + (t.paused ? " (paused)" : "") + (t.estopped ? " (E-STOP)" : "") : "no tasker";
  $("operator-note").textContent = t ? `tick ${t.tick} · method ${t.method}` + (t.note ? ` · ${t.note}` : "")
    + (t.advice ? ` · to the person: ${t.advice}` : "") : "";
  const tl = s.timeline, end = s.now_ns;
  $("timeline").replaceChildren(...tl.map((c, i) => {
    const next = i + 1 < tl.length ? tl[i + 1].stamp_ns : Math.max(end, c.stamp_ns);
    return el("div", { title: c.operator, style: `flex:${Math.max(1, (next - c.stamp_ns) / 1e8)};background:${hue(c.operator)}` });
  }));
  $("timeline-list").replaceChildren(...tl.slice(-30).reverse().map((c) =>
    el("li", {}, `${clockTime(c.stamp_ns)} ${c.operator}` + (c.note ? ` — ${c.note}` : ""))));
  $("predicates").replaceChildren(...Object.entries(t ? t.logical_state : {}).map(([k, v]) => el("span", { class: v ? "true" : "" }, k)));
}

function renderRobot(s) {
  const r = s.robot;
  $("robot-mode").textContent = r ? r.mode : "no robot";
  const rows = r ? [
    ["q (rad)", r.q.map((x) => fmt(x)).join(" ")],
    ["gripper", `${fmt(r.gripper_width * 1000, 1)} mm` + (r.gripper_holding ? " holding" : "") + (r.gripper_moving ? " moving" : "")],
    ["trajectory", r.trajectory_id ? `${r.trajectory_id} ${pct(r.trajectory_progress)}` : "-"],
    ["speed", r.speed_scale < 1 ? `${pct(r.speed_scale)} of the plan's (near a hand)` : "as planned"],
    ["last command", r.last_command_id || "-"],
    ["refused", r.rejected_command_id ? `${r.rejected_command_id}: ${r.rejected_reason}` : "-"],
  ] : [];
  $("robot").tBodies[0].replaceChildren(...rows.map(([k, v]) => el("tr", {}, el("th", {}, k), el("td", {}, v))));
  $("trial-now").textContent = s.trial ? `now: ${s.trial.trial_id} (${s.trial.method}, ${fmt(s.trial.elapsed_s, 1)} s)` : "";
}

function renderTrials(t) {
  $("table").tBodies[0].replaceChildren(...t.table.map((r) => el("tr", { "data-method": r.method },
    el("td", {}, r.method), el("td", {}, r.trials), el("td", {}, r.successes), el("td", {}, pct(r.planning_success_rate)),
    el("td", {}, pct(r.grasp_success_rate)), el("td", {}, fmt(r.action_execution_s)), el("td", {}, fmt(r.total_execution_s)),
    el("td", {}, fmt(r.trial_duration_s)), el("td", {}, r.hand_contacts))));
  // no finished trial: a line saying so, not a table of headers over nothing
  $("trials-none").hidden = t.trials.length > 0;
  $("trials").parentElement.hidden = t.trials.length === 0;
  $("trials").tBodies[0].replaceChildren(...t.trials.slice().reverse().map((r) => el("tr", {},
    el("td", {}, r.trial_id), el("td", {}, r.method), el("td", {}, r.outcome), el("td", {}, pct(r.planning_success_rate)),
    el("td", {}, pct(r.grasp_success_rate)), el("td", {}, fmt(r.action_execution_s)), el("td", {}, fmt(r.total_execution_s)),
    el("td", {}, fmt(r.trial_duration_s)))));
}

function renderStatus(s) {
  classColors = Object.fromEntries(s.class_colors.map((c) => [c.name, c.color]));
  $("cell").textContent = `cell ${s.cell}`;
  document.body.dataset.version = s.version;
  const link = $("rerun");
  if (s.telemetry.viewer_url) { link.href = s.telemetry.viewer_url; link.textContent = "rerun viewer"; link.removeAttribute("aria-disabled"); }
  else { link.removeAttribute("href"); link.textContent = s.telemetry.enabled ? `rerun: ${s.telemetry.sink} (${s.telemetry.recording_id})` : "rerun: off"; link.setAttribute("aria-disabled", "true"); }
  renderServices(s); renderGrasp(s); renderOperator(s); renderRobot(s);
}

async function send(action) {
  const token = $("token").value.trim();
  keepToken(token);
  const body = { action };
  if (action === "set_method" || action === "start") body.method = $("method").value;
  const out = $("control-result");
  try {
    // the E-STOP needs no token: stopping must never wait for one
    const r = action === "estop" ? await fetch("/api/estop", { method: "POST" })
      : await fetch("/api/control", { method: "POST", headers: { "Content-Type": "application/json", Authorization: `Bearer ${token}` }, body: JSON.stringify(body) });
    const j = await r.json();
    out.textContent = r.ok ? `${action}: sent at ${clockTime(j.control.stamp_ns)}` + (j.robot_command ? " (and straight to the robot)" : "")
      : `${action} refused (${r.status}): ${typeof j.detail === "string" ? j.detail : JSON.stringify(j.detail)}`;
    out.dataset.last = r.ok ? action : "refused";
  } catch (err) { out.textContent = `${action} failed: ${err}`; }
}

// The stream sends the full status first on every connection (a reconnect included), then only
// merge patches against it: `shown` is the document the patches apply to.
let shown = null;
function connect() {
  const live = $("live");
  const es = new EventSource("/api/events");
  es.addEventListener("open", () => { live.textContent = "live"; live.className = "pill on"; });
  es.addEventListener("error", () => { live.textContent = "reconnecting"; live.className = "pill off"; });
  es.addEventListener("status", (ev) => { shown = JSON.parse(ev.data); renderStatus(shown); });
  es.addEventListener("status-patch", (ev) => {
    if (shown === null) return; // cannot happen: the panel sends the full document first
    shown = mergePatch(shown, JSON.parse(ev.data));
    renderStatus(shown);
  });
  es.addEventListener("trials", (ev) => renderTrials(JSON.parse(ev.data)));
}

window.addEventListener("DOMContentLoaded", async () => {
  $("token").value = localStorage.getItem("handover-token") || "";
  keepToken($("token").value);
  $("token").addEventListener("change", () => keepToken($("token").value.trim()));
  document.querySelectorAll("button[data-action]").forEach((b) => b.addEventListener("click", () => send(b.dataset.action)));
  try {
    const [s, t] = await Promise.all([read("/api/status"), read("/api/trials")]);
    renderStatus(s); renderTrials(t);
  } catch (err) { $("feed").textContent = `panel unreachable: ${err}`; }
  connect();
});
