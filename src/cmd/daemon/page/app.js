// The operator's page (docs/page.md). Everything it shows comes from the
// daemon's event stream (/api/events: the TCP protocol's events, after a
// status snapshot and the latest localization); every button posts the
// protocol's request (/api/command) and shows its reply; STOP posts to
// /api/stop, which needs no token and is never rate-limited. Every command
// carries the page's session token in a header: the daemon takes commands
// from this page only (docs/page.md, "Who may act").
"use strict";

const $ = (id) => document.getElementById(id);
const MOTION_STATES = ["Approaching", "InContact", "Holding", "Retracting"];
const PLOT_SECONDS = 30;

const SESSION = (document.querySelector('meta[name="pleura-session"]') || {}).content || "";

const page = {
  token: sessionStorage.getItem("pleura-token") || "",
  state: null,
  loc: null,          // the latest `localized` event
  locAt: 0,           // when it arrived (page clock, ms)
  force: [],          // [{t, f}] controller seconds, newtons
  limits: { contact_force_n: null, max_contact_force_n: null },
  lastTcp: null,
  source: null,
};

function tokenQuery() {
  return page.token ? "?token=" + encodeURIComponent(page.token) : "";
}

function say(text, kind) {
  const m = $("message");
  m.textContent = text;
  m.dataset.kind = kind || "";
}

function log(text) {
  const li = document.createElement("li");
  li.textContent = new Date().toLocaleTimeString() + "  " + text;
  const ol = $("log");
  ol.prepend(li);
  while (ol.children.length > 200) ol.lastChild.remove();
}

function timeline(text) {
  const li = document.createElement("li");
  li.textContent = text;
  $("timeline").append(li);
}

function replyText(cmd, r) {
  if (r.ok) return cmd + ": ok" + (r.note ? " (" + r.note + ")" : "");
  const e = r.error || {};
  return cmd + " refused — " + (e.kind || "error") + ": " + (e.message || "");
}

async function post(body) {
  const cmd = body.cmd;
  if (page.token) body.token = page.token;
  say(cmd + "…", "");
  let r;
  try {
    const res = await fetch("/api/command", {
      method: "POST",
      headers: { "Content-Type": "application/json", "X-Pleura-Session": SESSION },
      body: JSON.stringify(body),
    });
    r = await res.json();
  } catch (e) {
    say(cmd + " failed: the daemon cannot be reached (" + e + ")", "refused");
    return null;
  }
  say(replyText(cmd, r), r.ok ? "ok" : "refused");
  log(replyText(cmd, r));
  return r;
}

async function stop() {
  say("STOP sent", "refused");
  try {
    const res = await fetch("/api/stop", { method: "POST", headers: { "X-Pleura-Session": SESSION } });
    const r = await res.json();
    say(r.ok ? "STOP: the arm was told to stop" : replyText("stop", r), r.ok ? "ok" : "refused");
    log(replyText("stop", r));
  } catch (e) {
    say("STOP could not reach the daemon: " + e, "refused");
  }
}

function setState(v) {
  page.state = v.state;
  $("state").textContent = v.state || "?";
  $("state-box").dataset.state = v.state || "unknown";
  const bits = [];
  if (v.target) bits.push("target " + v.target);
  if (v.reason) bits.push(v.reason);
  $("state-detail").textContent = bits.join(" — ");
  $("motion-target").textContent = v.target ? "→ " + v.target : "";
  if (!MOTION_STATES.includes(v.state)) $("phase").textContent = v.state === "Stopped" ? "stopped" : "—";
}

function fmtMm(p) {
  return p ? p.slice(0, 3).map((x) => (x * 1000).toFixed(1)).join(", ") : "—";
}

function fmtNormal(n) {
  return n ? n.map((x) => x.toFixed(3)).join(", ") : "—";
}

function whyOf(t) {
  const why = (t.refusals || []).map((r) => r.message || r.kind);
  return why.concat(t.warnings || []).join("; ");
}

function drawView(fig, view, loc) {
  const canvas = fig.querySelector("canvas");
  const img = new Image();
  img.onload = () => {
    canvas.width = img.naturalWidth;
    canvas.height = img.naturalHeight;
    const g = canvas.getContext("2d");
    g.drawImage(img, 0, 0);
    const s = Math.max(1, canvas.width / 640);
    for (const k of Object.values(loc.keypoints || {})) {
      const px = (k.pixels || {})[view.name];
      if (!px) continue;
      g.strokeStyle = k.ok ? "#28a0ff" : "#eb2828";
      g.lineWidth = 2 * s;
      g.beginPath();
      g.moveTo(px[0] - 8 * s, px[1]); g.lineTo(px[0] + 8 * s, px[1]);
      g.moveTo(px[0], px[1] - 8 * s); g.lineTo(px[0], px[1] + 8 * s);
      g.stroke();
    }
    g.font = `bold ${Math.round(15 * s)}px system-ui, sans-serif`;
    for (const [name, t] of Object.entries(loc.targets || {})) {
      const px = (t.pixels || {})[view.name];
      if (!px) continue;
      const c = t.usable ? "#28dc3c" : "#eb2828";
      g.fillStyle = c;
      g.strokeStyle = c;
      g.lineWidth = 2 * s;
      g.beginPath(); g.arc(px[0], px[1], 5 * s, 0, 2 * Math.PI); g.fill();
      g.beginPath(); g.arc(px[0], px[1], 10 * s, 0, 2 * Math.PI); g.stroke();
      // The label, and for a refused target its first reason beside it.
      let label = name;
      if (!t.usable && t.refusals && t.refusals.length) label += ": " + (t.refusals[0].kind || "refused");
      g.lineWidth = 4 * s;
      g.strokeStyle = "#000";
      g.strokeText(label, px[0] + 13 * s, px[1] - 8 * s);
      g.fillText(label, px[0] + 13 * s, px[1] - 8 * s);
    }
    canvas.dataset.drawn = loc.localization_id;
  };
  img.onerror = () => {
    fig.querySelector("figcaption").textContent = view.name + ": the frame could not be loaded";
  };
  img.src = "/captures/" + encodeURIComponent(loc.localization_id) + "/" + encodeURIComponent(view.color) + tokenQuery();
}

function showLocalization(loc) {
  page.loc = loc;
  page.locAt = Date.now();
  $("loc-id").textContent = loc.localization_id + " (" + (loc.posture || "?") + ")";
  const views = $("views");
  views.textContent = "";
  for (const view of loc.views || []) {
    const fig = document.createElement("figure");
    const canvas = document.createElement("canvas");
    canvas.className = "view";
    canvas.dataset.view = view.name;
    canvas.width = view.width;
    canvas.height = view.height;
    const cap = document.createElement("figcaption");
    cap.textContent = view.name + ": keypoints (blue, red if unusable), targets (green usable, red refused)";
    fig.append(canvas, cap);
    views.append(fig);
    drawView(fig, view, loc);
  }
  const body = $("targets").querySelector("tbody");
  body.textContent = "";
  const sel = $("move-target");
  const keep = sel.value;
  sel.textContent = "";
  for (const [name, t] of Object.entries(loc.targets || {})) {
    const tr = document.createElement("tr");
    tr.dataset.target = name;
    tr.dataset.usable = String(!!t.usable);
    // A target resting on a joint placed from one view's depth says so.
    const single = (t.single_view_inputs || []).length > 0;
    tr.dataset.singleView = String(single);
    const status = t.usable ? (single ? "usable (single view: " + t.single_view_inputs.join(", ") + ")" : "usable") : "refused";
    const cells = [name, status, fmtMm(t.position_in_base),
      fmtNormal(t.normal_in_base), "—", whyOf(t) || "—"];
    for (const c of cells) {
      const td = document.createElement("td");
      td.textContent = c;
      tr.append(td);
    }
    body.append(tr);
    const opt = document.createElement("option");
    opt.value = name;
    opt.textContent = name + (t.usable ? (single ? " (single view)" : "") : " (refused)");
    sel.append(opt);
  }
  if (keep && loc.targets && loc.targets[keep]) sel.value = keep;
  // A new localization: single-view targets need the operator's word again.
  $("confirm-single-view").checked = false;
  $("loc-warnings").textContent = (loc.warnings || []).join(" · ");
  $("check-images").textContent = "";
}

function showCheckImages(v) {
  if (!page.loc || v.localization_id !== page.loc.localization_id) return;
  const box = $("check-images");
  box.textContent = "";
  for (const f of v.files || []) {
    const fig = document.createElement("figure");
    const img = document.createElement("img");
    img.alt = f;
    img.src = "/captures/" + encodeURIComponent(v.localization_id) + "/" + encodeURIComponent(f) + tokenQuery();
    const cap = document.createElement("figcaption");
    cap.textContent = f;
    fig.append(img, cap);
    box.append(fig);
  }
}

function patientCheck(target, text) {
  const tr = $("targets").querySelector(`tr[data-target="${target}"]`);
  if (tr) tr.children[4].textContent = text;
}

function drawForce() {
  const c = $("force-plot");
  const g = c.getContext("2d");
  const W = c.width, H = c.height, L = 48, B = 24;
  g.fillStyle = "#0b0f12"; g.fillRect(0, 0, W, H);
  const fmax = Math.max(page.limits.max_contact_force_n || 30, 1) * 1.1;
  const y = (f) => H - B - (f / fmax) * (H - B - 8);
  g.font = "13px system-ui, sans-serif";
  g.fillStyle = "#9aa6b2";
  g.strokeStyle = "#34404a";
  g.beginPath(); g.moveTo(L, 8); g.lineTo(L, H - B); g.lineTo(W - 8, H - B); g.stroke();
  for (let f = 0; f <= fmax; f += 10) { g.fillText(f + " N", 4, y(f) + 4); }
  g.fillText("last " + PLOT_SECONDS + " s (controller clock)", L + 6, H - 6);
  const limit = (f, colour, label) => {
    if (f == null) return;
    g.strokeStyle = colour; g.setLineDash([6, 4]);
    g.beginPath(); g.moveTo(L, y(f)); g.lineTo(W - 8, y(f)); g.stroke();
    g.setLineDash([]); g.fillStyle = colour; g.fillText(label + " " + f + " N", W - 170, y(f) - 4);
  };
  limit(page.limits.contact_force_n, "#ffb020", "contact");
  limit(page.limits.max_contact_force_n, "#ff4040", "limit");
  if (!page.force.length) return;
  const t1 = page.force[page.force.length - 1].t, t0 = t1 - PLOT_SECONDS;
  const x = (t) => L + ((t - t0) / PLOT_SECONDS) * (W - 8 - L);
  g.strokeStyle = "#2ecc55"; g.lineWidth = 2;
  g.beginPath();
  page.force.forEach((p, i) => (i ? g.lineTo(x(p.t), y(p.f)) : g.moveTo(x(p.t), y(p.f))));
  g.stroke();
  g.lineWidth = 1;
}

function showTcp(v) {
  page.lastTcp = v.pose;
  let text = "TCP " + fmtMm(v.pose) + " mm";
  const tgt = page.loc && page.state && MOTION_STATES.includes(page.state) ? $("motion-target").textContent.replace("→ ", "") : null;
  const t = tgt && page.loc.targets ? page.loc.targets[tgt] : null;
  if (t && t.position_in_base) {
    const d = [0, 1, 2].map((i) => v.pose[i] - t.position_in_base[i]);
    const n = Math.hypot(...d);
    text += ` — ${(n * 1000).toFixed(1)} mm from ${tgt} (Δ ${d.map((x) => (x * 1000).toFixed(1)).join(", ")})`;
  }
  $("tcp").textContent = text;
}

// The journal's free space: a warning below [journal] warn_free_mb, and
// below min_free_mb why everything but STOP, halt and retract is refused.
function setDisk(level, warning) {
  const d = $("disk");
  d.dataset.level = level || "ok";
  d.textContent = warning || "";
  d.hidden = !warning;
}

function handle(v) {
  switch (v.event) {
    case "status":
      setState(v);
      if (v.motion_phase) $("phase").textContent = v.motion_phase;
      if (v.journal) setDisk(v.journal.level, v.journal.warning);
      break;
    case "disk":
      setDisk(v.level, v.warning);
      log("journal disk " + v.level + (v.warning ? " — " + v.warning : ""));
      break;
    case "state":
      setState(v);
      log("state " + v.state + (v.target ? " " + v.target : "") + (v.reason ? " — " + v.reason : ""));
      if (v.state === "Approaching") { page.force = []; $("timeline").textContent = ""; drawForce(); }
      break;
    case "phase":
      $("phase").textContent = v.phase;
      timeline(v.phase + " at " + Number(v.controller_s).toFixed(2) + " s");
      break;
    case "force": {
      page.force.push({ t: v.controller_s, f: v.force_n });
      const t0 = v.controller_s - PLOT_SECONDS;
      while (page.force.length && page.force[0].t < t0) page.force.shift();
      const c = $("force-plot");
      c.dataset.samples = String(Number(c.dataset.samples) + 1);
      c.dataset.last = String(v.force_n);
      drawForce();
      break;
    }
    case "tcp":
      showTcp(v);
      break;
    case "contact":
      timeline(`contact: ${v.force_n.toFixed(1)} N after ${(v.travel_m * 1000).toFixed(1)} mm (${v.detected_by})`);
      break;
    case "finished":
      timeline("finished: " + v.outcome);
      log("finished: " + v.outcome);
      break;
    case "localized":
      showLocalization(v);
      log("localized " + v.localization_id);
      loadJournal();
      break;
    case "check_images":
      showCheckImages(v);
      break;
    case "notice":
      if (v.notice === "refused") say("refused — " + v.kind + ": " + v.message, "refused");
      log("notice " + v.notice + (v.target ? " " + v.target : "") + (v.message ? ": " + v.message : ""));
      break;
    case "patient_check":
      patientCheck(v.target, v.error ? "not verified: " + v.error
        : (v.moved ? "MOVED " : "ok, ") + (v.displacement_m * 1000).toFixed(1) + " mm (limit " + (v.max_displacement_m * 1000).toFixed(0) + " mm)");
      break;
    case "fault":
      say("FAULT: " + v.reason, "refused");
      log("fault: " + v.reason);
      break;
    case "warning":
      log("warning: " + v.message);
      break;
    case "lagged":
      log("this page missed " + v.missed + " events (it read too slowly)");
      break;
    case "command":
      log("arm: " + v.command + (v.move ? " " + v.move : "") + (v.pose ? " to " + fmtMm(v.pose) + " mm" : ""));
      break;
    default:
      log(v.event + " " + JSON.stringify(v));
  }
}

// The journal's recent sessions, each localization with links to its
// frames and pictures (served from the journal's capture folders).
async function loadJournal() {
  let r;
  try {
    r = await (await fetch("/api/journal" + tokenQuery())).json();
  } catch (e) {
    log("journal: " + e);
    return;
  }
  const ol = $("sessions");
  ol.textContent = "";
  if (!r.ok) {
    ol.textContent = "the journal cannot be read: " + ((r.error || {}).message || "");
    return;
  }
  for (const s of r.sessions) {
    const li = document.createElement("li");
    li.dataset.session = s.session;
    const when = new Date(s.started_at * 1000).toLocaleString();
    li.textContent = `session ${s.session} — ${when} — ${s.status}, ${s.records} records`;
    const inner = document.createElement("ul");
    for (const l of s.localizations || []) {
      const item = document.createElement("li");
      item.append(`${l.localization_id}: ${l.usable}/${l.targets} targets usable — `);
      for (const f of l.files || []) {
        if (!/\.(png|jpg|jpeg|json)$/.test(f)) continue;
        const a = document.createElement("a");
        a.href = "/captures/" + encodeURIComponent(l.localization_id) + "/" + encodeURIComponent(f) + tokenQuery();
        a.textContent = f;
        a.target = "_blank";
        item.append(a, " ");
      }
      inner.append(item);
    }
    li.append(inner);
    ol.append(li);
  }
}

function connect() {
  if (page.source) page.source.close();
  const src = new EventSource("/api/events" + tokenQuery());
  page.source = src;
  src.onopen = () => { $("link").textContent = "live"; $("link").dataset.link = "live"; };
  src.onerror = () => { $("link").textContent = "connection lost — retrying"; $("link").dataset.link = "lost"; };
  src.onmessage = (e) => {
    try { handle(JSON.parse(e.data)); } catch (err) { log("unreadable event: " + err); }
  };
}

function tick() {
  if (page.loc) {
    const age = (Date.now() - page.locAt) / 1000;
    $("loc-age").textContent = "— " + age.toFixed(0) + " s old";
  }
}

async function start() {
  $("stop").addEventListener("click", stop);
  for (const b of document.querySelectorAll("button[data-cmd]")) {
    b.addEventListener("click", () => {
      const body = { cmd: b.dataset.cmd };
      if (b.dataset.posture) body.posture = b.dataset.posture;
      post(body);
    });
  }
  $("move").addEventListener("click", () => {
    const target = $("move-target").value;
    if (!page.loc || !target) { say("move refused — no localization: press Localize first", "refused"); return; }
    post({ cmd: "move", target, localization_id: page.loc.localization_id,
      confirm_single_view: $("confirm-single-view").checked });
  });
  $("scan").addEventListener("click", () => {
    if (!page.loc) { say("scan refused — no localization: press Localize first", "refused"); return; }
    post({ cmd: "scan", localization_id: page.loc.localization_id,
      confirm_single_view: $("confirm-single-view").checked });
  });
  $("token").value = page.token;
  $("token").addEventListener("change", () => {
    page.token = $("token").value;
    sessionStorage.setItem("pleura-token", page.token);
    connect();
  });
  try {
    const info = await (await fetch("/api/info")).json();
    page.limits = info;
    $("token-row").hidden = !info.token_required;
  } catch (e) {
    log("no /api/info: " + e);
  }
  $("journal-refresh").addEventListener("click", loadJournal);
  drawForce();
  connect();
  loadJournal();
  setInterval(tick, 1000);
}

start();
